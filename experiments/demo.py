"""The demo that `make demo` runs: a standing Solo12 pushed from the side in MJX.

A batch of robots, each holding the nominal pose with a joint PD, gets a lateral push
of a different impulse (10 ms on the base) at t = 0.5 s; one jitted, vmapped rollout
simulates all of them for 2.5 s at 1 kHz. Writes to experiments/output/demo/:
push.png (base lateral position and velocity, height, per impulse), push.mp4 (or
.gif) of one push where the machine can render, and experiments/results/demo_push.json
with its figure beside it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "output" / "demo"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--impulses", type=float, nargs="*", default=[0.5, 1.0, 1.5, 2.0, 3.0, 4.0])
    p.add_argument("--duration", type=float, default=2.5)
    p.add_argument("--video-impulse", type=float, default=1.5)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args()

    import jax
    import jax.numpy as jnp
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.results_io import device_name, write_results
    from mjx_solo import render
    from mjx_solo.env import SoloEnv
    from mjx_solo.rollout import pd_hold, rollout

    env = SoloEnv()
    n_steps = int(round(args.duration / env.dt))
    t_push, push_len = 0.5, 0.01
    impulses = np.asarray(args.impulses, np.float32)
    print(f"[demo] {len(impulses)} robots, {args.duration} s each, device {device_name()}")

    def one(key, impulse):
        s = env.reset(key, q=jnp.asarray(env.q0))
        wrench = jnp.zeros(6).at[1].set(impulse / push_len)
        s = env.with_push(s, wrench, t_push, push_len)
        record = lambda s: (s.data.qpos, s.data.qvel)  # noqa: E731
        _, (q, v), failed = rollout(env, s, pd_hold(env), n_steps, record)
        return q, v, failed

    keys = jax.random.split(jax.random.PRNGKey(0), len(impulses))
    t0 = time.perf_counter()
    q, v, failed = jax.block_until_ready(jax.jit(jax.vmap(one))(keys, jnp.asarray(impulses)))
    wall = time.perf_counter() - t0
    q, v, failed = np.asarray(q), np.asarray(v), np.asarray(failed)
    print(f"[demo] simulated {len(impulses) * n_steps:,} steps in {wall:.1f} s "
          f"(compile included)")

    t = (np.arange(n_steps) + 1) * env.dt
    rows = []
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, imp in enumerate(impulses):
        k = np.searchsorted(t, t_push + push_len)
        dv = float(v[i, k, 1] - v[i, k - int(push_len / env.dt) - 1, 1])
        rows.append({"device": device_name(), "impulse_Ns": float(imp),
                     "dv_base_expected": float(imp / env.mass), "dv_base_measured": dv,
                     "max_lateral_m": float(np.abs(q[i, :, 1]).max()),
                     "fell": bool(failed[i])})
        label = f"{imp:.1f} N·s" + (" (fell)" if failed[i] else "")
        ax[0].plot(t, q[i, :, 1], label=label)
        ax[1].plot(t, v[i, :, 1])
        ax[2].plot(t, q[i, :, 2])
        print(f"  impulse {imp:4.1f} N·s: base dv {dv:5.2f} m/s (J/m {imp / env.mass:4.2f}), "
              f"max lateral {rows[-1]['max_lateral_m']:.3f} m, fell {bool(failed[i])}")
    for a in ax:
        a.axvspan(t_push, t_push + push_len, color="k", alpha=0.15)
    ax[0].set_ylabel("base y [m]")
    ax[1].set_ylabel("base vy [m/s]")
    ax[2].set_ylabel("base z [m]")
    ax[2].set_xlabel("time [s]")
    ax[0].legend(fontsize=8)
    ax[0].set_title("Solo12 in MJX: joint PD holding q0, lateral push at 0.5 s")
    args.out.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(args.out / "push.png", dpi=110)
    json_path = write_results("demo_push", rows)
    fig.savefig(json_path.with_suffix(".png"), dpi=80)  # the figure beside its result
    print(f"[demo] wrote {args.out / 'push.png'} and {json_path.with_suffix('.png')}")

    if render.can_render():
        i = int(np.argmin(np.abs(impulses - args.video_impulse)))
        frames = render.render_frames(env.mj_model, q[i], every=20)
        path = render.write_video(args.out / "push.mp4", frames, fps=50)
        print(f"[demo] wrote {path}")
    else:
        print("[demo] no OpenGL backend (MUJOCO_GL=egl or osmesa): video skipped")


if __name__ == "__main__":
    main()
