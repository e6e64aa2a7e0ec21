"""Closed-loop controllers for the learned policies, and their 1 kHz MJX rollout.

Notation (one robot; the rollout vmaps over B episodes and shards them over devices):
    ns = 43 state (SoloEnv.state_vector), nm = 33 measurement [acc, gyro, q_j, v_j, up],
    H = n_hist measurement blocks of Q = hist_pool 1 ms steps each (their mean),
    na the action width (actions.action_dim),
    phase () = mod(t, T) / T with T the gait's period and t the episode clock.
A controller is a pytree (network weights are leaves, the rest static) with
    init(env_state, phase) -> carry
    act(carry, env_state, meas (nm,), phase ()) -> (tau (12,), carry)
and kinds
    "zero"       tau = 0 (tests)
    "state"      policy([state_vector, phase]) on the ground-truth state (section 4.1)
    "estimator"  state_hat = estimator([hist, phase]); policy([state_hat, phase]) (4.2);
                 with measured=True state_hat takes the angular velocity and joints
                 from the gyro and encoders (networks.with_measured)
    "end_to_end" end_to_end([hist, phase]) (4.3)
hist (H Q nm,) is the closed-loop raw measurement buffer (networks.init_history at the
first step, networks.push_history after); the networks get its networks.history_features
(H nm,), the same as networks.measurement_history of the recorded measurements.
The action becomes a torque by actions.action_to_torque with the joint positions and
velocities the controller sees (ground truth for "state", the noisy encoders meas[6:30]
otherwise), clipped to env.torque_limit.

Each 1 ms step (the dataset's order, learning.collect): measure (noise key advances),
phase from the clock, act, env.step, failure (sticky, also checked at the start).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from centroidal.gaits import get_gait
from learning import actions, networks
from learning.networks import MEAS_DIM, STATE_DIM, Predictor
from mjx_solo import parallel
from mjx_solo.env import SoloEnv

KINDS = ("zero", "state", "estimator", "end_to_end")


@struct.dataclass
class Controller:
    """Static: env, kind, period, action space, n_hist, hist_pool (compiled in). Values (pytree
    leaves, changing them does not recompile): gains and the networks' weights.
    Build with make_controller."""

    env: SoloEnv = struct.field(pytree_node=False)
    kind: str = struct.field(pytree_node=False)
    period: float = struct.field(pytree_node=False)  # gait period T [s]
    action_space: str = struct.field(pytree_node=False, default="torque")
    n_hist: int = struct.field(pytree_node=False, default=1)
    hist_pool: int = struct.field(pytree_node=False, default=1)
    gains: jax.Array | None = None  # (4,) [kp, kd] of eq. 4 (pd), [kp, kd] of eq. 3
    policy: Predictor | None = None
    estimator: Predictor | None = None
    end_to_end: Predictor | None = None
    # "estimator" kind only, diagnostics: (ns,) 1 where the policy gets the estimator's
    # component, 0 where it gets the ground truth (None: the estimate throughout).
    # All zeros runs the estimator in the shadow of a policy on the true state.
    est_mask: jax.Array | None = None
    # "estimator" kind: the state's measured components (gyro, encoders) come from the
    # measurement, the network's estimate only for the rest (networks.with_measured)
    measured: bool = struct.field(pytree_node=False, default=False)

    def init(self, env_state, phase):
        """Carry before the first step: {"hist" (H Q nm,), "first" (), "estimate" (ns,)}."""
        del env_state, phase
        return dict(hist=jnp.zeros(self.n_hist * self.hist_pool * MEAS_DIM),
                    first=jnp.array(True),
                    estimate=jnp.zeros(STATE_DIM))

    def act(self, carry, env_state, meas, phase):
        """(tau (12,), carry): see the module docstring."""
        d = env_state.data
        return self.act_core(carry, self.env.state_vector(env_state), meas, phase,
                             d.qpos[7:], d.qvel[6:])

    def act_core(self, carry, state, meas, phase, q_j, v_j):
        """The robot-side computation (what is timed): state (ns,) ground truth (used by
        "state" only), meas (nm,), phase (), q_j, v_j (12,) true joints (for "state")."""
        ph = jnp.reshape(phase, (1,)).astype(jnp.float32)
        if self.kind == "zero":
            return jnp.zeros(12), carry
        if self.kind == "state":
            a = networks.apply(self.policy, jnp.concatenate([state, ph]))
        else:
            hist = jnp.where(carry["first"],
                             networks.init_history(meas, self.n_hist, self.hist_pool),
                             networks.push_history(carry["hist"], meas))
            x = jnp.concatenate([networks.history_features(hist, self.n_hist,
                                                           self.hist_pool), ph])
            if self.kind == "estimator":
                est = networks.apply(self.estimator, x)
                if self.measured:
                    est = networks.with_measured(est, meas)
                seen = est if self.est_mask is None else state + self.est_mask * (est - state)
                a = networks.apply(self.policy, jnp.concatenate([seen, ph]))
            else:
                est, a = carry["estimate"], networks.apply(self.end_to_end, x)
            carry = dict(hist=hist, first=jnp.array(False), estimate=est)
            q_j, v_j = meas[6:18], meas[18:30]
        return gains_torque(self.env, self.action_space, self.gains, a, q_j, v_j), carry


def gains_vector(gait: str, pd_gains: actions.PDGains = actions.PDGains()) -> jax.Array:
    """(4,) [kp, kd] of eq. 4 (pd_gains), [kp, kd] of the gait's eq. 3: Controller.gains."""
    g = get_gait(gait)
    return jnp.array([pd_gains.kp, pd_gains.kd, g.kp, g.kd], jnp.float32)


def gains_torque(env: SoloEnv, space: str, gains, a, q_j, v_j):
    """The torque (12,) of action a in `space` with a gains_vector, clipped to the env's
    limit (actions.action_to_torque)."""
    return actions.action_to_torque(space, a, q_j, v_j, torque_limit=env.torque_limit,
                                    pd_gains=actions.PDGains(gains[0], gains[1]),
                                    tracking_gains=actions.PDGains(gains[2], gains[3]))


def with_gains(ctrl: Controller, pd: actions.PDGains | None = None,
               tracking: actions.PDGains | None = None) -> Controller:
    """ctrl with other eq. 4 (pd) and / or eq. 3 (structured) gains, e.g. PDGains(0, 0):
    zero torque from a pd controller, in the same compiled rollout."""
    g = ctrl.gains
    if pd is not None:
        g = g.at[0:2].set(jnp.array([pd.kp, pd.kd], jnp.float32))
    if tracking is not None:
        g = g.at[2:4].set(jnp.array([tracking.kp, tracking.kd], jnp.float32))
    return ctrl.replace(gains=g)


def with_estimated(ctrl: Controller, components) -> Controller:
    """An "estimator" controller whose policy gets the estimate only on the state
    components `components` (indices or a boolean (ns,) mask) and the ground truth on
    the others; the estimator still runs on every step (its output in carry["estimate"]).
    A value, not compiled in: every choice of components shares one compiled rollout."""
    if ctrl.kind != "estimator":
        raise ValueError(f"with_estimated needs an 'estimator' controller, got {ctrl.kind!r}")
    idx = np.asarray(components)
    if idx.dtype == bool:
        if idx.shape != (STATE_DIM,):
            raise ValueError(f"a boolean component mask must be ({STATE_DIM},), got {idx.shape}")
        mask = idx.astype(np.float32)
    else:
        idx = idx.astype(int).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= STATE_DIM):
            raise ValueError(f"state components must be in [0, {STATE_DIM}), got {idx}")
        mask = np.zeros(STATE_DIM, np.float32)
        mask[idx] = 1.0
    return ctrl.replace(est_mask=jnp.asarray(mask))


def _io(p: Predictor) -> tuple[int, int]:
    return p.in_dim, p.out_norm.dim  # the raw input, whatever the phase encoding


def _check(name: str, p: Predictor, want_in: int, want_out: int, hint: str) -> None:
    if not isinstance(p, Predictor):
        raise TypeError(f"{name} must be a networks.Predictor, got {type(p).__name__}")
    if _io(p) != (want_in, want_out):
        raise ValueError(f"{name} network maps {_io(p)[0]} -> {_io(p)[1]}, but {hint} needs "
                         f"{want_in} -> {want_out}")


def n_hist_of(p: Predictor, name: str) -> int:
    """H of a network whose input is [history (H nm), phase]; ValueError otherwise."""
    d = _io(p)[0] - 1
    if d < MEAS_DIM or d % MEAS_DIM:
        raise ValueError(f"{name} network input width {d + 1} is not H * {MEAS_DIM} + 1 "
                         f"(a measurement history and the phase): is it a state policy?")
    return d // MEAS_DIM


def make_controller(env: SoloEnv, gait: str, kind: str, action_space: str = "pd", *,
                    policy=None, estimator=None, end_to_end=None,
                    pd_gains: actions.PDGains = actions.PDGains(),
                    measured: bool = False) -> Controller:
    """A controller of `kind` for `gait` (its period, and its eq. 3 kp, kd for the
    structured space), checking the networks' input/output widths against the mode.
    measured ("estimator" kind): the gyro and encoders give the state's angular velocity
    and joints, the estimator the rest (default False: the estimator's output throughout,
    as in the paper). On jump (60-epoch networks, 2-core CPU) the true values of those
    components lift 14% to 32% of 50 episodes x 5 s (experiments/estimator_ablation.py),
    but the noisy measurements do not: 2% of 100 x 10 s against 5% without.
    The gains are values (Controller.gains), not compiled in: with_gains gives another
    controller of the same compiled rollout."""
    g = get_gait(gait)
    if kind not in KINDS:
        raise ValueError(f"unknown controller kind {kind!r}; valid ones are {list(KINDS)}")
    na = actions.action_dim(action_space)
    c = Controller(env, kind, g.period, action_space,
                   gains=gains_vector(gait, pd_gains))
    if kind in ("state", "estimator"):
        if policy is None:
            raise ValueError(f"the {kind!r} controller needs a policy network")
        _check("policy", policy, STATE_DIM + 1, na, f"a {action_space} policy on [state, phase]")
        c = c.replace(policy=policy)
    if kind == "estimator":
        if estimator is None:
            raise ValueError("the 'estimator' controller needs an estimator network")
        h = n_hist_of(estimator, "estimator")
        _check("estimator", estimator, h * MEAS_DIM + 1, STATE_DIM, "a state estimator")
        c = c.replace(estimator=estimator, n_hist=h, hist_pool=estimator.hist_pool,
                      measured=bool(measured))
    if kind == "end_to_end":
        if end_to_end is None:
            raise ValueError("the 'end_to_end' controller needs an end_to_end network")
        h = n_hist_of(end_to_end, "end_to_end")
        _check("end_to_end", end_to_end, h * MEAS_DIM + 1, na,
               f"a {action_space} end-to-end network")
        c = c.replace(end_to_end=end_to_end, n_hist=h, hist_pool=end_to_end.hist_pool)
    return c


@struct.dataclass
class Mixed:
    """Several controllers of one environment and gait period in one rollout: every
    member acts on every step (each with its own carry), and the episode applies the
    torque of member `index` (a value: the batch gives each episode its own, through
    the starts' "member" key, see batched_rollout). The episode's physics, measurement
    noise and failure flag are those of a rollout of that member alone; the other
    members' actions are computed and dropped. On a GPU the batch of M N episodes takes
    about the time of N, where M separate rollouts take M times as long (and M
    compiles); on a CPU the work grows with the batch, so it saves only the compiles.
    Build with mixed()."""

    members: tuple  # Controllers (pytree)
    index: jax.Array | int = 0  # which member's torque this episode applies

    @property
    def env(self) -> SoloEnv:
        return self.members[0].env

    @property
    def period(self) -> float:
        return self.members[0].period

    def init(self, env_state, phase):
        return tuple(m.init(env_state, phase) for m in self.members)

    def act(self, carry, env_state, meas, phase):
        out = [m.act(c, env_state, meas, phase) for m, c in zip(self.members, carry)]
        tau = jnp.stack([o[0] for o in out])[self.index]
        return tau, tuple(o[1] for o in out)


def mixed(controllers) -> Mixed:
    """A Mixed controller of `controllers` (a sequence; episode member i applies the
    i-th's torques). They must share the environment and the gait period."""
    ms = tuple(controllers)
    if not ms or not all(isinstance(m, Controller) for m in ms):
        raise ValueError("mixed() needs one or more Controllers")
    if any(m.env is not ms[0].env for m in ms) or len({m.period for m in ms}) > 1:
        raise ValueError("mixed(): the controllers must share one environment and one "
                         "gait period (one gait's controllers)")
    return Mixed(ms)


@struct.dataclass
class Log:
    """Every log_every ms after the step, leading axis (S,) (and (B,) when batched)."""

    t: jax.Array  # (S,) episode clock [s]
    q: jax.Array  # (S, 19)
    v: jax.Array  # (S, 18)
    failed: jax.Array  # (S,) bool, sticky


def rollout(ctrl: Controller, state, n_steps: int, log_every: int = 10, record=None):
    """n_steps 1 ms steps of one robot from env state `state` (its clock is the
    episode clock). Returns (final state, Log, records); record(state, meas, carry,
    tau) -> pytree, if given, is stacked over the n_steps steps (else records = ())."""
    env = ctrl.env
    if n_steps % log_every:
        raise ValueError(f"log_every {log_every} must divide n_steps {n_steps}")

    def step(c, _):
        s, carry, failed = c
        meas, s = env.measure(s)
        phase = jnp.mod(s.t, ctrl.period) / ctrl.period
        tau, carry = ctrl.act(carry, s, meas, phase)
        rec = () if record is None else record(s, meas, carry, tau)
        s = env.step(s, tau)
        return (s, carry, failed | env.failure(s)), rec

    def block(c, _):
        c, recs = jax.lax.scan(step, c, None, log_every)
        s = c[0]
        return c, (Log(s.t, s.data.qpos, s.data.qvel, c[2]), recs)

    carry0 = ctrl.init(state, jnp.mod(state.t, ctrl.period) / ctrl.period)
    (state, _, _), (log, recs) = jax.lax.scan(block, (state, carry0, env.failure(state)),
                                              None, n_steps // log_every)
    recs = jax.tree.map(lambda r: r.reshape((-1,) + r.shape[2:]), recs)
    return state, log, recs


def start_state(env: SoloEnv, key, q, v, t0, wrench, t_push, tau0=None):
    """Env state at q (19,), v (18,) with the clock at t0, a 1 ms push of wrench (6,)
    centred on the step at t_push (inf: none), and tau0 (12,) the torques acting just
    before the start (SoloEnv.reset: what the first accelerometer reading feels)."""
    s = env.reset(key, q=q, v=v, tau=tau0).replace(t=jnp.asarray(t0, jnp.float32))
    return env.with_push(s, wrench, t_push - 0.5 * env.dt, env.dt)


# a batch of episode starts: the arguments of start_state, by name (evaluate.perturbed_starts)
START_KEYS = ("key", "q", "v", "t0", "wrench", "t_push", "tau0")


def start_from(env: SoloEnv, st: dict):
    """start_state from one episode's start {START_KEYS}."""
    return start_state(env, *(st[k] for k in START_KEYS))


def _sharded_with_replicated_first(fn, mesh):
    """jit(shard_map(fn)): the first argument replicated, the others split on axis 0."""
    if mesh.devices.size == 1:
        return jax.jit(fn)
    mapped = jax.shard_map(fn, mesh=mesh, in_specs=(P(), P(parallel.AXIS)),
                           out_specs=P(parallel.AXIS), check_vma=False)
    return jax.jit(mapped, out_shardings=NamedSharding(mesh, P(parallel.AXIS)))


@functools.lru_cache(maxsize=32)
def batched_rollout(env: SoloEnv, n_steps: int, log_every: int = 10, mesh=None, record=None):
    """Jitted f(ctrl, starts) -> (Log (B, S, ...), records (B, n_steps, ...)) over B
    episodes, sharded over mesh (default: all local devices; B must divide evenly).
    starts: dict key (B, 2) uint32, q (B, 19), v (B, 18), t0 (B,), wrench (B, 6),
    t_push (B,), tau0 (B, 12), and with a Mixed controller member (B,) int32, the member
    each episode applies. Cached: the same arguments give the same compiled function, and
    another controller of the same kind and sizes (other weights) does not recompile."""
    mesh = parallel.batch_mesh() if mesh is None else mesh

    def one(ctrl, st):
        if isinstance(ctrl, Mixed):  # each episode's member, from its start
            ctrl = ctrl.replace(index=st["member"])
        _, log, recs = rollout(ctrl, start_from(env, st), n_steps, log_every, record)
        return log, recs

    return _sharded_with_replicated_first(jax.vmap(one, in_axes=(None, 0)), mesh)


__all__ = ["Controller", "KINDS", "Log", "Mixed", "batched_rollout", "make_controller", "mixed",
           "n_hist_of", "START_KEYS", "rollout", "start_from", "start_state", "with_estimated",
           "with_gains"]
