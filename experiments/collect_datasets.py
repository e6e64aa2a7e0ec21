"""Collect the paper-size expert datasets and record their sizes.

    python -m experiments.collect_datasets --out datasets          # trot, jump, bound
    python -m experiments.collect_datasets --gaits trot --batch 256 --scale 0.2

For each gait, learning.collect gathers at least the paper's number of samples
(trot 264,450, jump 266,350, bound 220,500) into <out>/<gait> (resumed if present).
Rows {gait, samples, kept_rollouts, dropped_rollouts, ...} go to
experiments/results/collect_counts.json; a gait whose expert falls on its own nominal
trajectory gets a row with samples 0 and the reason.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gaits", nargs="*", default=["trot", "jump", "bound"])
    p.add_argument("--out", default="datasets")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--scale", type=float, default=None)
    p.add_argument("--samples", type=int, default=None, help="default: the paper's size")
    p.add_argument("--no-write", action="store_true")
    p.add_argument("--drop-other-devices", action="store_true",
                   help="do not keep other devices' rows (they predate a change of the expert)")
    return p.parse_args()


def main() -> None:
    args = parse()
    import dataclasses

    import jax

    from experiments.results_io import device_name, meta
    from learning.cli import merge_rows
    from learning.collect import PAPER_SAMPLES, CollectConfig, collect

    commit = meta()["git_commit"]  # the code this run imports (HEAD may move while it runs)
    batch = args.batch or (256 if jax.default_backend() != "cpu" else 8)
    rows = []
    for gait in args.gaits:
        cfg = CollectConfig(gait=gait, batch=batch)
        if args.scale is not None:
            cfg = dataclasses.replace(cfg, scale=args.scale)
        target = args.samples or PAPER_SAMPLES.get(gait, 100_000)
        t0 = time.perf_counter()
        try:
            man = collect(cfg, Path(args.out) / gait, target)
        except RuntimeError as e:
            print(f"{gait}: {e}")
            rows.append(dict(gait=gait, samples=0, kept_rollouts=0, dropped_rollouts=0,
                             device=device_name(), note=str(e)))
            continue
        tot = man["totals"]
        kept = tot["kept_rollouts"] / max(1, tot["kept_rollouts"] + tot["dropped_rollouts"])
        rows.append(dict(gait=gait, samples=tot["samples"], kept_rollouts=tot["kept_rollouts"],
                         dropped_rollouts=tot["dropped_rollouts"], kept_fraction=round(kept, 4),
                         paper_samples=PAPER_SAMPLES.get(gait), scale=cfg.scale,
                         episode_s=cfg.episode_s, per_point=cfg.per_point, batch=batch,
                         device=device_name(), git_commit=commit,
                         wall_s=round(time.perf_counter() - t0, 1)))
        print(f"{gait}: {tot['samples']:,} samples, {tot['kept_rollouts']} kept, "
              f"{tot['dropped_rollouts']} dropped ({kept:.0%} kept), "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    if args.no_write:
        return
    # this device's rows of the gaits not collected now stay
    path = merge_rows("collect_counts", rows, ("gait",), drop_others=args.drop_other_devices)
    print("wrote", path)


if __name__ == "__main__":
    main()
