"""Batch-norm statistics of trained networks: the running averages training leaves
(momentum 0.9, about the last ten minibatches) against precise ones recomputed over the
whole training split (learning.train.precise_batch_stats), by the test L1 of each saved
checkpoint (the last two epochs of every run are kept).

    python -m experiments.precise_bn --data DATASET --runs RUN [RUN ...] \\
        [--results-dir DIR] [--no-write]

For every run directory (learning.cli train on DATASET), every seed and every saved
epoch: the test L1 (normalized outputs, the run's own test split) with the running
statistics, with precise statistics over inputs with the run's training noise (as its
layers saw them) and over clean inputs. Rows {gait, run, network, action_space,
input_noise, lr_schedule, seed, epoch, test_running, test_precise, test_precise_clean}
go to precise_bn.json; the table also gives, per run and seed, the change between its
two saved epochs under each kind of statistics (what the running averages add to the
epoch-to-epoch movement of the test loss).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="the runs' dataset")
    p.add_argument("--runs", nargs="+", required=True, help="training run directories")
    p.add_argument("--results-dir", default=None)
    p.add_argument("--no-write", action="store_true")
    return p.parse_args(argv)


def run_rows(run_dir, arrays, gait) -> list[dict]:
    """One row per seed and saved epoch of a run directory."""
    from learning import train

    rows, data = [], None
    for epoch in train.saved_epochs(run_dir):
        res = train.load(run_dir, epoch, precise=False)
        cfg = res.config
        if data is None:  # one run's config and normalizers: the same for every epoch
            data = train.prepare(cfg, arrays, (res.in_norm, res.out_norm))[0]
        kinds = dict(test_running=res,
                     test_precise=train.precise_batch_stats(res, None, data=data),
                     test_precise_clean=train.precise_batch_stats(res, None, input_noise=0,
                                                                  data=data))
        losses = {k: train.held_out_loss(r, None, data=data) for k, r in kinds.items()}
        for i, seed in enumerate(res.seeds):
            rows.append(dict(gait=gait, run=str(run_dir), network=cfg.network,
                             action_space=cfg.action_space, input_noise=cfg.input_noise,
                             lr_schedule=cfg.lr_schedule, seed=int(seed), epoch=int(epoch),
                             **{k: round(float(v[i]), 5) for k, v in losses.items()}))
    return rows


def main(argv=None) -> None:
    args = parse(argv)
    from experiments import results_io
    from learning import store

    try:
        arrays = store.load(args.data)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"--data {args.data}: {e}")
    gait = store.read_manifest(args.data)["config"].get("gait")
    rows, dev = [], results_io.device_name()
    for run in args.runs:
        if not Path(run).is_dir():
            raise SystemExit(f"--runs {run}: no such run directory")
        rows += [dict(r, device=dev) for r in run_rows(run, arrays, gait)]
    print(f"{'run':>40} {'seed':>4} {'epoch':>5} {'running':>8} {'precise':>8} {'clean':>8}")
    for r in rows:
        print(f"{Path(r['run']).name:>40} {r['seed']:4d} {r['epoch']:5d} "
              f"{r['test_running']:8.4f} {r['test_precise']:8.4f} {r['test_precise_clean']:8.4f}")
    print("change between the two saved epochs (|last - previous|):")
    for key in sorted({(r["run"], r["seed"]) for r in rows}):
        rs = sorted((r for r in rows if (r["run"], r["seed"]) == key), key=lambda r: r["epoch"])
        if len(rs) == 2:
            a, b = rs
            print(f"{Path(key[0]).name:>40} {key[1]:4d} {a['epoch']}->{b['epoch']}: running "
                  f"{abs(b['test_running'] - a['test_running']):.4f}, precise "
                  f"{abs(b['test_precise'] - a['test_precise']):.4f}")
    if not args.no_write:
        out = Path(args.results_dir) if args.results_dir else None
        print(f"wrote {results_io.write_results('precise_bn', rows, out)}")


if __name__ == "__main__":
    main()
