"""The NMPC expert in closed loop: replan at 20 Hz, torques at 1 kHz, batched in MJX.

Every 0.05 s (one centroidal knot), from the measured (ground-truth) state q (19,),
v (18,) of each robot:
    contact plan (gait, time, base pose, velocity command) -> centroidal OCP by ADMM,
    warm-started from the previous replan -> kinematic OCP by iLQR from (q, v),
    warm-started with the previous accelerations shifted by one knot -> Plan;
and every 1 ms the controller of eq. 3 reads the plan at the current time. With a
solve delay of d ms the old plan keeps running for d ms after a replan starts (the
new one is computed from the state at the start, as on a robot).

    expert = Expert(env, "trot")
    mpc = expert.init(env_state, command)          # cold solve at the current state
    env_state, mpc, traj = expert.rollout(env_state, mpc, command, n_replans)

Everything is pure and vmappable over robots; Expert itself is static configuration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from centroidal import admm, ilqr, ocp, wbc
from centroidal import kinematics as K
from centroidal import wholebody as W
from centroidal.contact_plan import contact_plan
from centroidal.gaits import KNOT_DT, get_gait
from mjx_solo import pytree
from mjx_solo.env import EnvState, SoloEnv, quat_yaw
from mjx_solo.precision import full_precision
from mjx_solo.validate import check_array

# push_off: "pd" is eq. 3 as written; "feedforward" drops the joint PD of each leg in
# its last stance interval before a planned lift-off (see Expert.action). Per gait.
_PUSH_OFF = {"jump": "feedforward"}
# periodic_start: where ExpertConfig leaves it None. On for the trot only: from 48
# perturbed evaluation starts (learning.evaluate, 5 s, 2-core CPU, 2026-12-22) the jump
# expert stood in 37 with it and in 48 with the shifted start alone, the same starts (36 and
# 47 in a first run; experiments.warm_start_variants --robustness); the
# bound's closed loop does not repeat within the gate (it gains nothing). Other gaits:
# not measured, so off.
_PERIODIC = {"trot": True}


@dataclass(frozen=True)
class ExpertConfig:
    gait: str = "trot"
    delay_ms: int = 0  # solve delay: the old plan runs this long after a replan starts
    ilqr: ilqr.ILQRConfig = field(default_factory=lambda: ilqr.ILQRConfig(max_iters=10))
    weights: W.KinematicWeights | None = None  # None: W.default_weights(gait)
    centroidal: dict = field(default_factory=dict)  # overrides of ocp.default_config
    gait_overrides: dict = field(default_factory=dict)  # overrides of get_gait
    push_off: str | None = None  # "pd" or "feedforward"; None: the gait's (_PUSH_OFF)
    # Also start each centroidal solve from the solution of one gait period earlier,
    # translated (admm.periodic_start), where the contact flags are the same and the
    # state repeats that one's (admm.periodic_mismatch), keeping whichever start lies
    # nearer the stopping rule after one iteration (admm.solve_from). Beyond the paper:
    # on a steady trot the one-knot shift saves nothing (its new last interval moves
    # every costate). None: the gait's (_PERIODIC; the trot only).
    periodic_start: bool | None = None


@pytree.dataclass
class MPCState:
    t: jnp.ndarray  # () time of the last replan [s]
    centroidal: admm.Solution  # last centroidal solution (warm start of the next)
    u: jnp.ndarray  # (T, 18) last kinematic accelerations (warm start of the next)
    plan: wbc.Plan  # the plan being executed
    admm_iters: jnp.ndarray  # () iterations of the last replan
    admm_converged: jnp.ndarray
    ilqr_iters: jnp.ndarray
    ilqr_converged: jnp.ndarray
    cold: jnp.ndarray  # () bool: the next replan starts cold (no warm start to use)
    # the last gait period's solutions, one slot per knot time modulo the period
    # (ExpertConfig.periodic_start; one unused slot without it): leaves (P, ...)
    history: admm.Solution
    history_contact: jnp.ndarray  # (P, N+1, 4) their problems' contact flags
    history_ok: jnp.ndarray  # (P,) bool: the slot holds a converged solution


@pytree.dataclass
class Trajectory:
    """Per logged step (every log_every ms) and per replan, leading axes (time, ...)."""

    t: jnp.ndarray  # (S,)
    q: jnp.ndarray  # (S, 19)
    v: jnp.ndarray  # (S, 18)
    tau: jnp.ndarray  # (S, 12)
    contact: jnp.ndarray  # (S, 4) measured foot contacts
    failed: jnp.ndarray  # (S,) bool, sticky: set from the first failure on
    plan_f: jnp.ndarray  # (R, 4, 3) planned forces of each replan's first interval [N]
    plan_contact: jnp.ndarray  # (R, 4)
    admm_iters: jnp.ndarray  # (R,)
    admm_converged: jnp.ndarray  # (R,)
    ilqr_iters: jnp.ndarray  # (R,)
    ilqr_converged: jnp.ndarray  # (R,)
    records: object = ()  # what rollout's record returned, per 1 ms step (R * 50, ...)


class Expert:
    """Static part of the expert for one gait: models, configs, compiled-in weights."""

    def __init__(self, env: SoloEnv, config: ExpertConfig | str = ExpertConfig()):
        if isinstance(config, str):
            config = ExpertConfig(gait=config)
        config.ilqr.validate()
        self.config = config
        self.env = env
        self._blank_shapes = {}  # blank(): eval_shape of init per input shapes
        self.gait = get_gait(config.gait, **config.gait_overrides)
        self.ccfg = ocp.default_config(config.gait, **config.centroidal)
        self.inertia = ocp.robot_inertia()
        self.kin = K.Kinematics.from_env(env)
        self.ctl = wbc.WholeBodyController(env.mj_model, self.kin, self.gait.kp, self.gait.kd,
                                           env.torque_limit)
        self.push_off = config.push_off or _PUSH_OFF.get(config.gait, "pd")
        if self.push_off not in ("pd", "feedforward"):
            raise ValueError(f"push_off must be 'pd' or 'feedforward', got {self.push_off!r}")
        self.weights = config.weights or W.default_weights(config.gait)
        self.problem = W.make_problem(self.kin, self.weights)
        self.n_kin = self.gait.n_kinematic_knots
        steps = KNOT_DT / env.dt
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(f"env.dt {env.dt} must divide the knot spacing {KNOT_DT}")
        self.steps_per_replan = int(round(steps))
        if not 0 <= config.delay_ms < self.steps_per_replan:
            raise ValueError(f"delay_ms must be in [0, {self.steps_per_replan}), got "
                             f"{config.delay_ms}")
        self.q_nom_joints = jnp.asarray(env.q0[7:], jnp.float32)
        knots = self.gait.period / KNOT_DT  # history slots: one per replan of a period
        self.periodic_start = (_PERIODIC.get(config.gait, False) if config.periodic_start
                               is None else bool(config.periodic_start))
        self.period_knots = (int(round(knots)) if self.periodic_start
                             and abs(knots - round(knots)) < 1e-6 else 0)

    def parameters(self) -> dict:
        """Every resolved parameter of this expert (gait with its PD gains, centroidal
        weights and ADMM settings, kinematic weights, iLQR settings, solve delay), as
        nested dicts: what a dataset's manifest records of the expert that made it."""
        import dataclasses

        gait = {k: v for k, v in dataclasses.asdict(self.gait).items() if k != "notes"}
        return dict(gait=gait, centroidal=dataclasses.asdict(self.ccfg),
                    kinematic=dataclasses.asdict(self.weights),
                    ilqr=dataclasses.asdict(self.config.ilqr), delay_ms=self.config.delay_ms,
                    push_off=self.push_off, periodic_start=self.periodic_start)

    # ------------------------------------------------------------------ replan
    def _problem(self, t, q, v, command):
        plan = contact_plan(self.gait, t, q[:2], quat_yaw(q[3:7]), v[:2], self.kin.feet_pos(q),
                            command)
        x0 = self.kin.centroidal_state(q, v)
        return plan, ocp.build_problem(self.gait, self.ccfg, plan, x0, q[3:7], command,
                                       self.inertia)

    def _rest_controls(self, plan, v):
        """(T, 18) cold-start accelerations: stop every joint within the first interval
        (the initial rollout then stays at the measured configuration). Zero
        accelerations instead carry mid-swing joint velocities (up to ~20 rad/s) over the
        whole 0.25 s horizon; from that linearisation point iLQR converged to another
        local minimum (joints 2.5-4 rad off the warm-started plan, cost 1.3-2x higher)
        at every trot start 0.15-0.2 s into a half period, and the robot fell."""
        return jnp.zeros((self.n_kin, 18), v.dtype).at[0].set(-v / plan.dt[0])

    def _kinematic(self, plan, problem, sol, q, v, u_init):
        n = self.n_kin
        z = problem.x_ref[:, 2] - self.inertia.com_offset[2]
        half = 0.5 * plan.base_yaw
        quat = jnp.stack([jnp.cos(half), 0 * half, 0 * half, jnp.sin(half)], -1)
        q_nom = jnp.concatenate([plan.base_xy, z[:, None], quat,
                                 jnp.broadcast_to(self.q_nom_joints, (z.shape[0], 12))], -1)
        refs = W.refs_from_plan(sol.x, plan.feet, plan.dt, q_nom, n)
        x0 = jnp.concatenate([q, v])
        ks = ilqr.solve(self.problem, self.config.ilqr, refs, x0, u_init)
        new = wbc.Plan(t=plan.t[: n + 1], q=ks.x[:, :19], v=ks.x[:, 19:], a=ks.u,
                       f=sol.f[:n] * self.env.mass, contact=plan.contact[:n])
        return ks, new

    @full_precision
    def centroidal_solve(self, problem, t, previous: MPCState | None = None, cold=None):
        """The centroidal solve of a replan at time t (what `replan` runs, also timed on
        its own by experiments.bench_centroidal --closed-loop): from the cold start, or
        (previous given, cold False) from the shifted previous solution and, with
        periodic_start, the better of it and previous's solution of one gait period
        earlier. Returns (solution, history, history_contact, history_ok), the history
        ring with this solution written to its slot."""
        start = admm.cold_start(problem)
        p = max(self.period_knots, 1)
        slot = jnp.round(t / KNOT_DT).astype(jnp.int32) % p
        if previous is not None:
            warm = admm.warm_start(problem, previous.centroidal)
            start = jax.tree.map(lambda c, w: jnp.where(cold, c, w), start, warm)
        if self.period_knots and previous is not None:
            old = jax.tree.map(lambda a: a[slot], previous.history)
            # the slot's solution is one period old, converged, on the same contact flags
            ok = (~cold & previous.history_ok[slot]
                  & (jnp.abs(t - old.t[0] - self.gait.period) < 0.1 * KNOT_DT))
            sol = admm.replan_periodic(problem, self.ccfg, start, old,
                                       previous.history_contact[slot], ok)
            hist, hist_c, hist_ok = (previous.history, previous.history_contact,
                                     previous.history_ok)
        else:
            sol = admm.solve(problem, self.ccfg, start)
            hist = jax.tree.map(lambda a: jnp.broadcast_to(a, (p,) + a.shape), sol)
            hist_c = jnp.broadcast_to(problem.contact, (p,) + problem.contact.shape)
            hist_ok = jnp.zeros(p, bool)
        hist = jax.tree.map(lambda h, a: h.at[slot].set(a), hist, sol)
        hist_c = hist_c.at[slot].set(problem.contact)
        hist_ok = hist_ok.at[slot].set(sol.converged & (self.period_knots > 0))
        return sol, hist, hist_c, hist_ok

    def _solve(self, state: EnvState, command, previous: MPCState | None,
               u_init, cold=None) -> MPCState:
        """Both OCPs from the state's time and measured (ground-truth) state; cold
        (() bool, traced) selects the cold start over the warm starts of `previous`."""
        q, v = state.data.qpos, state.data.qvel
        plan, problem = self._problem(state.t, q, v, command)
        if previous is not None:
            u_init = jnp.where(cold, self._rest_controls(plan, v), u_init)
        elif u_init is None:
            u_init = self._rest_controls(plan, v)
        sol, hist, hist_c, hist_ok = self.centroidal_solve(problem, state.t, previous, cold)
        ks, new = self._kinematic(plan, problem, sol, q, v, u_init)
        return MPCState(t=state.t, centroidal=sol, u=ks.u, plan=new, admm_iters=sol.iters,
                        admm_converged=sol.converged, ilqr_iters=ks.iters,
                        ilqr_converged=ks.converged, cold=jnp.array(False), history=hist,
                        history_contact=hist_c, history_ok=hist_ok)

    @full_precision
    def init(self, state: EnvState, command) -> MPCState:
        """Cold solve at the state's time and measured (ground-truth) state."""
        command = check_array("command", command, (3,))
        return self._solve(state, command, None, None)

    def blank(self, state: EnvState, command) -> MPCState:
        """An MPC state whose next replan (the first of a rollout) solves cold. Use it
        instead of init when a rollout follows: one solver graph to compile, not two."""
        leaves, treedef = jax.tree.flatten((state, command))
        key = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
        shapes = self._blank_shapes.get(key)
        if shapes is None:  # eval_shape traces a whole solve: once per input shapes
            shapes = self._blank_shapes[key] = jax.eval_shape(self.init, state, command)
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        # batched like the state, so the rollout's loops batch in one pass under vmap
        return pytree.batched_like(zeros.replace(cold=jnp.array(True)), state.data.qpos)

    @full_precision
    def replan(self, mpc: MPCState, state: EnvState, command) -> tuple[MPCState, wbc.Plan]:
        """Warm-started replan at the state's time (cold if mpc.cold); returns the new
        MPC state (whose plan is the new one) and the plan that ran before it (for the
        solve delay). The previous accelerations are shifted by one knot when a knot
        has passed since the last solve (not for a re-solve at the same time)."""
        moved = state.t - mpc.t > 0.5 * KNOT_DT
        u_init = jnp.where(moved, jnp.concatenate([mpc.u[1:], mpc.u[-1:]]), mpc.u)
        new = self._solve(state, command, mpc, u_init, mpc.cold)
        old = jax.tree.map(lambda n, o: jnp.where(mpc.cold, n, o), new.plan, mpc.plan)
        return new, old

    # ----------------------------------------------------------------- control
    @full_precision
    def action(self, plan: wbc.Plan, state: EnvState):
        """Eq. 3 from the plan at the state's time: (tau (12,) clipped, tau_ff (12,),
        q_d (12,), v_d (12,)), i.e. the torque and the structured action."""
        q_d, v_d, a_d, f, contact = wbc.plan_at(plan, state.t)
        # push_off "feedforward": a leg in its last stance interval before a lift-off
        # runs on the feedforward alone. With one acceleration per 0.05 s interval the
        # kinematic plan already decelerates the leg there for the retraction after
        # lift-off, and the PD braked the push-off: the jump left the ground at
        # 0.31 m/s against the 1.2 m/s planned (kd and kp took 0.6 of the knee's 1 N m).
        off = wbc.liftoff_legs(plan, state.t) if self.push_off == "feedforward" else None
        return self.ctl.torque_parts(q_d, v_d, a_d, f, state.data.qpos, state.data.qvel,
                                     contact, off)

    def torque(self, plan: wbc.Plan, state: EnvState):
        """(12,) eq. 3 from the plan at the state's time."""
        return self.action(plan, state)[0]

    @full_precision
    def rollout(self, state: EnvState, mpc: MPCState, command, n_replans: int,
                log_every: int = 1, record=None, driver=None):
        """n_replans periods of 0.05 s (replan, then 50 steps of 1 ms) for one robot.
        Returns the final env and MPC states and the Trajectory. Not jitted here: jit
        (and vmap) the caller, e.g. jax.jit(jax.vmap(expert.rollout, ...)).

        record(state, action) -> (state, pytree), if given, is called at every 1 ms
        step before the torque is applied (action as from `action`; it may advance the
        state's sensor noise key); its outputs, stacked over all n_replans * 50 steps,
        are Trajectory.records.

        driver = (carry0, fn), if given, decides the torque that is applied while the
        expert keeps planning and acting from the states it leads to (the expert as the
        interactive teacher of DAgger): fn(carry, state, action, rec) -> (tau (12,),
        carry), called after record (rec: its output, () without one). The plan still
        replans every 50 ms from the measured state; Trajectory.tau is then the applied
        torque, the expert's own being in `action` (and what record saw)."""
        env, n = self.env, self.steps_per_replan
        if n % log_every:
            raise ValueError(f"log_every must divide {n}, got {log_every}")
        command = check_array("command", command, (3,))
        delay = self.config.delay_ms

        dcarry0, drive = (None, None) if driver is None else driver

        def ms_step(carry, i):
            s, plan_old, plan_new, failed, dc = carry
            plan = plan_new if delay == 0 else jax.tree.map(
                lambda a, b: jnp.where(i < delay, a, b), plan_old, plan_new)
            act = self.action(plan, s)
            s, rec = (s, ()) if record is None else record(s, act)
            tau, dc = (act[0], dc) if drive is None else drive(dc, s, act, rec)
            s = env.step(s, tau)
            failed = failed | env.failure(s)
            return (s, plan_old, plan_new, failed, dc), (tau, rec)

        def log_block(carry, i0):
            carry, (taus, recs) = jax.lax.scan(ms_step, carry, i0 + jnp.arange(log_every))
            s, failed = carry[0], carry[3]
            row = (s.t, s.data.qpos, s.data.qvel, taus[-1], env.foot_contacts(s), failed)
            return carry, (row, recs)

        def period(carry, _):
            s, mpc, failed, dc = carry
            mpc, old = self.replan(mpc, s, command)
            (s, _, _, failed, dc), rows = jax.lax.scan(
                log_block, (s, old, mpc.plan, failed, dc), jnp.arange(0, n, log_every))
            rows, recs = rows
            recs = jax.tree.map(lambda r: r.reshape((-1,) + r.shape[2:]), recs)
            per = (mpc.plan.f[0], mpc.plan.contact[0], mpc.admm_iters, mpc.admm_converged,
                   mpc.ilqr_iters, mpc.ilqr_converged)
            return (s, mpc, failed, dc), (rows, per, recs)

        failed0 = env.failure(state)
        (state, mpc, _, _), (rows, per, recs) = jax.lax.scan(
            period, (state, mpc, failed0, dcarry0), None, n_replans)
        flat = [r.reshape((-1,) + r.shape[2:]) for r in rows]
        recs = jax.tree.map(lambda r: r.reshape((-1,) + r.shape[2:]), recs)
        traj = Trajectory(*flat, *per, records=recs)
        return state, mpc, traj


def summary(traj: Trajectory, command, t_from: float = 0.0) -> dict:
    """Numbers of one rollout (numpy): survived, mean forward velocity error and base
    height over t >= t_from (velocities in the heading frame)."""
    t = np.asarray(traj.t)
    sel = t >= t_from - 1e-9
    q, v = np.asarray(traj.q)[sel], np.asarray(traj.v)[sel]
    yaw = np.asarray(jax.vmap(quat_yaw)(jnp.asarray(q[:, 3:7])))
    v_fwd = np.cos(yaw) * v[:, 0] + np.sin(yaw) * v[:, 1]
    return dict(survived=not bool(np.asarray(traj.failed)[-1]),
                v_forward=float(v_fwd.mean()),
                velocity_error=float(abs(v_fwd.mean() - float(command[0]))),
                height=float(q[:, 2].mean()))


__all__ = ["Expert", "ExpertConfig", "MPCState", "Trajectory", "summary"]
