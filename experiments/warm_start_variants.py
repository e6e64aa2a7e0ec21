"""Centroidal ADMM warm starts on steady replans: which part of the shifted solution helps.

    python -m experiments.warm_start_variants            # ~10 min on a 2-core CPU

The issue asks a warm start to halve the ADMM iterations of a steady trot replan; the
library's shifted warm start (centroidal.admm.warm_start) gives 0.89x there and 0.45x on
jump. This script replans as tests/test_admm.py does (scenarios.follow_plans: the robot
follows each plan exactly, 0.05 s apart, jump at the public stance 0.4) and starts each
replan of 4..9 from one of:

  shifted      the library's warm start (states, forces and multipliers shifted)
  carry_rho    the shifted start at the previous solve's penalty factor (the library
               restarts at factor 1 with the same multipliers)
  zero_duals   the shifted states and forces, multipliers (P, U) zero
  adjoint_tail the shifted start with the last K intervals' dynamics multipliers
               recomputed by the adjoint recursion from its own (x, f)
  adjoint_all  every dynamics multiplier so recomputed (exact at an optimum)
  cold         the cold start (reference, gravity shared by the stance feet)

and prints the mean iterations to the library's stopping rule. With --steady R it also
follows R replans of a trot at 0.5 m/s and averages replans 20..R-1, where the robot
moves at the command and consecutive references differ by 0.2 mm: the cold and the
shifted start there (and with the previous penalty factor carried), and each converged
solution solved again on its own problem (iterations reset), once with its penalty
factor (a fixed point: one iteration) and once at factor 1 as a warm start restarts:
what a shifted start costs beyond those comes from what the shift changes (a new last
interval; the costates, which sum the gradients of every later knot, move all along the
horizon).
The steady section also follows the trot with the expert's starts (admm.replan_periodic:
the better of the shifted start and the solution of one gait period earlier, translated;
its trial iteration counted), against cold solves of its own replans. --closed-loop R
runs the expert in closed loop in MJX for R replans per gait (--closed-loop-gaits) with
and without the periodic start and re-solves replans 40..R-1 cold from the rollout's own
states.
--closed-loop-batch B runs B robots from env.reset's perturbed starts in one batched closed
loop, as data collection does, with and without the periodic start (rows closed_loop_batch_*:
mean iterations and the batch's largest per replan, which a vmapped solve waits for). A run
of some sections keeps the JSON's rows of the others.
--robustness N runs the expert from the first N of the evaluation's perturbed starts
(learning.evaluate, --robustness-seconds each) with and without the periodic start, the
same starts both ways (rows robustness_*: success rate and fall times).
It also gives, per
replan, the largest distance (max over intervals of the per-interval norm) of the
shifted and of zero multipliers from those of a solution of the same problem converged 100x
tighter (tolerances 1e-5 and 1e-4). Rows go to experiments/results/warm_start_variants.json.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

SPEED = {"trot": 0.5, "jump": 0.3, "bound": 0.3}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gaits", nargs="*", default=["trot", "jump"], choices=list(SPEED),
                   help="gaits of the start-variant section (none: skip it)")
    p.add_argument("--replans", type=int, default=10, help="replans; the first 4 are left out")
    p.add_argument("--steady", type=int, default=60,
                   help="replans of the steady-trot section (0: none)")
    p.add_argument("--closed-loop", type=int, default=100,
                   help="replans of the closed-loop MJX section, per gait (0: none)")
    p.add_argument("--closed-loop-gaits", nargs="+", default=["trot", "jump", "bound"])
    p.add_argument("--closed-loop-batch", type=int, default=0, metavar="B",
                   help="also run B robots from perturbed resets in one batched closed loop "
                        "per --closed-loop-gaits gait, with and without the periodic start "
                        "(0: not)")
    p.add_argument("--robustness", type=int, default=0, metavar="N",
                   help="also run the expert from N evaluation starts with and without the "
                        "periodic start, per --closed-loop-gaits gait (0: not)")
    p.add_argument("--robustness-seconds", type=float, default=5.0)
    p.add_argument("--no-write", action="store_true")
    return p.parse_args(argv)


def adjoint_duals(problem, cfg, x, f, U):
    """Scaled dynamics duals P (N, 9) at penalty factor 1 that make (x, f) stationary in
    x: Lambda_{N-1} = -g_N, Lambda_{j-1} = A_j^T Lambda_j - g_j, with g_j the gradient of
    the state cost and the box term at knot j (the x-step's optimality conditions with
    zero defects)."""
    import jax
    import jax.numpy as jnp

    from centroidal import admm, ocp

    rv = admm._rho_rows(cfg, 1.0)
    A, _ = admm._linear_dynamics(problem, f)
    q = ocp.state_weights(cfg, problem.dt.shape[0])
    g = 2.0 * q * (x - problem.x_ref) + rv[0] * jnp.pad(U, ((0, 0), (0, 6)))

    def back(lam, k_in):
        A_j, g_j = k_in
        lam = A_j.T @ lam - g_j
        return lam, lam

    _, lams = jax.lax.scan(back, -g[-1], (A[1:], g[1:-1]), reverse=True)
    return jnp.concatenate([lams, -g[-1][None]], 0) / rv


def carried_start(problem, prev):
    """The library's shifted start at the previous solve's penalty factor (the library
    restarts at factor 1, the multipliers rho P kept)."""
    from centroidal import admm

    w, k = admm.warm_start(problem, prev), prev.rho_factor
    return w.replace(P=w.P / k, U=w.U / k, rho_factor=k)


def restart(problem, solution, reset_rho: bool):
    """A converged solution as the start of its own problem again (iterations reset),
    at its penalty factor or, reset_rho, at factor 1 with its multipliers rho P kept."""
    from centroidal import admm

    k = solution.rho_factor
    s = (admm._fresh(problem, solution.x, solution.f, solution.P * k, solution.U * k)
         if reset_rho else admm._fresh(problem, solution.x, solution.f, solution.P,
                                       solution.U, k))
    return s.replace(z=solution.z)


def main(argv=None) -> None:
    args = parse(argv)
    from dataclasses import replace

    import jax
    import jax.numpy as jnp
    import numpy as np

    from centroidal import admm, ocp, scenarios
    from centroidal.gaits import get_gait
    from experiments.results_io import device_name, write_results

    def start(variant, problem, cfg, prev):
        if prev is None or variant == "cold":
            return None
        if variant == "carry_rho":
            return carried_start(problem, prev)
        w = admm.warm_start(problem, prev)
        if variant == "zero_duals":
            return w.replace(P=jnp.zeros_like(w.P), U=jnp.zeros_like(w.U))
        if variant.startswith("adjoint"):
            p_adj = adjoint_duals(problem, cfg, w.x, w.f, w.U)
            k = problem.dt.shape[0] if variant == "adjoint_all" else int(variant.split("_")[-1])
            tail = (jnp.arange(problem.dt.shape[0]) >= problem.dt.shape[0] - k)[:, None]
            return w.replace(P=jnp.where(tail, p_adj, w.P))
        return w

    variants = ["shifted", "carry_rho", "zero_duals", "adjoint_tail_1", "adjoint_tail_2",
                "adjoint_all", "cold"]
    rows = []
    print(f"{'gait':>5} {'start':>15} {'iterations (replans 4..)':>32} {'mean':>6} {'x cold':>6}")
    for name in args.gaits:
        gait = get_gait(name, **({"stance": 0.4} if name == "jump" else {}))
        cfg = ocp.default_config(name)
        tight = replace(cfg, tol_primal=1e-5, tol_dual=1e-4, max_iters=2000)
        solve = jax.jit(lambda p, init, c=cfg: admm.solve(p, c, init))
        solve_tight = jax.jit(lambda p, init, c=tight: admm.solve(p, c, init))
        # one sequence of problems (the library's warm-started replans), every start on it
        probs, sols = scenarios.follow_plans(gait, cfg, [SPEED[name], 0.0, 0.0], args.replans,
                                             lambda p, prev: solve(p, None if prev is None
                                                                   else admm.warm_start(p, prev)))
        iters = {}
        t0 = time.perf_counter()
        for v in variants:
            iters[v] = [int(solve(p, start(v, p, cfg, prev)).iters)
                        for p, prev in zip(probs[4:], sols[3:-1])]
        dist = []
        for p, prev in zip(probs[4:], sols[3:-1]):
            w = admm.warm_start(p, prev)
            opt = solve_tight(p, w)
            lam = admm._rho_rows(cfg, opt.rho_factor) * opt.P
            lam_w = admm._rho_rows(cfg, w.rho_factor) * w.P
            dist.append({"shifted": float(jnp.linalg.norm(lam_w - lam, axis=1).max()),
                         "zero": float(jnp.linalg.norm(lam, axis=1).max()),
                         "tight_iters": int(opt.iters), "tight_converged": bool(opt.converged)})
        cold = np.mean(iters["cold"])
        for v in variants:
            m = float(np.mean(iters[v]))
            rows.append({"device": device_name(), "gait": name, "start": v,
                         "iters": iters[v], "iters_mean": round(m, 2),
                         "ratio_to_cold": round(m / cold, 3)})
            print(f"{name:>5} {v:>15} {str(iters[v]):>32} {m:>6.2f} {m / cold:>6.2f}")
        for i, d in enumerate(dist):
            note = "" if d["tight_converged"] else ", not converged"
            print(f"{name:>5} replan {i + 4}: multipliers' largest distance to a tight "
                  f"optimum ({d['tight_iters']} iterations{note}): shifted "
                  f"{d['shifted']:.1f}, zero {d['zero']:.1f}")
        rows.append({"device": device_name(), "gait": name, "start": "multiplier_distance",
                     "replans": dist, "seconds": round(time.perf_counter() - t0, 1)})
    if args.steady > 20:
        rows += steady_trot(args.steady)
    if args.closed_loop > 0:
        for name in args.closed_loop_gaits:
            rows += closed_loop(name, args.closed_loop)
    if args.closed_loop_batch > 0:
        for name in args.closed_loop_gaits:
            rows += closed_loop_batch(name, args.closed_loop_batch, max(args.closed_loop, 60))
    if args.robustness > 0:
        for name in args.closed_loop_gaits:
            rows += robustness(name, args.robustness, args.robustness_seconds)
    if not args.no_write:  # a run of some sections keeps the other sections' rows
        print("wrote", write_results("warm_start_variants", rows, keys=("gait", "start")))


def steady_trot(n_replans: int, speed: float = 0.5, first: int = 20) -> list[dict]:
    """Rows of the --steady section (module docstring)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from centroidal import admm, ocp, scenarios
    from centroidal.gaits import get_gait
    from experiments.results_io import device_name

    cfg = ocp.default_config("trot")
    solve = jax.jit(lambda p, init: admm.solve(p, cfg, init))
    t0 = time.perf_counter()
    probs, sols = scenarios.follow_plans(get_gait("trot"), cfg, [speed, 0.0, 0.0], n_replans,
                                         lambda p, prev: solve(p, None if prev is None
                                                               else admm.warm_start(p, prev)))
    ks = range(first, n_replans)
    iters = {
        "steady_cold": [int(solve(probs[k], None).iters) for k in ks],
        "steady_shifted": [int(sols[k].iters) for k in ks],  # the warm-started replans
        "steady_carry_rho": [int(solve(probs[k], carried_start(probs[k], sols[k - 1])).iters)
                             for k in ks],
        "steady_same_problem": [int(solve(probs[k], restart(probs[k], sols[k], False)).iters)
                                for k in ks],
        "steady_same_problem_rho_reset": [int(solve(probs[k], restart(probs[k], sols[k],
                                                                      True)).iters)
                                          for k in ks]}
    # the expert's starts: the better of the shifted one and the solution of one period
    # earlier (admm.replan_periodic, its trial iteration counted), on its own replans
    both = jax.jit(lambda p, prev, old, flags: admm.replan_periodic(
        p, cfg, admm.warm_start(p, prev), old, flags))
    probs_p, sols_p = scenarios.follow_plans(
        get_gait("trot"), cfg, [speed, 0.0, 0.0], n_replans,
        lambda p, prev, old: solve(p, None) if prev is None else both(
            p, prev, *((prev, jnp.zeros_like(p.contact)) if old is None
                       else (old[1], old[0].contact))), periodic=True)
    iters["steady_periodic"] = [int(sols_p[k].iters) for k in ks]
    iters["steady_periodic_cold"] = [int(solve(probs_p[k], None).iters) for k in ks]
    # the shifted multipliers' distance to the new ones, against the new ones' size
    dist, size = [], []
    for k in ks:
        w = admm.warm_start(probs[k], sols[k - 1])
        lam = admm._rho_rows(cfg, sols[k].rho_factor) * sols[k].P
        dist.append(float(jnp.linalg.norm(admm._rho_rows(cfg, 1.0) * w.P - lam, axis=1).mean()))
        size.append(float(jnp.linalg.norm(lam, axis=1).mean()))
    dref = float(np.mean([np.abs(np.asarray(probs[k].x_ref[1:]) -
                                 np.asarray(probs[k + 1].x_ref[:-1])).max()
                          for k in range(first, n_replans - 1)]))
    cold = np.mean(iters["steady_cold"])
    rows = []
    for v, it in iters.items():
        m = float(np.mean(it))
        rows.append({"device": device_name(), "gait": "trot", "start": v, "speed": speed,
                     "replans": f"{first}..{n_replans - 1}", "iters": it,
                     "iters_mean": round(m, 2), "ratio_to_cold": round(m / cold, 3)})
        print(f" trot {v:>20} replans {first}..{n_replans - 1}: mean {m:.2f}, "
              f"x cold {m / cold:.2f}")
    rows.append({"device": device_name(), "gait": "trot", "start": "steady_multipliers",
                 "speed": speed, "shifted_distance_mean": round(float(np.mean(dist)), 2),
                 "multiplier_norm_mean": round(float(np.mean(size)), 2),
                 "reference_shift_m": round(dref, 5),
                 "seconds": round(time.perf_counter() - t0, 1)})
    print(f" trot steady: shifted multipliers {np.mean(dist):.1f} from the new ones (their "
          f"norm {np.mean(size):.1f}, per interval, means); consecutive references "
          f"{dref * 1000:.2f} mm apart")
    return rows


def closed_loop(name: str, n_replans: int, first: int = 40) -> list[dict]:
    """The expert in closed loop in MJX (one robot from q0, trot 0.5 m/s, bound 0.3 m/s,
    jump in place): the ADMM iterations of replans first..n_replans-1 with the expert's
    starts (ExpertConfig.periodic_start, trial iteration counted) and with the shifted
    start alone, each against cold solves of the same problems (the rollout's own
    states at its replan times)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from centroidal import admm
    from centroidal import mpc as MPC
    from experiments.results_io import device_name
    from learning.collect import DEFAULT_VELOCITY
    from mjx_solo.env import SoloEnv

    env = SoloEnv()
    speed = DEFAULT_VELOCITY.get(name, 0.0)  # as data collection: the jump in place
    cmd = jnp.array([speed, 0.0, 0.0])
    s0 = env.reset(jax.random.PRNGKey(0))
    rows = []
    for periodic in (True, False):
        t0 = time.perf_counter()
        ex = MPC.Expert(env, MPC.ExpertConfig(gait=name, periodic_start=periodic))
        _, _, traj = jax.jit(lambda s: ex.rollout(s, ex.blank(s, cmd), cmd, n_replans, 50))(s0)
        cold = jax.jit(lambda t, q, v: admm.solve(ex._problem(t, q, v, cmd)[1], ex.ccfg).iters)
        ks = range(first, n_replans)  # logged row k-1: the state at replan k
        it = [int(traj.admm_iters[k]) for k in ks]
        c = [int(cold(traj.t[k - 1], traj.q[k - 1], traj.v[k - 1])) for k in ks]
        start = "closed_loop_" + ("periodic" if periodic else "shifted")
        m, mc = float(np.mean(it)), float(np.mean(c))
        rows.append({"device": device_name(), "gait": name, "start": start, "speed": speed,
                     "replans": f"{first}..{n_replans - 1}", "iters": it,
                     "iters_mean": round(m, 2), "cold_iters_mean": round(mc, 2),
                     "ratio_to_cold": round(m / mc, 3),
                     "failed": bool(np.asarray(traj.failed).any()),
                     "vx_mean": round(float(np.asarray(traj.v[first:, 0]).mean()), 4),
                     "seconds": round(time.perf_counter() - t0, 1)})
        print(f"{name:>5} {start:>22} replans {first}..{n_replans - 1}: mean {m:.2f}, cold "
              f"{mc:.2f}, x cold {m / mc:.3f}{', FELL' if rows[-1]['failed'] else ''}",
              flush=True)
    return rows


def closed_loop_batch(name: str, batch: int, n_replans: int, first: int = 20) -> list[dict]:
    """The expert's batched closed loop, as data collection runs it: `batch` robots from
    env.reset's perturbed starts in one vmapped rollout, with the periodic start and with
    the shifted start alone. A vmapped ADMM runs until its last problem stops, so besides
    the mean iterations per replan the rows give the batch's largest per replan (mean over
    replans first..n_replans-1): what the batch waits for."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from centroidal import mpc as MPC
    from experiments.results_io import device_name
    from learning.collect import DEFAULT_VELOCITY
    from mjx_solo.env import SoloEnv

    env = SoloEnv()
    speed = DEFAULT_VELOCITY.get(name, 0.0)  # as data collection: the jump in place
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), batch))
    cmd = jnp.tile(jnp.array([speed, 0.0, 0.0]), (batch, 1))
    rows = []
    for periodic in (True, False):
        t0 = time.perf_counter()
        ex = MPC.Expert(env, MPC.ExpertConfig(gait=name, periodic_start=periodic))
        roll = jax.jit(jax.vmap(lambda s, c: ex.rollout(s, ex.blank(s, c), c, n_replans, 50)))
        _, _, traj = jax.block_until_ready(roll(states, cmd))
        it = np.asarray(traj.admm_iters)[:, first:]  # (batch, replans)
        start = "closed_loop_batch_" + ("periodic" if periodic else "shifted")
        rows.append({"device": device_name(), "gait": name, "start": start, "batch": batch,
                     "speed": speed, "replans": f"{first}..{n_replans - 1}",
                     "iters_mean": round(float(it.mean()), 2),
                     "batch_max_iters_mean": round(float(it.max(0).mean()), 2),
                     "failed_fraction": float(np.asarray(traj.failed[:, -1]).mean()),
                     "seconds": round(time.perf_counter() - t0, 1)})
        r = rows[-1]
        print(f"{name:>5} {start:>26} batch {batch}, replans {first}..{n_replans - 1}: mean "
              f"{r['iters_mean']:.2f}, the batch's largest {r['batch_max_iters_mean']:.2f} per "
              f"replan, failed {r['failed_fraction']:.0%}", flush=True)
    return rows


def robustness(name: str, episodes: int, seconds: float) -> list[dict]:
    """The expert from the evaluation's perturbed starts (learning.evaluate: nominal points
    of the gait's default expert, seed 12345), with the periodic start and with the shifted
    start alone, the same starts both ways: success rate and fall times."""
    import numpy as np

    from centroidal import mpc as MPC
    from experiments.results_io import device_name
    from learning import evaluate as E
    from mjx_solo.env import SoloEnv

    env = SoloEnv()
    cfg = E.EvalConfig(gait=name, episodes=episodes, seconds=seconds)
    starts = E.perturbed_starts(env, E.nominal_points(env, name), cfg)
    rows = []
    for periodic in (True, False):
        t0 = time.perf_counter()
        ex = MPC.Expert(env, MPC.ExpertConfig(gait=name, periodic_start=periodic))
        log = E.run_expert(ex, starts, seconds, cfg.command)
        m = E.episode_metrics(log, starts["t0"], seconds, cfg.resolved().velocity)
        r = E.summarize(m, starts["valid"])
        start = "robustness_" + ("periodic" if periodic else "shifted")
        rows.append({"device": device_name(), "gait": name, "start": start,
                     "episodes": episodes, "seconds_each": seconds, "n": r["n"],
                     "success_rate": r["success_rate"], "fall_time_s": r["fall_time_s"],
                     "falls_s": sorted(round(float(x), 2) for x in m["fall_time"]
                                       if np.isfinite(x)),
                     "seconds": round(time.perf_counter() - t0, 1)})
        print(f"{name:>5} {start:>22}: {r['success_rate']:.1%} of {r['n']} stood "
              f"{seconds:g} s, falls at {rows[-1]['falls_s']}", flush=True)
    return rows


if __name__ == "__main__":
    main()
