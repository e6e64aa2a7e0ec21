"""Batched expert data collection from contact-consistent perturbations (Algorithm 1).

    python -m learning.collect --gait trot --samples 264450 --out data/trot

1. Nominal: the expert runs from q0 with the gait's command; its state at every replan
   time in [skip_s, skip_s + nominal_s) is a start point (with the planned contacts).
2. Rollout r starts at point (r // per_point) mod n_points, perturbed by eq. 6-7 with
   key fold_in(seed, r) (learning.perturb, scales x `scale`; the feet in contact are
   the planned stance feet and any foot within contact_tol of the floor), the expert
   cold-started there and run for episode_s; every 1 ms step is recorded
   (learning.schema). A rollout whose start is invalid (a foot pushed more than 2 mm
   deeper into the floor) or that fails (SoloEnv.failure, sticky) is dropped whole and
   counted.
3. Rollouts run `batch` at a time, vmapped and split over all local devices; each batch
   is one shard (learning.store): atomic, checksummed, resumable, deterministic.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from centroidal import mpc as MPC
from centroidal.gaits import get_gait
from learning import actions, store
from learning import perturb as P
from mjx_solo import parallel
from mjx_solo.env import SoloEnv

DEFAULT_VELOCITY = {"trot": 0.5, "bound": 0.3, "jump": 0.0, "stand": 0.0}
# the paper's dataset sizes (samples)
PAPER_SAMPLES = {"trot": 264_450, "jump": 266_350, "bound": 220_500}
START_TORQUES = ("nominal", "zero")


def check_start_torque(value: str, where: str) -> None:
    if value not in START_TORQUES:
        raise ValueError(f"{where}.start_torque must be one of {START_TORQUES}, got {value!r}")


def start_torques(points: dict, p, how: str) -> np.ndarray:
    """(len(p), 12) float32 torques before the starts at points p: the nominal
    trajectory's there (points["tau"]) or zeros."""
    check_start_torque(how, "start_torque")
    if how == "zero":
        return np.zeros((len(p), 12), np.float32)
    if "tau" not in points:
        raise ValueError("these start points hold no torques (written before they were "
                         "recorded): recompute them, or use start_torque 'zero'")
    return np.asarray(points["tau"], np.float32)[p]


@dataclass(frozen=True)
class CollectConfig:
    gait: str = "trot"
    velocity: float | None = None  # forward command [m/s]; None: DEFAULT_VELOCITY
    skip_s: float = 0.5  # start-up transient of the nominal, not used as start points
    nominal_s: float = 2.0  # span of the nominal trajectory whose replan times are starts
    per_point: int = 2  # perturbed starts per replanning point
    episode_s: float = 3.0  # length of each rollout
    scale: float = 0.1  # multiplier of the public perturbation scales (see README)
    scales: P.PerturbScales | None = None  # None: the gait's public scales
    batch: int = 64  # rollouts per jitted call and per shard (multiple of the devices)
    seed: int = 0
    pd_gains: actions.PDGains = field(default_factory=actions.PDGains)
    expert: MPC.ExpertConfig | None = None  # None: ExpertConfig(gait)
    contact_tol: float = 5e-3  # m: a foot this close to the floor counts as in contact
    # DAgger (learning.dagger): the applied torque is beta * expert + (1 - beta) * learner,
    # the recorded action the expert's; 1: the expert drives (Algorithm 1)
    beta: float = 1.0
    learner: str = ""  # what the learner is (a run directory), recorded in the manifest
    # torques acting just before a rollout's start, which its first accelerometer reading
    # feels (SoloEnv.reset): "nominal", the nominal trajectory's at the start point;
    # "zero", a limp robot (near free fall in stance; datasets before this field)
    start_torque: str = "nominal"

    def resolved(self) -> CollectConfig:
        c = self
        if c.velocity is None:
            c = dataclasses.replace(c, velocity=DEFAULT_VELOCITY.get(c.gait, 0.3))
        if c.scales is None:
            c = dataclasses.replace(c, scales=P.public_scales(c.gait))
        if c.expert is None:
            c = dataclasses.replace(c, expert=MPC.ExpertConfig(gait=c.gait))
        get_gait(c.gait)  # unknown gait: a clear error now, not deep in a trace
        if c.expert.gait != c.gait:
            raise ValueError(f"expert.gait {c.expert.gait!r} differs from gait {c.gait!r}")
        for name in ("nominal_s", "episode_s"):
            if not getattr(c, name) > 0:
                raise ValueError(f"CollectConfig.{name} must be > 0, got {getattr(c, name)}")
        if not 0.0 <= c.beta <= 1.0:
            raise ValueError(f"CollectConfig.beta must be in [0, 1], got {c.beta}")
        check_start_torque(c.start_torque, "CollectConfig")
        if c.skip_s < 0 or c.per_point < 1 or c.batch < 1:
            raise ValueError("CollectConfig needs skip_s >= 0, per_point >= 1, batch >= 1")
        c.scales.scaled(c.scale).validate()
        return c

    def perturb_scales(self) -> P.PerturbScales:
        """The sigmas a start is perturbed with: the gait's scales x scale."""
        c = self.resolved()
        return c.scales.scaled(c.scale)

    def to_json(self) -> dict:
        d = json_ready(dataclasses.asdict(self.resolved()))
        if d["beta"] == 1.0:  # the expert alone: the manifest of Algorithm 1 as before
            del d["beta"], d["learner"]
        return d


def json_ready(x):
    if isinstance(x, dict):
        return {k: json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    return x


class Collector:
    """Static part of a collection run: environment, expert, nominal start points, and
    for DAgger (config.beta < 1) the learner (a learning.controllers.Controller for the
    gait) whose torque is mixed into the applied one; the recorded action stays the
    expert's at the states the mixture visits."""

    def __init__(self, config: CollectConfig, env: SoloEnv | None = None, mesh=None,
                 learner=None):
        self.config = c = config.resolved()
        if (c.beta < 1.0) != (learner is not None):
            raise ValueError("a learner is needed exactly when CollectConfig.beta < 1 (got "
                             f"beta {c.beta} and {'a' if learner is not None else 'no'} "
                             "learner)")
        if learner is not None and abs(learner.period - get_gait(c.gait).period) > 1e-9:
            raise ValueError(f"the learner was built for another gait than {c.gait!r}")
        self.learner = learner
        self.env = env or SoloEnv()
        self.expert = MPC.Expert(self.env, c.expert)
        self.kin = self.expert.kin
        self.command = jnp.array([c.velocity, 0.0, 0.0], jnp.float32)
        self.scales = c.perturb_scales()
        self.n_replans = int(round(c.episode_s / 0.05))
        self.mesh = parallel.batch_mesh() if mesh is None else mesh
        parallel.check_divisible(c.batch, self.mesh)
        self._batch_fn = parallel.sharded(jax.vmap(self._one), self.mesh)
        self.points = None

    # ------------------------------------------------------------ nominal
    def nominal(self) -> dict:
        """Start points along the nominal trajectory: t (P,), q (P, 19), v (P, 18),
        contact (P, 4), tau (P, 12) the torque applied at each point. The nominal is one
        unperturbed rollout of the batch function (one graph to compile); raises if the
        expert falls on it."""
        c, env = self.config, self.env
        n_skip = int(round(c.skip_s / 0.05))
        n_pts = int(round(c.nominal_s / 0.05))
        if n_skip + n_pts > self.n_replans:
            raise ValueError(f"skip_s + nominal_s ({c.skip_s + c.nominal_s} s) must not "
                             f"exceed episode_s ({c.episode_s} s): the nominal is one episode")
        b = c.batch
        q0 = jnp.broadcast_to(jnp.asarray(env.q0, jnp.float32), (b, 19))
        args = (jax.random.split(jax.random.PRNGKey(c.seed), b), jnp.zeros(b), q0,
                jnp.zeros((b, 18)), jnp.zeros((b, 4)), jnp.zeros((b, 12)), jnp.zeros(b),
                jnp.ones(b))  # beta 1: the expert alone, also for a DAgger collector
        recs, failed, _, plan_contact = jax.device_get(self._batch_fn(
            *parallel.shard_batch(args, self.mesh)))
        if failed[0].any():
            t_fail = (np.argmax(failed[0]) + 1) * 0.05
            raise RuntimeError(f"the {c.gait} expert falls on its own nominal trajectory "
                               f"(by t = {t_fail:.2f} s); no start points to perturb")
        r = np.arange(n_skip, n_skip + n_pts)
        steps = r * self.expert.steps_per_replan
        self.points = dict(t=(r * 0.05).astype(np.float32), q=recs["q"][0, steps],
                           v=recs["v"][0, steps], contact=plan_contact[0, r],
                           tau=recs["tau"][0, steps])
        return self.points

    # ------------------------------------------------------------ rollouts
    def _record(self, s, act):
        env, g = self.env, self.expert.gait
        tau, tau_ff, q_d, v_d = act
        meas, s = env.measure(s)
        q, v = s.data.qpos, s.data.qvel
        rec = dict(state=env.state_vector(s), phase=jnp.mod(s.t, g.period) / g.period,
                   meas=meas, q=q, v=v, tau=tau, tau_ff=tau_ff, q_des=q_d, v_des=v_d,
                   pd_target=actions.pd_target(tau, q[7:], v[6:], self.config.pd_gains))
        return s, rec

    def _driver(self, s, beta):
        """Expert.rollout's driver for DAgger (None without a learner): the learner acts
        on what the record saw (state, noisy measurement, phase); beta () traced, so
        the nominal (beta 1) runs in the same compiled rollout."""
        ln = self.learner
        if ln is None:
            return None

        def drive(carry, s, act, rec):
            tau_l, carry = ln.act_core(carry, rec["state"], rec["meas"], rec["phase"],
                                       s.data.qpos[7:], s.data.qvel[6:])
            return beta * act[0] + (1.0 - beta) * tau_l, carry

        return ln.init(s, jnp.mod(s.t, ln.period) / ln.period), drive

    def _one(self, key, t0, q, v, contact, tau0, scale, beta):
        """One rollout from q (+) scale * perturbation, tau0 (12,) the torques before its
        start: (records (T, ...), failed by the end of each replan period (R,), start_ok
        (), planned contacts (R, 4))."""
        k_p, k_env = jax.random.split(key)
        q1, v1, start_ok = P.perturbed_start(self.kin, k_p, q, v, contact, self.scales, scale,
                                             self.config.contact_tol)
        s = self.env.reset(k_env, q=q1, v=v1, tau=tau0).replace(t=t0)
        mpc = self.expert.blank(s, self.command)
        _, _, traj = self.expert.rollout(s, mpc, self.command, self.n_replans, 50,
                                         record=self._record,
                                         driver=self._driver(s, beta))
        failed = traj.failed.reshape(self.n_replans, -1)[:, -1] | ~start_ok
        return traj.records, failed, start_ok, traj.plan_contact

    def run_batch(self, index: int, factor: float = 1.0):
        """Rollouts index*batch ... (index+1)*batch - 1, perturbations x factor (on top
        of the configured scale; no recompile): (kept arrays, n dropped, info), info
        with the failed-by-period flags (batch, R) and the invalid starts."""
        c = self.config
        if self.points is None:
            self.nominal()
        pts = self.points
        ids = index * c.batch + np.arange(c.batch)
        p = (ids // c.per_point) % len(pts["t"])
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(c.seed), i))(ids)
        args = (keys, pts["t"][p], pts["q"][p], pts["v"][p], pts["contact"][p],
                start_torques(pts, p, c.start_torque), np.full(c.batch, factor, np.float32),
                np.full(c.batch, c.beta, np.float32))
        args = parallel.shard_batch(jax.tree.map(jnp.asarray, args), self.mesh)
        recs, failed, start_ok, _ = jax.device_get(self._batch_fn(*args))
        keep = ~np.asarray(failed)[:, -1]
        arrays = {k: np.asarray(a)[keep] for k, a in recs.items()}
        arrays["rollout_id"] = ids[keep].astype(np.int64)
        arrays["t0"] = pts["t"][p][keep].astype(np.float32)
        info = dict(invalid_starts=int((~np.asarray(start_ok)).sum()),
                    failed=np.asarray(failed))
        return arrays, int((~keep).sum()), info


def collect(config: CollectConfig, out, samples: int, overwrite=False, progress=True,
            max_batches: int | None = None, collector: Collector | None = None,
            learner=None) -> dict:
    """Collect batches until `samples` kept samples are stored in `out` (resuming what
    is there); returns the manifest. max_batches stops early (the manifest then stays
    incomplete); collector reuses a Collector built for this config (and its compiled
    rollout); learner: the DAgger learner (config.beta < 1), see Collector."""
    col = collector or Collector(config, learner=learner)
    if col.config != config.resolved():
        raise ValueError("collector was built for another configuration")
    writer = store.ShardWriter(out, col.config.to_json(), store.versions(), overwrite,
                               expert=json_ready(col.expert.parameters()))
    steps = col.n_replans * col.expert.steps_per_replan  # samples per rollout
    per_batch_max = col.config.batch * steps
    bar = _progress(progress, samples)
    bar.update(writer.totals()["samples"])
    index, t_start, new = 0, time.perf_counter(), 0
    while writer.totals()["samples"] < samples:
        if max_batches is not None and index >= max_batches:
            break
        if index not in writer.done:
            arrays, dropped, info = col.run_batch(index)
            writer.write(index, arrays, dropped, dict(invalid_starts=info["invalid_starts"]))
            got = len(arrays["rollout_id"]) * steps
            new += got
            tot = writer.totals()
            kept = tot["kept_rollouts"] / max(tot["kept_rollouts"] + tot["dropped_rollouts"], 1)
            bar.update(got)
            bar.set_postfix(rollouts=tot["kept_rollouts"] + tot["dropped_rollouts"],
                            kept=f"{kept:.0%}",
                            samples_s=f"{new / (time.perf_counter() - t_start):.0f}")
            if tot["kept_rollouts"] == 0 and index >= 3:
                raise RuntimeError(f"no rollout kept in {index + 1} batches: the expert fails "
                                   f"from every perturbed start; lower --scale")
        index += 1
        if index > 1000 * max(1, samples // per_batch_max):
            raise RuntimeError("collection does not converge to the requested size")
    bar.close()
    if writer.totals()["samples"] >= samples:
        return writer.finish(wall_s=time.perf_counter() - t_start)
    return writer.manifest


def _progress(enabled: bool, total: int):
    from tqdm import tqdm

    return tqdm(total=total, unit="sample", disable=not enabled, smoothing=0.1,
                dynamic_ncols=True)


def main(argv=None) -> None:
    import argparse

    p = argparse.ArgumentParser(description="Collect expert data from perturbed starts.")
    p.add_argument("--gait", default="trot")
    p.add_argument("--out", required=True, help="dataset directory (resumed if it exists)")
    p.add_argument("--samples", type=int, default=None,
                   help="kept samples to collect (default: the paper's size for the gait)")
    p.add_argument("--velocity", type=float, default=None)
    p.add_argument("--batch", type=int, default=CollectConfig.batch)
    p.add_argument("--episode-s", type=float, default=CollectConfig.episode_s)
    p.add_argument("--nominal-s", type=float, default=CollectConfig.nominal_s)
    p.add_argument("--per-point", type=int, default=CollectConfig.per_point)
    p.add_argument("--scale", type=float, default=CollectConfig.scale)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    cfg = CollectConfig(gait=a.gait, velocity=a.velocity, batch=a.batch, episode_s=a.episode_s,
                        nominal_s=a.nominal_s, per_point=a.per_point, scale=a.scale,
                        seed=a.seed)
    samples = a.samples or PAPER_SAMPLES.get(a.gait, 100_000)
    man = collect(cfg, a.out, samples, overwrite=a.overwrite)
    print(json.dumps(man.get("totals", {})))


__all__ = ["CollectConfig", "Collector", "PAPER_SAMPLES", "collect"]

if __name__ == "__main__":
    main()
