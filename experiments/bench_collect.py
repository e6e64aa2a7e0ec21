"""Data collection speed: recorded samples per second, and planning vs simulation.

    python -m experiments.bench_collect                      # CPU: batch 2, 0.5 s
    python -m experiments.bench_collect --gaits trot --batches 1024 4096 --episode-s 1

For each gait and batch, one collection batch (perturb, cold-start the expert, roll out
--episode-s with every 1 ms step recorded, copy to the host, drop failures) is timed on
its second call; samples_per_s counts every recorded step of the batch (kept or not)
and kept_samples_per_s those kept. The simulation share is the time of the same number
of bare MJX steps (PD torques to q0, no planning, no recording) over that time; the
rest is planning, control and recording. Rows go to
experiments/results/bench_collect.json: {device, gait, batch, samples_per_s, ...}.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gaits", nargs="*", default=["trot"])
    p.add_argument("--batches", type=int, nargs="*", default=None)
    p.add_argument("--episode-s", type=float, default=None)
    p.add_argument("--scale", type=float, default=None, help="perturbation scale factor")
    p.add_argument("--cpu-devices", type=int, default=os.cpu_count() or 1)
    p.add_argument("--no-write", action="store_true")
    return p.parse_args()


def sim_only_seconds(env, states, n_steps: int, mesh) -> float:
    """Wall time of n_steps bare MJX steps for the batch (second call)."""
    import jax

    from mjx_solo import parallel
    from mjx_solo.env import pd_torque

    def run(s):
        def step(s, _):
            tau = pd_torque(env.q0[7:], 0.0, s.data.qpos[7:], s.data.qvel[6:], 3.0, 0.1)
            return env.step(s, tau), ()

        return jax.lax.scan(step, s, None, n_steps)[0]

    fn = parallel.sharded(jax.vmap(run), mesh)
    jax.block_until_ready(fn(states))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(states))
    return time.perf_counter() - t0


def time_batches(col, first: int, second: int):
    """Run batch `first` (compiles) then `second`, timed: (compile_s, wall_s, the second's
    run_batch output)."""
    t0 = time.perf_counter()
    col.run_batch(first)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = col.run_batch(second)
    wall = time.perf_counter() - t0
    return t_first - wall, wall, out


def main() -> None:
    args = parse()
    import jax

    jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    import dataclasses

    from experiments.results_io import device_name, write_results
    from learning.collect import CollectConfig, Collector
    from mjx_solo import parallel
    from mjx_solo.env import SoloEnv

    gpu = jax.default_backend() != "cpu"
    batches = args.batches or ([1024, 4096] if gpu else [2])
    episode = args.episode_s or (1.0 if gpu else 0.5)
    dev, n_dev = device_name(), jax.local_device_count()
    env = SoloEnv()
    print(f"device: {dev} x{n_dev}, jax {jax.__version__}")
    print(f"{'gait':>6} {'batch':>6} {'samples/s':>10} {'kept/s':>10} {'kept':>5} "
          f"{'sim share':>9} {'compile s':>9} {'nominal s':>9}")
    rows = []
    for gait in args.gaits:
        points = None
        for b in batches:
            cfg = CollectConfig(gait=gait, batch=b, episode_s=episode, skip_s=0.25,
                                nominal_s=min(1.0, episode - 0.25))
            if args.scale is not None:
                cfg = dataclasses.replace(cfg, scale=args.scale)
            n_use = n_dev if b % n_dev == 0 else 1
            mesh = parallel.batch_mesh(jax.local_devices()[:n_use])
            col = Collector(cfg, env, mesh)
            t0 = time.perf_counter()
            col.points = points = points or col.nominal()
            nominal_s = time.perf_counter() - t0
            compile_s, wall, (arrays, _, _) = time_batches(col, 0, 1)
            n_steps = col.n_replans * col.expert.steps_per_replan
            states = parallel.shard_batch(jax.vmap(env.reset)(jax.random.split(
                jax.random.PRNGKey(0), b)), mesh)
            sim = sim_only_seconds(env, states, n_steps, mesh)
            kept = len(arrays["rollout_id"])
            row = dict(device=dev, gait=gait, batch=b, episode_s=episode,
                       samples_per_s=round(b * n_steps / wall, 1),
                       kept_samples_per_s=round(kept * n_steps / wall, 1),
                       kept_fraction=round(kept / b, 4), sim_share=round(sim / wall, 4),
                       planning_share=round(1 - sim / wall, 4),
                       compile_s=round(compile_s, 2), nominal_s=round(nominal_s, 2),
                       scale=cfg.scale, n_devices=n_use)
            rows.append(row)
            print(f"{gait:>6} {b:>6} {row['samples_per_s']:>10,.0f} "
                  f"{row['kept_samples_per_s']:>10,.0f} {kept / b:>5.0%} {sim / wall:>9.1%} "
                  f"{compile_s:>9.1f} {nominal_s:>9.1f}", flush=True)
            del arrays
            if not args.no_write:  # after every row: a run cut short keeps what it measured
                write_results("bench_collect", rows, complete=False)
    if not args.no_write and rows:
        print("wrote", write_results("bench_collect", rows))


if __name__ == "__main__":
    main()
