"""Ready-made centroidal problems for tests, benchmarks and demos.

nominal_problem: the robot standing at q0 (or at a given CoM state) with a command.
follow_plans: a sequence of replans every 0.05 s in which the robot follows each
plan exactly (the next measured state is the plan's own prediction): the steady
regime of an MPC, without a simulator.
"""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp

from centroidal.admm import Solution, state_at
from centroidal.contact_plan import contact_plan
from centroidal.gaits import KNOT_DT, Gait
from centroidal.ocp import CentroidalConfig, CentroidalProblem, build_problem, robot_inertia

_UPRIGHT = jnp.array([1.0, 0.0, 0.0, 0.0])


def standing_state():
    """(9,) CoM state standing still at q0, base at the origin in xy."""
    ri = robot_inertia()
    com = jnp.asarray(ri.com_offset) + jnp.array([0.0, 0.0, ri.base_height])
    return jnp.concatenate([com, jnp.zeros(6)])


def nominal_problem(gait: Gait, cfg: CentroidalConfig, command, t0=0.0, x0=None,
                    feet=None) -> CentroidalProblem:
    """Problem from CoM state x0 (9,) (default: standing), feet (4, 3) (default: q0's),
    upright with zero yaw, command (3,)."""
    ri = robot_inertia()
    x0 = standing_state() if x0 is None else jnp.asarray(x0)
    feet = jnp.asarray(ri.feet) if feet is None else feet
    base_xy = x0[:2] - jnp.asarray(ri.com_offset[:2])
    command = jnp.asarray(command)
    plan = contact_plan(gait, t0, base_xy, 0.0, x0[3:5], feet, command)
    return build_problem(gait, cfg, plan, x0, _UPRIGHT, command, ri)


def follow_plans(gait: Gait, cfg: CentroidalConfig, command, n_replans: int,
                 solve: Callable[..., Solution], periodic: bool = False):
    """Replan n_replans times, 0.05 s apart, the robot following each plan exactly.
    solve(problem, previous_solution_or_None) -> Solution; with periodic,
    solve(problem, previous, period_old) with period_old = (problem, solution) of one
    gait period earlier (None in the first period; the gait's period must be a multiple
    of the knot spacing). Returns the problems and solutions (lists)."""
    x, feet, t0, prev = standing_state(), None, 0.0, None
    problems, solutions = [], []
    knots = int(round(gait.period / KNOT_DT))
    if periodic and abs(gait.period / KNOT_DT - knots) > 1e-6:
        raise ValueError(f"gait {gait.name!r}: period {gait.period} s is no multiple of the "
                         f"{KNOT_DT} s knots: no period-old solution to start from")
    for i in range(n_replans):
        p = nominal_problem(gait, cfg, command, t0, x, feet)
        if periodic:
            old = (problems[i - knots], solutions[i - knots]) if i >= knots else None
            s = solve(p, prev, old)
        else:
            s = solve(p, prev)
        problems.append(p)
        solutions.append(s)
        prev, feet = s, p.feet[1]
        t0 = round(t0 + KNOT_DT, 9)
        x = state_at(s, t0)
    return problems, solutions
