"""NMPC expert: replan latency, batched replans per second, closed-loop real-time factor.

    python -m experiments.bench_mpc                         # CPU: batch 1 (and 16)
    python -m experiments.bench_mpc --batches 1 1024 4096 --gaits trot

For each gait, a batch of robots (q0 with 0.05 rad joint noise) is initialised by a
cold solve and runs --seconds in closed loop (timed on its second call: the
real-time factor is simulated robot-seconds per wall second, replans, 1 kHz control
and MJX physics together); then one replan (contact plan, warm ADMM, warm iLQR) of
the whole batch, from the rollout's final states, is timed (median over repeats):
latency_ms is the time of that call, replans_per_s = batch / time. Compile times are
of the first call. Rows go to experiments/results/bench_mpc.json: {device, gait, batch,
replans_per_s, latency_ms, realtime_factor, compile_s, rollout_compile_s, ...}.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # quiet XLA cache-loader logs

COMMAND = {"trot": 0.5, "bound": 0.3, "jump": 0.0, "stand": 0.0}


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gaits", nargs="*", default=["trot"])
    p.add_argument("--batches", type=int, nargs="*", default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seconds", type=float, default=1.0, help="rollout length for the RTF")
    p.add_argument("--ilqr-iters", type=int, nargs="*", default=[None],
                   help="kinematic iLQR maximum iterations to compare (default: the config's)")
    p.add_argument("--cpu-devices", type=int, default=os.cpu_count() or 1)
    p.add_argument("--no-write", action="store_true")
    return p.parse_args()


# a run leaves this device's rows of other settings (bench_all runs trot, then jump and bound)
KEY = ("gait", "batch", "ilqr_max_iters", "rollout_s")


def main() -> None:
    args = parse()
    import jax

    jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    import jax.numpy as jnp
    import numpy as np

    from centroidal import mpc as MPC
    from experiments.results_io import device_name, write_results
    from mjx_solo import parallel
    from mjx_solo.env import SoloEnv

    gpu = jax.default_backend() != "cpu"
    batches = args.batches or ([1, 4096] if gpu else [1, 16])
    dev, n_dev = device_name(), jax.local_device_count()
    env = SoloEnv()
    n_roll = max(1, int(round(args.seconds / 0.05)))
    print(f"device: {dev} x{n_dev}, jax {jax.__version__}")
    print(f"{'gait':>6} {'iLQR it':>7} {'batch':>6} {'replans/s':>10} {'latency ms':>10} "
          f"{'RTF':>8} {'compile s':>9} {'roll. compile s':>15} {'failed':>6}")
    rows = []
    for name, iters in [(g, i) for g in args.gaits for i in args.ilqr_iters]:
        cfg = MPC.ExpertConfig(gait=name)
        if iters:
            cfg = dataclasses.replace(cfg, ilqr=dataclasses.replace(cfg.ilqr, max_iters=iters))
        expert = MPC.Expert(env, cfg)
        for b in batches:
            n_use = n_dev if b % n_dev == 0 else 1
            mesh = parallel.batch_mesh(jax.local_devices()[:n_use])
            keys = jax.random.split(jax.random.PRNGKey(b), b)
            states = jax.jit(jax.vmap(env.reset))(keys)  # q0 + 0.05 rad joint noise
            cmd = jnp.tile(jnp.array([COMMAND.get(name, 0.3), 0.0, 0.0]), (b, 1))
            init = parallel.sharded(lambda x: jax.vmap(expert.init)(*x), mesh)
            states, cmd = parallel.shard_batch((states, cmd), mesh)
            mpc = init((states, cmd))

            def roll_fn(x, n=n_roll):
                return jax.vmap(lambda s, m, c: expert.rollout(s, m, c, n, 50))(*x)

            roll = parallel.sharded(roll_fn, mesh)
            t0 = time.perf_counter()
            jax.block_until_ready(roll((states, mpc, cmd)))
            roll_compile = time.perf_counter() - t0
            t0 = time.perf_counter()
            st, mp, traj = jax.block_until_ready(roll((states, mpc, cmd)))
            wall = time.perf_counter() - t0
            replan = parallel.sharded(
                lambda x: jax.vmap(lambda m, s, c: expert.replan(m, s, c)[0])(*x), mesh)
            t0 = time.perf_counter()
            jax.block_until_ready(replan((mp, st, cmd)))  # from the state after the rollout
            compile_s = time.perf_counter() - t0
            times = []
            for _ in range(args.repeats if b > 1 else max(args.repeats, 20)):
                t0 = time.perf_counter()
                out = jax.block_until_ready(replan((mp, st, cmd)))
                times.append(time.perf_counter() - t0)
            t = float(np.median(times))
            rtf = b * n_roll * 0.05 / wall
            failed = float(np.asarray(traj.failed[:, -1]).mean())
            row = {"device": dev, "gait": name, "batch": b, "replans_per_s": round(b / t, 1),
                   "latency_ms": round(1e3 * t, 3), "realtime_factor": round(rtf, 3),
                   "compile_s": round(compile_s, 2), "rollout_compile_s": round(roll_compile, 2),
                   "rollout_s": round(n_roll * 0.05, 3), "failed_fraction": failed,
                   "admm_iters_mean": round(float(np.asarray(out.admm_iters).mean()), 2),
                   "ilqr_iters_mean": round(float(np.asarray(out.ilqr_iters).mean()), 2),
                   "ilqr_max_iters": cfg.ilqr.max_iters, "n_devices": n_use}
            rows.append(row)
            print(f"{name:>6} {cfg.ilqr.max_iters:>7} {b:>6} {b / t:>10,.0f} {1e3 * t:>10.2f} "
                  f"{rtf:>8.2f} {compile_s:>9.1f} {roll_compile:>15.1f} {failed:>6.2f}", flush=True)
            if not args.no_write:  # after every row: a run cut short keeps what it measured
                write_results("bench_mpc", rows, complete=False, keys=KEY)
    if not args.no_write and rows:
        print("wrote", write_results("bench_mpc", rows, keys=KEY))


if __name__ == "__main__":
    main()
