"""Closed-loop evaluation of learned controllers and of the NMPC expert (section 4).

Notation: N episodes (a multiple of the device count), each `seconds` long at 1 kHz,
logged every log_every ms (S = seconds / (log_every dt) rows); v_cmd the gait's
forward command (learning.collect.DEFAULT_VELOCITY); v_fwd the base velocity along
the heading (world velocity rotated by the base yaw).
    starts: episode i starts at nominal point i mod P (Collector.nominal), perturbed by
      eq. 6-7 (learning.perturb at the collection scales x scale, key fold_in(seed, i));
      the episode clock starts at the point's t, so the gait phase continues. A start
      with a foot more than 2 mm in the floor is invalid (as in collection): with
      EvalConfig.redraw (default) it is replaced by the next draw (keys N, N+1, ...,
      each on point draw mod P), so all N episodes start valid and the first N draws
      are the same starts as without; without redraw it runs and is left out.
    success: no SoloEnv.failure (height outside [0.15, 1] m, tilt > 30 deg, body
      contact) at any 1 ms step of the episode.
    v_forward: mean of v_fwd over the second half; velocity_error |v_forward - v_cmd|
      and velocity_error_expert |v_forward - v_forward of the expert from the same
      start| are averaged over the successful episodes (both successful for the latter).
Push recovery and compute time are in learning.push. `evaluate` is the top-level
entry (it jits, through controllers.batched_rollout and expert_rollout); on a GPU it
runs the learned controllers as one batch (run_mixed), on a CPU one after another.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from centroidal import kinematics as K
from centroidal import mpc as MPC
from centroidal.gaits import KNOT_DT, get_gait
from learning import collect
from learning import perturb as P
from learning.controllers import START_KEYS, Controller, Log, batched_rollout, start_from
from learning.controllers import mixed as mixed_controller
from mjx_solo import parallel
from mjx_solo.env import SoloEnv, quat_yaw


@dataclass(frozen=True)
class EvalConfig:
    gait: str = "trot"
    episodes: int = 100
    seconds: float = 10.0
    scale: float = 1.0  # x the collection's perturbation scales (0: nominal starts)
    seed: int = 12345  # not collection's seed 0: evaluation starts differ from the data's
    log_every: int = 10  # ms between logged rows (divides 50)
    velocity: float | None = None  # None: the collection default of the gait
    # torques acting just before a start, felt by the first accelerometer reading
    # (SoloEnv.reset): "nominal", the nominal trajectory's at the start point, or "zero"
    # (a limp robot: near free fall, as every start before start torques were recorded)
    start_torque: str = "nominal"
    # replace invalid starts by further draws (N valid episodes), else leave them out
    redraw: bool = True

    def resolved(self) -> EvalConfig:
        get_gait(self.gait)  # a clear error for an unknown gait
        collect.check_start_torque(self.start_torque, "EvalConfig")
        v = collect.DEFAULT_VELOCITY.get(self.gait, 0.3) if self.velocity is None \
            else self.velocity
        if self.episodes < 1 or not self.seconds > 0 or self.scale < 0:
            raise ValueError(f"need episodes >= 1, seconds > 0, scale >= 0; got "
                             f"{self.episodes}, {self.seconds}, {self.scale}")
        n_rep = self.seconds / KNOT_DT
        if abs(n_rep - round(n_rep)) > 1e-6:
            raise ValueError(f"seconds must be a multiple of {KNOT_DT} s (the expert "
                             f"replans every {KNOT_DT} s), got {self.seconds}")
        if 50 % self.log_every:
            raise ValueError(f"log_every must divide 50, got {self.log_every}")
        return replace(self, velocity=float(v))

    @property
    def command(self) -> np.ndarray:
        return np.array([self.resolved().velocity, 0.0, 0.0], np.float32)


def nominal_points(env: SoloEnv, gait: str, mesh=None) -> dict:
    """Collector(...).nominal() start points t (P,), q (P, 19), v (P, 18), contact (P, 4),
    tau (P, 12), with a batch of one robot per device (the nominal is one unperturbed rollout)."""
    mesh = parallel.batch_mesh() if mesh is None else mesh
    c = collect.CollectConfig(gait=gait, batch=mesh.devices.size)
    c = collect.CollectConfig(gait=gait, batch=mesh.devices.size,
                              episode_s=c.skip_s + c.nominal_s)
    return collect.Collector(c, env, mesh).nominal()


@functools.lru_cache(maxsize=8)
def kinematics(env: SoloEnv) -> K.Kinematics:
    """One Kinematics per environment (so the jitted perturbation is shared)."""
    return K.Kinematics.from_env(env)


@functools.lru_cache(maxsize=8)
def expert_for(env: SoloEnv, gait: str) -> MPC.Expert:
    """One Expert per (environment, gait), so its compiled rollouts are reused."""
    return MPC.Expert(env, gait)


@functools.lru_cache(maxsize=8)
def _perturb_fn(kin: K.Kinematics, scales: P.PerturbScales):
    def one(key, q, v, contact, factor):
        k_p, k_env = jax.random.split(key)
        return (k_env, *P.perturbed_start(kin, k_p, q, v, contact, scales, factor))
    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None)))


MAX_DRAW_ROUNDS = 16  # redraw: at most this many rounds of N draws before giving up


def perturbed_starts(env: SoloEnv, points: dict, cfg: EvalConfig) -> dict:
    """Episode starts (numpy): key (N, 2), q (N, 19), v (N, 18), t0 (N,), valid (N,),
    yaw0 (N,) heading at the start, wrench (N, 6) zero, t_push (N,) inf (no push),
    point (N,) the index of the nominal point each episode starts from, tau0 (N, 12)
    the torques before the start (cfg.start_torque: the point's nominal ones, or zero),
    draw (N,) the draw each start is (its key fold_in(seed, draw)); with cfg.redraw every
    start is valid (n_redrawn: the invalid draws replaced), else valid marks the invalid
    ones. Every entry is an (N, ...) array."""
    cfg = cfg.resolved()
    n = cfg.episodes
    fn = _perturb_fn(kinematics(env), collect.CollectConfig(gait=cfg.gait).perturb_scales())
    parts, have, rounds = [], 0, 0
    while have < n:  # rounds of n draws: one compiled shape
        if rounds == MAX_DRAW_ROUNDS:
            raise ValueError(
                f"only {have} of {rounds * n} perturbed {cfg.gait} starts are valid (no foot "
                f"more than 2 mm in the floor) at scale {cfg.scale}; lower EvalConfig.scale "
                "or set redraw=False to run the invalid ones and leave them out")
        ids = np.arange(rounds * n, (rounds + 1) * n)
        p = ids % len(points["t"])
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(cfg.seed), i))(ids)
        k, q, v, ok = jax.device_get(fn(
            keys, *(jnp.asarray(points[f][p], jnp.float32) for f in ("q", "v", "contact")),
            jnp.float32(cfg.scale)))
        ok = np.asarray(ok, bool)
        keep = np.ones(n, bool) if not cfg.redraw else ok & (np.cumsum(ok) <= n - have)
        parts.append(dict(draw=ids[keep], key=np.asarray(k)[keep], q=np.asarray(q)[keep],
                          v=np.asarray(v)[keep], valid=ok[keep]))
        have += int(keep.sum())
        rounds += 1
    s = {f: np.concatenate([d[f] for d in parts]) for f in parts[0]}
    p = s["draw"] % len(points["t"])
    yaw0 = np.asarray(jax.vmap(quat_yaw)(jnp.asarray(s["q"][:, 3:7])))
    return dict(s, t0=np.asarray(points["t"][p], np.float32), yaw0=yaw0,
                wrench=np.zeros((n, 6), np.float32), t_push=np.full(n, np.inf, np.float32),
                point=p, tau0=collect.start_torques(points, p, cfg.start_torque))


def n_redrawn(starts: dict) -> int:
    """The invalid draws perturbed_starts replaced before these starts (0 without redraw,
    or for starts made elsewhere without a draw index): the draws up to the last one
    kept, less the starts."""
    if "draw" not in starts:
        return 0
    return int(starts["draw"][-1]) + 1 - len(starts["draw"])


def _device_args(starts: dict, mesh):
    return parallel.shard_batch({k: jnp.asarray(starts[k]) for k in START_KEYS}, mesh)


def run_controller(ctrl: Controller, starts: dict, seconds: float, log_every: int = 10,
                   mesh=None, record=None):
    """Log (N, S, ...) of the controller from the starts (numpy on return); with a
    record function (controllers.rollout), (Log, records (N, steps, ...))."""
    mesh = parallel.batch_mesh() if mesh is None else mesh
    parallel.check_divisible(len(starts["t0"]), mesh)
    fn = batched_rollout(ctrl.env, int(round(seconds / ctrl.env.dt)), log_every, mesh, record)
    log, recs = jax.device_get(fn(ctrl, _device_args(starts, mesh)))
    return log if record is None else (log, recs)


def run_mixed(controllers: dict[str, Controller], starts: dict, seconds: float,
              log_every: int = 10, mesh=None) -> dict[str, Log]:
    """{name: Log (N, S, ...)} of every controller from the same N starts, as one batched
    rollout of M N episodes (controllers.Mixed: member m's episodes are rows m N to
    (m + 1) N - 1), one compile for all. The same episodes as run_controller of each
    (float rounding aside); what differs is the cost (see controllers.Mixed)."""
    names = list(controllers)
    ctrl = mixed_controller(controllers.values())
    mesh = parallel.batch_mesh() if mesh is None else mesh
    n = len(starts["t0"])
    parallel.check_divisible(n, mesh)
    tiled = {k: np.concatenate([np.asarray(starts[k])] * len(names)) for k in START_KEYS}
    tiled["member"] = np.repeat(np.arange(len(names), dtype=np.int32), n)
    fn = batched_rollout(ctrl.env, int(round(seconds / ctrl.env.dt)), log_every, mesh)
    log, _ = jax.device_get(fn(ctrl, parallel.shard_batch(
        {k: jnp.asarray(a) for k, a in tiled.items()}, mesh)))
    return {name: jax.tree.map(lambda a, m=m: a[m * n:(m + 1) * n], log)
            for m, name in enumerate(names)}


def mixed_by_default() -> bool:
    """Whether evaluate batches the learned controllers together when not told: on an
    accelerator, where a larger batch costs little more time (not on a CPU)."""
    return jax.default_backend() != "cpu"


@functools.lru_cache(maxsize=8)
def expert_rollout(expert: MPC.Expert, n_replans: int, log_every: int = 10, mesh=None):
    """Jitted, sharded f(starts, command (N, 3)) -> Log (N, S, ...) of the expert
    (Expert.rollout from a blank MPC state: the first replan solves cold)."""
    env = expert.env
    mesh = parallel.batch_mesh() if mesh is None else mesh

    def one(st, command):
        s = start_from(env, st)
        _, _, tr = expert.rollout(s, expert.blank(s, command), command, n_replans, log_every)
        return Log(tr.t, tr.q, tr.v, tr.failed)

    return parallel.sharded(jax.vmap(one), mesh)


def run_expert(expert: MPC.Expert, starts: dict, seconds: float, command,
               log_every: int = 10, mesh=None) -> Log:
    mesh = parallel.batch_mesh() if mesh is None else mesh
    n = len(starts["t0"])
    parallel.check_divisible(n, mesh)
    fn = expert_rollout(expert, int(round(seconds / KNOT_DT)), log_every, mesh)
    cmd = jnp.broadcast_to(jnp.asarray(command, jnp.float32), (n, 3))
    return jax.device_get(fn(_device_args(starts, mesh), parallel.shard_batch(cmd, mesh)))


def episode_metrics(log: Log, t0, seconds: float, v_cmd: float) -> dict:
    """Per episode (numpy, (N,)): success, v_forward, velocity_error, height (the mean
    base height over the second half), min_height over the whole episode and fall_time
    (seconds from the start to the first failed log entry; NaN for a success)."""
    t, q, v = (np.asarray(a) for a in (log.t, log.q, log.v))
    second = (t - np.asarray(t0)[:, None]) >= 0.5 * seconds - 1e-6  # (N, S)
    w = second / second.sum(1, keepdims=True)
    yaw = np.asarray(jax.vmap(jax.vmap(quat_yaw))(jnp.asarray(q[..., 3:7])))
    v_fwd = np.cos(yaw) * v[..., 0] + np.sin(yaw) * v[..., 1]
    v_mean = (w * v_fwd).sum(1)
    failed = np.asarray(log.failed, bool)
    first = np.argmax(failed, axis=1)  # the flag is sticky: its first True
    fall = np.where(failed[:, -1], np.take_along_axis(t, first[:, None], 1)[:, 0]
                    - np.asarray(t0), np.nan)
    return dict(success=~failed[:, -1], v_forward=v_mean,
                velocity_error=np.abs(v_mean - v_cmd), height=(w * q[..., 2]).sum(1),
                min_height=q[..., 2].min(1), fall_time=fall)


def _mean(x, mask) -> float | None:
    return float(np.mean(x[mask])) if mask.any() else None


def summarize(m: dict, valid, expert: dict | None = None, n_redrawn: int = 0) -> dict:
    """Aggregate episode_metrics over the valid starts (means over successes; None
    where no episode qualifies); n_redrawn: the invalid draws replaced before these
    starts (perturbed_starts). fall_time_s: the falls' times from their starts, as
    quartiles [25%, 50%, 75%] (None without a fall): falls in the first second point at
    the start, late ones at a drift."""
    valid = np.asarray(valid, bool)
    ok = m["success"] & valid
    out = dict(n=int(valid.sum()), n_invalid=int((~valid).sum()), n_redrawn=int(n_redrawn),
               success_rate=float(ok.sum() / max(valid.sum(), 1)),
               velocity_error=_mean(m["velocity_error"], ok),
               v_forward=_mean(m["v_forward"], ok), height=_mean(m["height"], ok))
    fell = valid & ~m["success"]
    out["fall_time_s"] = ([round(float(x), 3) for x in
                           np.percentile(m["fall_time"][fell], [25, 50, 75])]
                          if fell.any() else None)
    if expert is not None:
        both = ok & expert["success"]
        out["velocity_error_expert"] = _mean(np.abs(m["v_forward"] - expert["v_forward"]), both)
    return out


def episode_rows(metrics: dict, starts: dict) -> list[dict]:
    """One row per valid episode of episode_metrics: {episode, point, success,
    fall_time_s (None for a success), v_forward, min_height}; which starts fail, to
    compare seeds or controllers start by start (invalid starts are left out)."""
    rows = []
    for i in np.flatnonzero(np.asarray(starts["valid"], bool)):
        fall = float(metrics["fall_time"][i])
        draw = {"draw": int(starts["draw"][i])} if "draw" in starts else {}
        rows.append(dict(episode=int(i), **draw, point=int(starts["point"][i]),
                         success=bool(metrics["success"][i]),
                         fall_time_s=None if np.isnan(fall) else round(fall, 3),
                         v_forward=round(float(metrics["v_forward"][i]), 4),
                         min_height=round(float(metrics["min_height"][i]), 4)))
    return rows


def evaluate(env: SoloEnv, controllers: dict[str, Controller], cfg: EvalConfig,
             points: dict | None = None, with_expert: bool = True, mesh=None,
             progress=print, record=None, mixed: bool | None = None) -> dict:
    """Run every controller (name -> Controller) and, if with_expert, the expert from
    the same starts. mixed: the controllers as one batched rollout (run_mixed; default
    mixed_by_default(): on a GPU), not one rollout each; not with record. Returns
    {"starts", "expert": summary | None, name: summary, ...,
    "metrics": {name: episode_metrics}, "logs": {name: Log}, "records": {name: ...}}.
    points: nominal start points (default nominal_points(env, cfg.gait)); record: see
    controllers.rollout (records of the learned controllers)."""
    cfg = cfg.resolved()
    mixed = (mixed_by_default() and record is None) if mixed is None else bool(mixed)
    if mixed and record is not None:
        raise ValueError("evaluate: records come from one rollout per controller: "
                         "leave mixed off (or None) with record")
    mesh = parallel.batch_mesh() if mesh is None else mesh
    parallel.check_divisible(cfg.episodes, mesh)
    for name, c in controllers.items():
        if abs(c.period - get_gait(cfg.gait).period) > 1e-9:
            raise ValueError(f"controller {name!r} was built for another gait's period")
    expert = expert_for(env, cfg.gait) if with_expert else None
    if points is None:
        progress(f"[eval] nominal {cfg.gait} trajectory (start points)")
        points = nominal_points(env, cfg.gait, mesh)
    starts = perturbed_starts(env, points, cfg)
    redrawn = n_redrawn(starts)
    out, metrics = dict(starts=starts, expert=None, logs={}, records={}), {}
    if expert is not None:
        progress(f"[eval] expert: {cfg.episodes} episodes x {cfg.seconds} s")
        log = out["logs"]["expert"] = run_expert(expert, starts, cfg.seconds, cfg.command,
                                                 cfg.log_every, mesh)
        metrics["expert"] = episode_metrics(log, starts["t0"], cfg.seconds, cfg.velocity)
        out["expert"] = summarize(metrics["expert"], starts["valid"], None, redrawn)
        progress(f"[eval] expert: {out['expert']}")
    if mixed and controllers:
        progress(f"[eval] {', '.join(controllers)} as one batch: {len(controllers)} x "
                 f"{cfg.episodes} episodes x {cfg.seconds} s")
        logs = run_mixed(controllers, starts, cfg.seconds, cfg.log_every, mesh)
    for name, c in controllers.items():
        if mixed:
            log = logs[name]
        else:
            progress(f"[eval] {name}: {cfg.episodes} episodes x {cfg.seconds} s")
            log = run_controller(c, starts, cfg.seconds, cfg.log_every, mesh, record)
        if record is not None:
            log, out["records"][name] = log
        out["logs"][name] = log
        metrics[name] = episode_metrics(log, starts["t0"], cfg.seconds, cfg.velocity)
        out[name] = summarize(metrics[name], starts["valid"], metrics.get("expert"), redrawn)
        progress(f"[eval] {name}: {out[name]}")
    out["metrics"] = metrics
    return out


__all__ = ["EvalConfig", "episode_metrics", "episode_rows", "evaluate", "expert_for",
           "expert_rollout", "mixed_by_default", "n_redrawn", "nominal_points", "perturbed_starts",
           "run_controller", "run_expert", "run_mixed", "summarize"]
