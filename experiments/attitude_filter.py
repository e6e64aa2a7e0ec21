"""How well the IMU's attitude filter (mjx_solo.sensors, measurement channels 30-32)
knows the tilt on collected expert rollouts, against the time constant.

For each dataset the filter is rerun on the recorded noisy accelerometer and gyro
(meas[..., 0:6], every rollout from its first step, as the sensors run it) for each
--tau, and its up vector is compared with the true one, R(q)^T e_z of the recorded base
quaternion. The tilt error is the angle between them [deg], reported by time since the
rollout's start (the first 50 ms, 50-300 ms, after 300 ms), with the error of the
accelerometer's direction alone (tau -> 0) beside it, and a check that the recorded
channels equal the rerun at the dataset's own tau.

    python -m experiments.attitude_filter --data runs/quick/trot/data [more ...]
        [--tau 0.1 0.25 0.5 1 2] [--gate 0.5] [--out experiments/results/attitude_filter]
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import results_io
from learning import store
from mjx_solo import sensors as S

WINDOWS = ((0.0, 0.05), (0.05, 0.3), (0.3, np.inf))


def true_up(q):
    """(..., 19) generalized positions -> (..., 3) world up in the base frame."""
    w, x, y, z = (q[..., 3 + i] for i in range(4))
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    # third row of R (body to world) = R^T e_z
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)


def rerun(meas, tau: float, dt: float = 1e-3, gate: float | None = None):
    """The filter's up vector (K, T, 3) rerun on recorded measurements (K, T, >= 6)."""
    cfg = replace(S.NoiseConfig(), attitude_tau=float(tau))
    if gate is not None:
        cfg = replace(cfg, attitude_gate=float(gate))

    def one(m):
        def step(c, mt):
            up, w, first = c
            up, w = S.attitude_update(cfg, up, w, mt[0:3], mt[3:6], jnp.where(first, 0.0, dt))
            return (up, w, jnp.array(False)), up
        c0 = (jnp.array([0.0, 0.0, 1.0]), jnp.zeros(()), jnp.array(True))
        return jax.lax.scan(step, c0, m)[1]

    return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(meas[..., :6], jnp.float32)))


def tilt_deg(a, b):
    cos = np.clip((a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)),
                  -1, 1)
    return np.degrees(np.arccos(cos))


def rows_for(gait: str, meas, q, taus, gates, dt=1e-3) -> list[dict]:
    up = true_up(q.astype(np.float64))
    t = np.arange(meas.shape[1]) * dt
    acc_err = tilt_deg(meas[..., 0:3], up)
    out = []
    for tau, gate in [(tau, g) for g in gates for tau in taus] + [(0.0, None)]:
        err = acc_err if tau == 0.0 else tilt_deg(rerun(meas, tau, dt, gate), up)
        row = dict(gait=gait, tau_s=float(tau), gate=gate, what="accelerometer alone"
                   if tau == 0.0 else "filter", n_rollouts=int(meas.shape[0]))
        for lo, hi in WINDOWS:
            sel = err[:, (t >= lo) & (t < hi)]
            key = f"{int(lo * 1000)}-{'end' if hi == np.inf else int(hi * 1000)}ms"
            row[f"median_deg_{key}"] = float(np.median(sel)) if sel.size else None
            row[f"p99_deg_{key}"] = float(np.percentile(sel, 99)) if sel.size else None
        out.append(row)
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", nargs="+", required=True, help="collected dataset folders")
    p.add_argument("--tau", nargs="+", type=float, default=[0.1, 0.25, 0.5, 1.0, 2.0])
    p.add_argument("--gate", nargs="+", type=float, default=[S.NoiseConfig().attitude_gate],
                   help="accelerometer weight widths (fractions of g) to rerun with")
    p.add_argument("--out", type=Path, default=Path("experiments/results/attitude_filter"))
    a = p.parse_args(argv)
    rows, checks = [], []
    for d in a.data:
        man = store.read_manifest(d)
        gait = man.get("config", {}).get("gait") or Path(d).parent.name
        arrays = store.load(d, fields=["meas", "q"])
        meas, q = arrays["meas"], arrays["q"]
        if meas.shape[-1] != S.N_MEAS:
            raise ValueError(f"{d}: measurements of {meas.shape[-1]} channels, expected "
                             f"{S.N_MEAS} (collected before the attitude channels?)")
        tau0 = S.NoiseConfig().attitude_tau
        diff = float(np.abs(rerun(meas, tau0) - meas[..., 30:33]).max())
        checks.append(dict(gait=gait, tau_s=tau0, max_abs_diff_recorded_vs_rerun=diff))
        rows += rows_for(gait, meas, q, a.tau, a.gate)
    keys = [k for k in rows[0] if k.startswith(("median", "p99"))]
    print(f"{'gait':6s} {'what':20s} {'tau':>5s} {'gate':>5s} "
          + " ".join(f"{k:>22s}" for k in keys))
    for r in rows:
        g = "" if r["gate"] is None else f"{r['gate']:.2f}"
        print(f"{r['gait']:6s} {r['what']:20s} {r['tau_s']:5.2f} {g:>5s} "
              + " ".join(f"{r[k]:22.3f}" for k in keys))
    for c in checks:
        print(f"{c['gait']}: recorded channels vs rerun at tau {c['tau_s']}: max |diff| "
              f"{c['max_abs_diff_recorded_vs_rerun']:.2e}")
    results_io.write_results("attitude_filter", rows, out_dir=a.out,
                             merge_other_devices=False, checks=checks, data=list(a.data))
    return dict(rows=rows, checks=checks)


if __name__ == "__main__":
    main()
