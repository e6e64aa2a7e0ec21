"""What each action space gives for free: the expert's actions as a function of the phase
alone, replayed in closed loop.

    python -m experiments.phase_only --gaits trot jump bound --episodes 16 --seconds 5

The paper finds the torque policy unstable where the structured and PD policies are
stable, and credits the feedback built into eq. 3 and eq. 4. This measures that feedback
without any network: the NMPC expert runs in closed loop from perturbed starts (the
evaluation's, learning.evaluate.perturbed_starts) and its actions are recorded at 1 kHz
in each space (torque; structured tau_ff, q_d, v_d; PD target by eq. 5); each space's
actions are averaged per 1 ms phase bin of the gait period (after --skip s, so the start
transient is left out), giving a table a(phase) that ignores the state. Each table then
drives the robot alone (learning.evaluate.evaluate, ground-truth joints in eq. 3 / 4),
from the evaluation's own perturbed starts (another seed than the recording's).

A table is the limit of a policy that learned nothing of the state: in the torque space
it is open loop, in the structured and PD spaces it keeps eq. 3's kp, kd and eq. 4's
kp = 2, kd = 0.1 around a phase-indexed reference. Rows (experiments/results/
phase_only.json): per gait and space the success rate and fall times of the table, the
expert's from the same starts, and the L1 error of the table against the recorded
actions in units of each output's std (what a phase-only network's normalized test loss
would be, to set beside the trained policies' in train_time.json).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from learning import actions
from learning.controllers import gains_torque, gains_vector

SPACES = actions.SPACES


@struct.dataclass
class PhaseTable:
    """A controller (learning.controllers' protocol: init, act, env, period) whose action
    is table[bin(phase)], turned into a torque by the space's eq. (3, 4 or itself) with
    the true joints."""

    env: object = struct.field(pytree_node=False)
    period: float = struct.field(pytree_node=False)
    action_space: str = struct.field(pytree_node=False)
    table: jax.Array  # (P, action_dim)
    gains: jax.Array  # (4,) controllers.gains_vector: eq. 4 kp, kd; eq. 3 kp, kd

    def init(self, env_state, phase):
        del env_state, phase
        return ()

    def act(self, carry, env_state, meas, phase):
        del meas
        n = self.table.shape[0]
        a = self.table[jnp.mod(jnp.round(phase * n).astype(jnp.int32), n)]  # as tables()
        d = env_state.data
        return gains_torque(self.env, self.action_space, self.gains, a, d.qpos[7:],
                            d.qvel[6:]), carry


def record_expert(env, gait: str, starts: dict, seconds: float, command):
    """The expert in closed loop from `starts`: per 1 ms step t (N, S), and the actions
    of the three spaces {space: (N, S, dim)}, with the failure flags (N,)."""
    from centroidal.gaits import KNOT_DT
    from learning.controllers import START_KEYS, start_from
    from learning.evaluate import expert_for

    ex = expert_for(env, gait)

    def rec(s, act):
        tau, tau_ff, q_d, v_d = act
        q, v = s.data.qpos[7:], s.data.qvel[6:]
        return s, dict(t=s.t, torque=tau, structured=jnp.concatenate([tau_ff, q_d, v_d]),
                       pd=actions.pd_target(tau, q, v))

    def one(st, cmd):
        s = start_from(env, st)
        _, _, tr = ex.rollout(s, ex.blank(s, cmd), cmd, int(round(seconds / KNOT_DT)), 50, rec)
        return tr.records, tr.failed[-1]

    st = {k: jnp.asarray(starts[k]) for k in START_KEYS}
    cmd = jnp.broadcast_to(jnp.asarray(command, jnp.float32), (len(starts["t0"]), 3))
    recs, failed = jax.device_get(jax.jit(jax.vmap(one))(st, cmd))
    return recs, np.asarray(failed)


def tables(recs: dict, t0, period: float, dt: float, skip: float, keep) -> tuple[dict, dict]:
    """{space: (P, dim)} phase-bin means over the kept episodes' steps after `skip` s,
    and {space: L1 of table vs action in std units, mean over dims}."""
    t = np.asarray(recs["t"])
    n_bins = int(round(period / dt))
    use = ((t - np.asarray(t0)[:, None]) >= skip - 1e-9) & np.asarray(keep)[:, None]
    # the clock is float32: the nearest bin, not the floor, of each 1 ms step
    bins = np.rint(np.mod(t.astype(np.float64), period) / dt).astype(int) % n_bins
    out, err = {}, {}
    for space in SPACES:
        a = np.asarray(recs[space], np.float64)[use]  # (M, dim)
        b = bins[use]
        count = np.bincount(b, minlength=n_bins)
        if (count == 0).mean() > 0.05:
            raise SystemExit(f"{space}: {int((count == 0).sum())} of {n_bins} phase bins "
                             "have no sample; record longer (--record-seconds)")
        tab = np.stack([np.bincount(b, a[:, j], n_bins) / np.maximum(count, 1)
                        for j in range(a.shape[1])], 1)
        have = np.flatnonzero(count)  # a few empty bins: circular linear interpolation
        for j in range(tab.shape[1]):
            tab[:, j] = np.interp(np.arange(n_bins), have, tab[have, j], period=n_bins)
        std = a.std(0)
        std = np.where(std > 1e-4 + 1e-3 * np.abs(a.mean(0)), std, 1.0)  # normalize.py's floors
        out[space] = tab.astype(np.float32)
        err[space] = float(np.mean(np.abs(a - tab[b]) / std))
    return out, err


def run_gait(env, gait: str, episodes: int, seconds: float, record_seconds: float,
             skip: float, mesh=None) -> list[dict]:
    from centroidal.gaits import get_gait
    from experiments.results_io import device_name
    from learning import evaluate as E

    g = get_gait(gait)
    t_start = time.perf_counter()
    points = E.nominal_points(env, gait, mesh)
    rec_cfg = E.EvalConfig(gait=gait, episodes=episodes, seconds=record_seconds, seed=7)
    rec_starts = E.perturbed_starts(env, points, rec_cfg)
    print(f"[{gait}] recording the expert: {episodes} episodes x {record_seconds} s", flush=True)
    recs, failed = record_expert(env, gait, rec_starts, record_seconds, rec_cfg.command)
    keep = np.asarray(rec_starts["valid"], bool) & ~failed
    tabs, l1 = tables(recs, rec_starts["t0"], g.period, env.dt, skip, keep)
    print(f"[{gait}] {int(keep.sum())} episodes kept; phase-only L1 (std units): "
          + ", ".join(f"{s} {l1[s]:.3f}" for s in SPACES), flush=True)
    ctrls = {s: PhaseTable(env, g.period, s, jnp.asarray(tabs[s]), gains_vector(gait))
             for s in SPACES}
    cfg = E.EvalConfig(gait=gait, episodes=episodes, seconds=seconds)
    res = E.evaluate(env, ctrls, cfg, points=points, mesh=mesh, mixed=False,
                     progress=lambda m: print(f"[{gait}] {m}", flush=True))
    rows = []
    for name in ("expert",) + SPACES:
        r = res[name]
        rows.append({"device": device_name(), "gait": gait,
                     "controller": "nmpc" if name == "expert" else f"{name} phase table",
                     "action_space": "nmpc" if name == "expert" else name,
                     "n": r["n"], "success_rate": r["success_rate"],
                     "fall_time_s": r["fall_time_s"], "v_forward": r["v_forward"],
                     "seconds": seconds,
                     "phase_only_l1_std": None if name == "expert" else round(l1[name], 4),
                     "recorded_episodes": int(keep.sum()), "record_seconds": record_seconds,
                     "skip_s": skip})
        print(f"[{gait}] {rows[-1]['controller']:>22}: success {r['success_rate']:.0%} of "
              f"{r['n']}, falls (quartiles) {r['fall_time_s']}", flush=True)
    print(f"[{gait}] {time.perf_counter() - t_start:.0f} s", flush=True)
    return rows


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gaits", nargs="+", default=["trot", "jump", "bound"])
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seconds", type=float, default=5.0, help="closed-loop episode length")
    p.add_argument("--record-seconds", type=float, default=3.0,
                   help="expert episodes recorded for the tables")
    p.add_argument("--skip", type=float, default=0.5,
                   help="seconds of each recorded episode left out (the start transient)")
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or not a.seconds > 0 or not a.record_seconds > a.skip >= 0:
        p.error("need episodes >= 1, seconds > 0 and record-seconds > skip >= 0")
    return a


def main(argv=None) -> None:
    from centroidal.gaits import get_gait
    from experiments.results_io import write_results
    from mjx_solo.env import SoloEnv

    a = parse(argv)
    for gait in a.gaits:
        get_gait(gait)  # an unknown gait fails before any compile
    env = SoloEnv()
    rows = []
    for gait in a.gaits:
        rows += run_gait(env, gait, a.episodes, a.seconds, a.record_seconds, a.skip)
        if not a.no_write:  # after every gait: a run cut off keeps what it measured
            write_results("phase_only", rows, keys=("gait", "controller"),
                          complete=gait == a.gaits[-1])
    if not a.no_write:
        print("wrote experiments/results/phase_only.json")


if __name__ == "__main__":
    main()
