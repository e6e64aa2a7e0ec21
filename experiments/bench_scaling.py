"""Scaling over the local devices: collection samples/s and training steps/s against the
number of devices (weak scaling), with a check that the results equal one device's.

    python -m experiments.bench_scaling                      # every GPU of this host
    python -m experiments.bench_scaling --cpu-devices 2 --batch-per-device 2 --episode-s 0.3

Collection: Collector with a mesh over the first n devices and n x --batch-per-device
rollouts (one jitted shard_map call; the batch axis is split over the devices), timed on
the second call. The rollouts are keyed by their index, so rollout i is the same
whatever n: `max_diff_vs_1` is the largest difference of the recorded states of the
rollouts that the 1-device run also made (0 when sharding changes nothing).
Training: n x --seeds-per-device networks of the same configuration, one seed axis
sharded over the n devices (learning.train), on a synthetic dataset of the schema's
shapes; steps/s counts minibatch steps summed over the networks, timed over --epochs
epochs after a compile epoch; `max_diff_vs_1` compares seed 0's weights with the
1-device run's. Efficiency = rate(n) / (n x rate(1)).

Rows {kind, device, n_devices, samples_per_s | steps_per_s, efficiency, max_diff_vs_1}
go to experiments/results/bench_scaling.json and the plot to bench_scaling.png. On CPU
the forced host devices share the same cores: the equality columns are meaningful there,
the efficiency is not.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, nargs="*", default=None,
                   help="device counts (default 1, 2, 4, ... up to all local devices)")
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="force this many host devices (CPU only; correctness checks)")
    p.add_argument("--gait", default="trot")
    p.add_argument("--batch-per-device", type=int, default=None,
                   help="collection rollouts per device (default 1024 on GPU, 2 on CPU)")
    p.add_argument("--episode-s", type=float, default=None)
    p.add_argument("--seeds-per-device", type=int, default=1)
    p.add_argument("--train-samples", type=int, default=None,
                   help="synthetic training samples (default 264,000 GPU, 4,000 CPU)")
    p.add_argument("--epochs", type=int, default=None, help="timed training epochs")
    p.add_argument("--skip", nargs="*", default=[], choices=["collect", "train"])
    p.add_argument("--no-write", action="store_true")
    return p.parse_args()


def device_counts(n_local: int, wanted=None) -> list[int]:
    if wanted:
        bad = [n for n in wanted if not 1 <= n <= n_local]
        if bad:
            raise ValueError(f"device counts {bad} not in 1..{n_local} (local devices)")
        return sorted(set(wanted))
    out, n = [], 1
    while n <= n_local:
        out.append(n)
        n *= 2
    if out[-1] != n_local:
        out.append(n_local)
    return out


def synthetic_dataset(samples: int, steps: int = 1000, seed: int = 0) -> dict:
    """A schema dataset of about `samples` samples (random values: speed only)."""
    import numpy as np

    from learning import schema

    k = max(2, -(-samples // steps))
    rng = np.random.default_rng(seed)
    a = {f: rng.standard_normal((k, steps, *sh)).astype(np.float32)
         for f, sh in schema.STEP_FIELDS.items()}
    a["phase"] = rng.uniform(0, 1, (k, steps)).astype(np.float32)
    a["rollout_id"], a["t0"] = np.arange(k, dtype=np.int64), np.zeros(k, np.float32)
    return a


def bench_collect(gait, counts, per_dev, episode, dev) -> list[dict]:
    import jax
    import numpy as np

    from experiments.bench_collect import time_batches
    from learning.collect import CollectConfig, Collector
    from mjx_solo import parallel
    from mjx_solo.env import SoloEnv

    env, rows, points, base = SoloEnv(), [], None, None
    for n in counts:
        cfg = CollectConfig(gait=gait, batch=n * per_dev, episode_s=episode,
                            skip_s=min(0.25, episode / 3), nominal_s=episode / 2)
        col = Collector(cfg, env, parallel.batch_mesh(jax.local_devices()[:n]))
        col.points = points = points or col.nominal()
        compile_s, wall, (arrays, _, info) = time_batches(col, 0, 0)
        steps = col.n_replans * col.expert.steps_per_replan
        # rollouts 0 .. per_dev - 1 are made by every n: compare their recorded states
        failed = np.asarray(info["failed"])[:, -1]
        kept_ids = np.flatnonzero(~failed)
        ref = {int(i): arrays["state"][j] for j, i in enumerate(kept_ids) if i < per_dev}
        if base is None:
            base = ref
        common = sorted(set(ref) & set(base))
        diff = max((float(np.abs(ref[i] - base[i]).max()) for i in common), default=None)
        rate = n * per_dev * steps / wall
        rows.append(dict(kind="collect", device=dev, gait=gait, n_devices=n,
                         batch=n * per_dev, episode_s=episode, samples_per_s=round(rate, 1),
                         compile_s=round(compile_s, 2), kept_fraction=round(
                             float(1 - failed.mean()), 4),
                         max_diff_vs_1=diff, compared_rollouts=len(common)))
    return _efficiency(rows, "samples_per_s")


def bench_train(counts, seeds_per_dev, samples, epochs, dev) -> list[dict]:
    import jax
    import numpy as np

    from learning import train as T

    data = synthetic_dataset(samples)
    cfg = T.TrainConfig(network="policy", action_space="pd", epochs=epochs)
    n_train = round((1 - cfg.test_fraction) * data["state"].shape[0]) * data["state"].shape[1]
    n_mb = n_train // cfg.batch_size  # minibatch steps per epoch and network
    rows, base = [], None
    for n in counts:
        devs, seeds = jax.local_devices()[:n], tuple(range(n * seeds_per_dev))
        T.train_many(replace(cfg, epochs=1), data, seeds, verbose=False, devices=devs)
        t0 = time.perf_counter()  # compiled above (same static config and sharding)
        res = T.train_many(cfg, data, seeds, verbose=False, devices=devs)
        wall = time.perf_counter() - t0
        w0 = jax.tree.map(lambda a: np.asarray(a[0]), res.variables)
        base = w0 if base is None else base
        diff = max(jax.tree.leaves(jax.tree.map(lambda a, b: float(np.abs(a - b).max()),
                                                w0, base)))
        rows.append(dict(kind="train", device=dev, n_devices=n, networks=len(seeds),
                         samples=int(data["state"].shape[0] * data["state"].shape[1]),
                         batch_size=cfg.batch_size, epochs_timed=epochs,
                         steps_per_s=round(len(seeds) * n_mb * epochs / wall, 1),
                         max_diff_vs_1=diff))
    return _efficiency(rows, "steps_per_s")


def _efficiency(rows, key) -> list[dict]:
    one = next((r[key] for r in rows if r["n_devices"] == 1), None)
    for r in rows:
        r["efficiency"] = round(r[key] / (r["n_devices"] * one), 4) if one else None
    return rows


def plot(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, kind, key, label in ((axes[0], "collect", "samples_per_s", "samples/s"),
                                 (axes[1], "train", "steps_per_s", "training steps/s")):
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            ax.text(0.5, 0.5, f"{kind}: not measured", ha="center", transform=ax.transAxes)
            ax.set_axis_off()
            continue
        n = [r["n_devices"] for r in rs]
        ax.plot(n, [r[key] for r in rs], "o-", label="measured")
        ax.plot(n, [rs[0][key] * k / rs[0]["n_devices"] for k in n], "k:", label="linear")
        for r in rs:
            ax.annotate(f"{r['efficiency']:.0%}", (r["n_devices"], r[key]), fontsize=8,
                        textcoords="offset points", xytext=(4, -10))
        ax.set(xlabel="devices", ylabel=label, title=f"{kind} ({rs[0]['device']})")
        ax.set_xticks(n)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    args = parse()
    import jax

    if args.cpu_devices:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    from experiments.results_io import RESULTS, device_name, write_results

    gpu = jax.default_backend() != "cpu"
    dev = device_name()
    counts = device_counts(jax.local_device_count(), args.devices)
    per_dev = args.batch_per_device or (1024 if gpu else 2)
    episode = args.episode_s or (1.0 if gpu else 0.3)
    samples = args.train_samples or (264_000 if gpu else 4_000)
    epochs = args.epochs or (3 if gpu else 1)
    print(f"device: {dev} x{jax.local_device_count()}, counts {counts}, jax {jax.__version__}")
    rows = []
    if "collect" not in args.skip:
        rows += bench_collect(args.gait, counts, per_dev, episode, dev)
    if "train" not in args.skip:
        rows += bench_train(counts, args.seeds_per_device, samples, epochs, dev)
    print(f"{'kind':>8} {'devices':>7} {'rate':>12} {'efficiency':>10} {'max diff vs 1':>13}")
    for r in rows:
        rate = r.get("samples_per_s", r.get("steps_per_s"))
        d = r["max_diff_vs_1"]
        print(f"{r['kind']:>8} {r['n_devices']:>7} {rate:>12,.0f} {r['efficiency']:>10.1%} "
              f"{'-' if d is None else f'{d:.1e}':>13}")
    if not args.no_write:
        path = write_results("bench_scaling", rows)
        plot([r for r in rows if r["device"] == dev], RESULTS / "bench_scaling.png")
        print("wrote", path, RESULTS / "bench_scaling.png")


if __name__ == "__main__":
    main()
