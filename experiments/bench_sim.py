"""Physics steps per second and compile time against batch size.

    python -m experiments.bench_sim                 # CPU: batches 1..256
    python -m experiments.bench_sim --batches 1 1024 16384
    python -m experiments.bench_sim --solvers       # also compare MJX solver settings

A PD controller holds the standing pose while the robot lands from 1 cm; each call is
a jitted lax.scan of --steps physics steps over a vmapped batch, spread over all local
devices (on CPU: --cpu-devices). Writes experiments/results/bench_sim.json with rows
{device, batch, steps_per_s, compile_s, ...}; the --solvers table also goes there
(kind "solver") with the height error against MuJoCo C at 100 solver iterations.
"""

from __future__ import annotations

import argparse
import os
import time


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="*", default=None)
    p.add_argument("--steps", type=int, default=100, help="physics steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--cpu-devices", type=int, default=os.cpu_count() or 1)
    p.add_argument("--solvers", action="store_true", help="also compare solver settings")
    p.add_argument("--solver-batch", type=int, default=None)
    p.add_argument("--no-write", action="store_true")
    return p.parse_args()


def main() -> None:
    args = parse()
    import jax

    jax.config.update("jax_num_cpu_devices", args.cpu_devices)  # before first use
    import jax.numpy as jnp
    import numpy as np

    from experiments.results_io import device_name, write_results
    from mjx_solo import parallel
    from mjx_solo.env import SoloEnv
    from mjx_solo.rollout import pd_hold, rollout

    gpu = jax.default_backend() != "cpu"
    batches = args.batches or ([1, 64, 256, 1024, 4096, 8192, 16384] if gpu
                               else [1, 16, 64, 128, 256])
    dev = device_name()
    n_dev = jax.local_device_count()
    print(f"device: {dev} x{n_dev}, jax {jax.__version__}, {args.steps} steps per call")

    def measure(env, batch, steps=args.steps):
        mesh = parallel.batch_mesh(jax.local_devices()[: batch if batch < n_dev else n_dev])
        if batch % mesh.devices.size:
            mesh = parallel.batch_mesh(jax.local_devices()[:1])
        q = np.tile(env.q0, (batch, 1))
        q[:, 2] += 0.01
        keys = jax.random.split(jax.random.PRNGKey(0), batch)
        states = jax.jit(jax.vmap(lambda k, q: env.reset(k, q=q)))(keys, jnp.asarray(q))
        states = parallel.shard_batch(states, mesh)
        policy = pd_hold(env)
        fn = parallel.sharded(jax.vmap(lambda s: rollout(env, s, policy, steps)[0]), mesh)
        t0 = time.perf_counter()
        out = first = jax.block_until_ready(fn(states))
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(out))
            times.append(time.perf_counter() - t0)
        t = float(np.median(times))
        return batch * steps / t, compile_s, first, mesh.devices.size

    rows = []
    base_env = SoloEnv()
    mc = base_env.config.model
    print(f"{'batch':>7} {'steps/s':>12} {'compile s':>10} {'devices':>8}")
    for b in batches:
        sps, cs, _, nd = measure(base_env, b)
        rows.append({"kind": "batch", "device": dev, "batch": b, "steps_per_s": round(sps),
                     "compile_s": round(cs, 2), "n_devices": nd, "solver": mc.solver,
                     "iterations": mc.iterations, "ls_iterations": mc.ls_iterations})
        print(f"{b:>7} {sps:>12,.0f} {cs:>10.1f} {nd:>8}", flush=True)

    if args.solvers:
        rows += solver_table(args, measure, dev, gpu)
    if not args.no_write:
        print("wrote", write_results("bench_sim", rows))


def solver_table(args, measure, dev, gpu):
    """Speed and accuracy of MJX solver settings (accuracy: base height after a 1 cm
    drop and 1 s of PD standing vs MuJoCo C with Newton at 100 iterations)."""
    import mujoco
    import numpy as np

    from mjx_solo.env import EnvConfig, SoloEnv
    from mjx_solo.model import ModelConfig, load_model

    ref_model = load_model(ModelConfig(iterations=100, ls_iterations=50))
    d = mujoco.MjData(ref_model)
    env_ref = SoloEnv()
    d.qpos[:] = env_ref.q0
    d.qpos[2] += 0.01
    for _ in range(1000):
        d.ctrl[:] = np.clip(5.0 * (env_ref.q0[7:] - d.qpos[7:]) - 0.2 * d.qvel[6:], -2.7, 2.7)
        mujoco.mj_step(ref_model, d)
    z_ref = float(d.qpos[2])
    batch = args.solver_batch or (8192 if gpu else 64)
    args.repeats = min(args.repeats, 3)
    rows = []
    print(f"\nsolver settings at batch {batch} (reference height {z_ref:.5f} m)")
    print(f"{'solver':>7} {'iter':>5} {'ls':>4} {'steps/s':>12} {'height err m':>13}")
    for solver, it, ls in [("newton", 1, 4), ("newton", 2, 4), ("newton", 4, 4),
                           ("newton", 4, 8), ("cg", 4, 4), ("cg", 8, 8)]:
        env = SoloEnv(EnvConfig(model=ModelConfig(solver=solver, iterations=it,
                                                  ls_iterations=ls)))
        sps, cs, out, nd = measure(env, batch, steps=1000)  # out: state after 1 s
        err = abs(float(np.asarray(out.data.qpos)[0, 2]) - z_ref)
        rows.append({"kind": "solver", "device": dev, "batch": batch, "solver": solver,
                     "iterations": it, "ls_iterations": ls, "steps_per_s": round(sps),
                     "compile_s": round(cs, 2), "height_error_m": err, "n_devices": nd})
        print(f"{solver:>7} {it:>5} {ls:>4} {sps:>12,.0f} {err:>13.2e}", flush=True)
    return rows


if __name__ == "__main__":
    main()
