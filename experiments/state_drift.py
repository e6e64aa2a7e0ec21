"""Which of a policy's state inputs leaves its training distribution before a fall.

    python -m experiments.state_drift --gait bound --policy RUN[@SEED] \\
        [--estimator RUN] [--points FILE] [--episodes 100] [--seconds 10] \\
        [--results-dir DIR] [--no-write]

Runs learning.evaluate for the policy on the true state (and, with --estimator, on the
estimator's state) from the evaluation's perturbed starts, and reads the first 35
components of the paper's state (height, orientation without yaw, base velocities,
joint positions and velocities; the feet positions are left out) from the 10 ms logs of
each episode. Each component is scored in units of the policy's own input normalizer
(the training data's mean and std), z = (x - mean) / std. For each input and component:
the mean |z| over the last --window-s before each fall (falling episodes), over the same
span of the successful episodes' second half, and their ratio; plus the heading change
and the sideways drift of the base (in the start's heading frame) at the fall or the
end. `--blind C [C ...]` (an ablation) adds the policy on the true state with those
components held at their training mean (input "state, blind to C"): whether the loop
through them is what diverges. Rows {gait, input, component, z_fall, z_success, ratio,
n_fall, n_success, success_rate} go to state_drift.json, and the mean |z| of the
components that rise most against the time before the fall to state_drift.png.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

NAMES = (["height", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz"]
         + [f"q_j{i}" for i in range(12)] + [f"v_j{i}" for i in range(12)])


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gait", required=True)
    p.add_argument("--policy", required=True, help="policy run directory (DIR or DIR@SEED)")
    p.add_argument("--estimator", default=None, help="also the policy on this estimator")
    p.add_argument("--points", default=None, help="nominal start points (.npz), as evaluate")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--window-s", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--blind", nargs="+", default=[], choices=NAMES, metavar="COMPONENT",
                   help="also the policy on the state with these held at the training mean")
    p.add_argument("--estimator-error", action="store_true",
                   help="with --estimator: also run the policy on the estimator again, "
                        "recording the estimate at every 1 ms step, and score its error "
                        "(estimate - true state, in the policy's input stds) before each "
                        "fall against the successful episodes over the same spans "
                        "(estimator_error.json)")
    p.add_argument("--results-dir", default=None)
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    if a.window_s <= 0 or a.window_s >= a.seconds:
        p.error("--window-s must be positive and shorter than --seconds")
    if a.estimator_error and not a.estimator:
        p.error("--estimator-error needs --estimator")
    return a


def state_from_log(q, v):
    """(N, S, 19), (N, S, 18) logs -> (N, S, 35): the state vector's first 35 components
    (mjx_solo.env.state_from_qv), and the yaw (N, S)."""
    import jax
    import jax.numpy as jnp

    from mjx_solo.env import quat_yaw, state_from_qv

    f = jax.jit(jax.vmap(jax.vmap(lambda qi, vi: (state_from_qv(qi, vi), quat_yaw(qi[3:7])))))
    x, yaw = f(jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32))
    return np.asarray(x), np.asarray(yaw)


def blind(pol, components):
    """The policy Predictor with the given state components held at their training mean:
    their input std scaled by 1e9, so (x - mean) / std is 0 for any value."""
    idx = np.array([NAMES.index(c) for c in components])
    std = pol.in_norm.std.at[idx].multiply(1e9)
    return pol.replace(in_norm=pol.in_norm.replace(std=std))


def drift_rows(z, t_rel, fall, success, window_s: float) -> list[dict]:
    """z (N, S, C) scores, t_rel (N, S) time since the start, fall (N,) fall time (NaN:
    none), success (N,): per component the mean |z| over the window before each fall
    and over the successful episodes' last window of the same length before the end."""
    az = np.abs(z)
    t_end = t_rel.max(1)
    rows = []
    fall_mask = np.zeros(z.shape[:2], bool)
    for i in np.flatnonzero(~success & np.isfinite(fall)):
        fall_mask[i] = (t_rel[i] > fall[i] - window_s) & (t_rel[i] <= fall[i])
    ok_mask = success[:, None] & (t_rel > t_end[:, None] - window_s)
    for c, name in enumerate(NAMES):
        zf = float(az[..., c][fall_mask].mean()) if fall_mask.any() else float("nan")
        zs = float(az[..., c][ok_mask].mean()) if ok_mask.any() else float("nan")
        rows.append(dict(component=name, z_fall=round(zf, 3), z_success=round(zs, 3),
                         ratio=round(zf / zs, 2) if zs > 0 else float("nan")))
    return rows


def error_rows(err, fall, success, window_s: float, dt: float) -> list[dict]:
    """err (N, T, C) the estimator's error in input stds at every step, fall (N,) fall
    times (NaN: none), success (N,): per component the mean |error| over the window_s
    before each fall, and over the same spans of the successful episodes (the same time
    since their start: a start transient counts alike in both)."""
    ae = np.abs(err)
    t = (np.arange(err.shape[1]) + 0.5) * dt
    falls = np.flatnonzero(~success & np.isfinite(fall))
    ok = ae[success]  # (n_success, T, C), once
    f_sum = np.zeros(err.shape[-1])
    s_sum = np.zeros(err.shape[-1])
    f_n = s_n = 0
    for i in falls:
        span = (t > fall[i] - window_s) & (t <= fall[i])
        f_sum += ae[i, span].sum(0)
        f_n += int(span.sum())
        s_sum += ok[:, span].sum((0, 1))
        s_n += int(span.sum()) * len(ok)
    rows = []
    for c, name in enumerate(NAMES):
        zf = f_sum[c] / f_n if f_n else float("nan")
        zs = s_sum[c] / s_n if s_n else float("nan")
        rows.append(dict(component=name, err_fall=round(float(zf), 3),
                         err_success=round(float(zs), 3),
                         ratio=round(float(zf / zs), 2) if zs > 0 else float("nan")))
    return rows


def estimator_errors(env, ctrl, starts: dict, seconds: float, std) -> np.ndarray:
    """The estimator controller's estimate minus the true state (its first 35
    components, in units of std) at every 1 ms step: (N, steps, 35), numpy."""
    import jax.numpy as jnp

    from learning.evaluate import run_controller

    inv = jnp.asarray(1.0 / std, jnp.float32)

    def record(s, meas, carry, tau):
        return (carry["estimate"][:35] - env.state_vector(s)[:35]) * inv

    _, recs = run_controller(ctrl, starts, seconds, record=record)
    return np.asarray(recs)


def main(argv=None) -> None:
    args = parse(argv)
    from experiments.results_io import RESULTS, markdown_table, write_results
    from learning import cli
    from learning.controllers import make_controller
    from learning.evaluate import EvalConfig, evaluate
    from mjx_solo.env import SoloEnv

    env = SoloEnv()
    ctrls = cli.build_controllers(env, args.gait, args.policy, args.estimator)
    pol, pcfg = cli.load_network(args.policy, "policy")
    if args.blind:
        ctrls[f"state, blind to {' '.join(args.blind)}"] = make_controller(
            env, args.gait, "state", pcfg.action_space, policy=blind(pol, args.blind))
    mean, std = (np.asarray(a)[:35] for a in (pol.in_norm.mean, pol.in_norm.std))
    points = cli.nominal_points(env, args.gait, args.points) if args.points else None
    cfg = EvalConfig(gait=args.gait, episodes=args.episodes, seconds=args.seconds,
                     seed=args.seed)
    res = evaluate(env, ctrls, cfg, points=points, with_expert=False)
    valid = np.asarray(res["starts"]["valid"], bool)
    yaw0 = np.asarray(res["starts"]["yaw0"])
    rows, curves = [], {}
    for name in ctrls:
        log, m = res["logs"][name], res["metrics"][name]
        q, v = np.asarray(log.q)[valid], np.asarray(log.v)[valid]
        x, yaw = state_from_log(q, v)
        z = (x - mean) / std
        t_rel = np.asarray(log.t)[valid] - np.asarray(res["starts"]["t0"])[valid, None]
        fall = np.asarray(m["fall_time"], float)[valid]
        success = np.asarray(m["success"], bool)[valid]
        n_fall, n_ok = int((~success).sum()), int(success.sum())
        # heading change and sideways drift in the start's heading frame, at the last
        # entry before the fall (or the end)
        last = np.where(np.isfinite(fall),
                        np.clip(np.searchsorted(t_rel[0], np.nan_to_num(fall)) - 1, 0, None),
                        t_rel.shape[1] - 1)
        idx = np.arange(len(last))
        dyaw = np.degrees(np.angle(np.exp(1j * (yaw[idx, last] - yaw0[valid]))))
        dp = q[idx, last, :2] - q[:, 0, :2]
        c, s = np.cos(yaw0[valid]), np.sin(yaw0[valid])
        side = -s * dp[:, 0] + c * dp[:, 1]
        extra = dict(gait=args.gait, input=name, n_fall=n_fall, n_success=n_ok,
                     success_rate=round(n_ok / len(success), 4))
        for grp, mask in (("fall", ~success), ("success", success)):
            h = round(float(np.abs(dyaw[mask]).mean()), 2) if mask.any() else None
            w = round(float(np.abs(side[mask]).mean()), 4) if mask.any() else None
            extra |= {f"heading_change_{grp}_deg": h, f"sideways_{grp}_m": w}
            if mask.any():
                print(f"[drift] {name} {grp}: heading change |mean| {h:.1f} deg, sideways "
                      f"{w:.3f} m (n {int(mask.sum())})")
        rr = drift_rows(z, t_rel, fall, success, args.window_s)
        rows += [dict(extra, **r) for r in rr]
        print(f"[drift] {name}: {n_fall} falls, {n_ok} successes of {len(success)} valid")
        top = sorted(rr, key=lambda r: -(r["ratio"] if np.isfinite(r["ratio"]) else 0))[:6]
        print(markdown_table(top, ["component", "z_fall", "z_success", "ratio"]))
        # mean |z| against the time before the fall, for the plot
        bins = np.arange(-3.0, 0.001, 0.1)
        fi = np.flatnonzero(~success & np.isfinite(fall))
        if len(fi):
            curves[name] = {}
            for r in top[:4]:
                ci = NAMES.index(r["component"])
                ys = []
                for b0 in bins[:-1]:
                    sel = np.concatenate([np.abs(z[i, (t_rel[i] - fall[i] > b0)
                                                   & (t_rel[i] - fall[i] <= b0 + 0.1), ci])
                                          for i in fi])
                    ys.append(float(sel.mean()) if sel.size else np.nan)
                curves[name][r["component"]] = (bins[:-1] + 0.05, ys)
    err_rows = []
    if args.estimator_error:
        m = res["metrics"]["estimator"]
        fall = np.asarray(m["fall_time"], float)[valid]
        success = np.asarray(m["success"], bool)[valid]
        err = estimator_errors(env, ctrls["estimator"], res["starts"], args.seconds, std)
        er = error_rows(err[valid], fall, success, args.window_s, env.dt)
        err_rows = [dict(gait=args.gait, n_fall=int((~success).sum()),
                         n_success=int(success.sum()), **r) for r in er]
        top = sorted(er, key=lambda r: -(r["err_fall"] if np.isfinite(r["err_fall"]) else 0))
        print(f"[estimator error] before the falls against the successful episodes at the "
              f"same times (input stds; {int((~success).sum())} falls)")
        print(markdown_table(top[:10], ["component", "err_fall", "err_success", "ratio"]))
    if args.no_write:
        return
    out = Path(args.results_dir) if args.results_dir else RESULTS
    if err_rows:
        path = write_results("estimator_error", err_rows, out_dir=out, policy=args.policy,
                             estimator=args.estimator)
        print(f"wrote {path}")
    path = write_results("state_drift", rows, out_dir=out, policy=args.policy,
                         estimator=args.estimator)
    print(f"wrote {path}")
    if curves:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 3.5), squeeze=False)
        for ax, (name, cs) in zip(axes[0], curves.items()):
            for comp, (tx, ys) in cs.items():
                ax.plot(tx, ys, label=comp)
            ax.set_xlabel("time to the fall [s]")
            ax.set_ylabel("mean |z| (training std)")
            ax.set_title(f"{args.gait}, policy on {name}")
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "state_drift.png", dpi=110)
        print(f"wrote {out / 'state_drift.png'}")


if __name__ == "__main__":
    main()
