"""Closed-loop NMPC expert per gait in MJX: survival, velocity tracking, base height.

    python -m experiments.mpc_gaits                           # the issue's gaits, 10 s
    python -m experiments.mpc_gaits --runs trot:0.5 walk:0.3 --seconds 10 --n 8

Each run starts n robots at q0 (n > 1: the environment's sampled resets, 0.05 rad
joint noise and up to 1 cm height; these are NOT yet the contact-consistent
perturbations of data collection) with a forward velocity command and runs the
expert for --seconds. A run fails at the first step that SoloEnv.failure flags
(height outside [0.15, 1] m, tilt over 30 degrees, body contact, non-finite).
Rows {gait, velocity, n, success_rate, velocity_error, height_error, ...} go to
experiments/results/mpc_gaits.json (velocity error: mean forward velocity over the
last half minus the command, of the survivors; height error: mean base height
minus the gait's nominal base height, nominal CoM height + 0.024 m CoM offset), and
a figure of velocity, base height and planned vertical forces per gait beside it
(mpc_gaits.png for the default runs, mpc_gaits_more.png for other gaits). Rows of this
device for other (gait, velocity) stay in the file.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

DEFAULT_RUNS = ["trot:0.5", "stand:0.0", "bound:0.3", "jump:0.0", "jump:0.3"]


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="*", default=DEFAULT_RUNS, help="gait:velocity")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--n", type=int, default=1)
    p.add_argument("--no-write", action="store_true")
    p.add_argument("--videos", type=Path, default=None,
                   help="write an MP4 of the first robot of each run into this folder "
                        "(e.g. experiments/output/videos; needs MUJOCO_GL=egl or osmesa)")
    return p.parse_args()


def main() -> None:
    args = parse()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from centroidal import mpc as MPC
    from centroidal.ocp import robot_inertia
    from experiments.results_io import device_name
    from learning.cli import merge_rows
    from mjx_solo.env import SoloEnv

    env, dev = SoloEnv(), device_name()
    n_rep = int(round(args.seconds / 0.05))
    com_off = -float(robot_inertia().com_offset[2])
    rows, curves = [], {}
    print(f"{'gait':>9} {'v cmd':>5} {'n':>4} {'success':>7} {'v err':>6} {'h err':>6} "
          f"{'first fail s':>12} {'wall s':>7}")
    for run in args.runs:
        name, vel = run.split(":")
        vel = float(vel)
        expert = MPC.Expert(env, name)
        keys = jax.random.split(jax.random.PRNGKey(0), args.n)
        if args.n == 1:
            states = jax.vmap(lambda k: env.reset(k, q=jnp.asarray(env.q0, jnp.float32)))(keys)
        else:
            states = jax.vmap(env.reset)(keys)
        cmd = jnp.tile(jnp.array([vel, 0.0, 0.0]), (args.n, 1))
        t0 = time.perf_counter()
        roll = jax.jit(jax.vmap(lambda s, c: expert.rollout(s, expert.blank(s, c), c,
                                                            n_rep, 10)))
        _, _, traj = jax.block_until_ready(roll(states, cmd))
        wall = time.perf_counter() - t0
        failed = np.asarray(traj.failed)
        t = np.asarray(traj.t[0])
        ok = ~failed[:, -1]
        first_fail = [float(t[np.argmax(f)]) for f in failed if f.any()]
        summ = [MPC.summary(jax.tree.map(lambda a: a[i], traj), [vel, 0, 0], args.seconds / 2)
                for i in range(args.n)]
        v_err = [s["velocity_error"] for s, k in zip(summ, ok) if k]
        h_nom = expert.gait.nominal_height + com_off
        h_err = [s["height"] - h_nom for s, k in zip(summ, ok) if k]
        q = np.asarray(traj.q)
        tilt = np.degrees(np.arccos(np.clip(1 - 2 * (q[..., 4] ** 2 + q[..., 5] ** 2), -1, 1)))
        row = {"device": dev, "gait": name, "velocity": vel, "n": args.n,
               "seconds": args.seconds, "success_rate": float(ok.mean()),
               "velocity_error": float(np.mean(v_err)) if v_err else None,
               "height_error": float(np.mean(h_err)) if h_err else None,
               "first_failure_s": min(first_fail) if first_fail else None,
               "max_tilt_deg": float(tilt.max()),
               "admm_converged": float(np.asarray(traj.admm_converged).mean()),
               "ilqr_iters_mean": float(np.asarray(traj.ilqr_iters).mean())}
        rows.append(row)
        curves[run] = (t, q[0], np.asarray(traj.v[0]), np.asarray(traj.plan_f[0]), first_fail)
        if args.videos is not None:
            video(env, q[0], args.videos / f"expert_{name}_{vel:g}.mp4")
        fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        print(f"{name:>9} {vel:>5.2f} {args.n:>4} {ok.mean():>7.2f} {fmt(row['velocity_error']):>6}"
              f" {fmt(row['height_error']):>6} {fmt(row['first_failure_s']):>12} {wall:>7.1f}",
              flush=True)
    if not args.no_write:
        # this device's rows of other (gait, velocity) stay, so that a run of some
        # gaits does not drop the others
        path = merge_rows("mpc_gaits", rows, ("gait", "velocity"))
        print("wrote", path)
        # the gaits in one figure, the others (walk, pace, ...) in a second
        plot(curves, path.with_name("mpc_gaits.png" if set(args.runs) <= set(DEFAULT_RUNS)
                                    else "mpc_gaits_more.png"))


def video(env, q, path) -> None:
    """Render one robot's qpos (logged every 10 ms) at 50 fps, if this machine can."""
    from mjx_solo import render

    if not render.can_render():
        print("no OpenGL backend (MUJOCO_GL=egl or osmesa): no video")
        return
    print("wrote", render.write_video(path, render.render_frames(env.mj_model, q, every=2),
                                      fps=50))


def plot(curves, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for run, (t, q, v, f, fails) in curves.items():
        end = min(fails[:1] or [np.inf])  # a fallen robot is drawn only to its failure
        k = t <= end
        (line,) = axes[0].plot(t[k], v[k, 0], lw=0.8, label=run)
        axes[1].plot(t[k], q[k, 2], lw=0.8, color=line.get_color())
        tr = 0.05 * np.arange(f.shape[0])
        kr = tr <= end
        axes[2].step(tr[kr], f[kr, :, 2].sum(-1), where="post", lw=0.8,
                     color=line.get_color())
        for x in fails[:1]:
            for ax in axes:
                ax.axvline(x, color=line.get_color(), ls=":", lw=0.8)
    axes[0].set(ylabel="forward velocity [m/s]")
    axes[1].set(ylabel="base height [m]")
    axes[2].set(ylabel="planned sum f_z [N]", xlabel="time [s] (dotted: first failure)")
    axes[0].legend(fontsize=7, ncol=3)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle("NMPC expert in MJX, from q0 (one robot per gait)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
