"""Training speed: seconds per epoch of each network at the paper's size (batch 64,
264,450 samples), against the scan unroll and the number of networks vmapped together.

    python -m experiments.bench_train                       # GPU: paper size
    python -m experiments.bench_train --samples 20000 --epochs 2 --unrolls 1 4   # CPU

The data are synthetic (random values of the schema's shapes): only the speed is
measured. One epoch is one jitted lax.scan over its minibatches (learning.train); the
first epoch compiles and is timed apart (`compile_s`), then --epochs epochs are timed
(`epoch_s`, median). `steps_per_s` counts minibatch steps summed over the vmapped
networks; `paper_500_epochs_s` = 500 x epoch_s, the time of the paper's 500 epochs.
`xla_flags` records the XLA_FLAGS of the process, so runs with other compiler flags
(e.g. CUDA graphs for loops) can be compared: run the script once per setting.
Rows {device, network, unroll, networks, epoch_s, steps_per_s, compile_s, xla_flags}
go to experiments/results/bench_train.json.
"""

from __future__ import annotations

import argparse
import os
import statistics

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

# name -> (network, action space) as trained by experiments.reproduce
NETWORKS = {"policy_torque": ("policy", "torque"), "policy_structured": ("policy", "structured"),
            "policy_pd": ("policy", "pd"), "estimator": ("estimator", "pd"),
            "end_to_end": ("end_to_end", "pd")}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--networks", nargs="+", default=["policy_pd", "estimator", "end_to_end"],
                   choices=list(NETWORKS))
    p.add_argument("--unrolls", type=int, nargs="+", default=[1, 8])
    p.add_argument("--vmapped", type=int, nargs="+", default=[1],
                   help="networks (seeds) trained together by vmap")
    p.add_argument("--samples", type=int, default=264_450)
    p.add_argument("--epochs", type=int, default=3, help="timed epochs after the first")
    p.add_argument("--label", default="", help="free text stored with the rows")
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    if a.epochs < 1 or a.samples < 1 or min(a.unrolls) < 1 or min(a.vmapped) < 1:
        p.error("--epochs, --samples, --unrolls and --vmapped must be >= 1")
    return a


def measure(name: str, unroll: int, vmapped: int, data: dict, epochs: int) -> dict:
    """1 + `epochs` epochs of learning.train.train_many, timed by its own per-epoch wall
    times (curves["epoch_s"]; the first includes the compile)."""
    from learning import train as T

    network, space = NETWORKS[name]
    cfg = T.TrainConfig(network=network, action_space=space, unroll=unroll, epochs=1 + epochs)
    res = T.train_many(cfg, data, tuple(range(vmapped)), verbose=False)
    compile_s, times = res.curves["epoch_s"][0], res.curves["epoch_s"][1:]
    epoch_s = statistics.median(times)
    k, t = data["state"].shape[:2]
    train_idx, _ = T.split_rollouts(k, cfg.test_fraction, cfg.split_seed)
    steps = len(train_idx) * t // cfg.batch_size
    return dict(network=name, unroll=unroll, networks=vmapped,
                samples=int(data["state"].shape[0] * data["state"].shape[1]),
                steps_per_epoch=steps, epoch_s=round(epoch_s, 4),
                steps_per_s=round(vmapped * steps / epoch_s, 1),
                paper_500_epochs_s=round(500 * epoch_s, 1), compile_s=round(compile_s, 2))


def main(argv=None) -> None:
    args = parse(argv)
    from experiments.bench_scaling import synthetic_dataset
    from experiments.results_io import device_name, markdown_table

    dev, flags = device_name(), os.environ.get("XLA_FLAGS", "")
    data = synthetic_dataset(args.samples)
    rows = []
    for name in args.networks:
        for unroll in args.unrolls:
            for k in args.vmapped:
                r = measure(name, unroll, k, data, args.epochs)
                rows.append(dict(device=dev, **r, xla_flags=flags, label=args.label))
                print(f"{name} unroll {unroll} x{k}: {r['epoch_s']:.3f} s/epoch, "
                      f"{r['steps_per_s']:.0f} steps/s, compile {r['compile_s']:.1f} s",
                      flush=True)
                if not args.no_write:  # a run cut short keeps what it measured
                    _write(rows, dev, complete=False)
    print(markdown_table(rows, ["device", "network", "unroll", "networks", "epoch_s", "steps_per_s",
                       "paper_500_epochs_s", "compile_s", "label"]))
    if not args.no_write and rows:
        print(f"wrote {_write(rows, dev)}")


KEY = ("network", "unroll", "networks", "samples", "xla_flags", "label")


def _write(rows, dev, complete: bool = True):
    """Merge: this device's earlier rows of other settings (KEY) are kept; other
    devices' rows are kept by write_results."""
    import json

    from experiments.results_io import RESULTS, write_results

    old, new = [], {tuple(r.get(k) for k in KEY) for r in rows}
    path = RESULTS / "bench_train.json"
    if path.exists():
        try:
            old = [r for r in json.loads(path.read_text())["rows"]
                   if r.get("device") == dev and tuple(r.get(k) for k in KEY) not in new]
        except (json.JSONDecodeError, KeyError, TypeError):
            old = []
    return write_results("bench_train", old + rows, complete=complete)


if __name__ == "__main__":
    main()
