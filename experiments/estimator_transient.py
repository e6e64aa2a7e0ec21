"""How the estimator's error falls with the time since a rollout's start, on the test
rollouts of its own split: at the start its history holds only the first measurement,
repeated (networks.measurement_history pads so, and so does the controller at reset).

    python -m experiments.estimator_transient --data DATASET --estimators RUN [RUN ...] \\
        [--results-dir DIR] [--no-write]

For each estimator run directory (learning.cli train --network estimator on DATASET)
and each window of time since the rollout's start (edges --edges, seconds), the mean
|estimate - truth| per group of the state (experiments.estimator_ablation.GROUPS), in
units of the training data's std, and its mean over the 43 components ("all"). Rows
{gait, estimator, n_hist, hist_pool, start_oversample, t_from, t_to, error_all,
error_<group>...} go to estimator_transient.json, a plot to estimator_transient.png.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

EDGES = (0.0, 0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 3.0)
STEP_S = 1e-3  # dataset steps


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="the estimators' dataset")
    p.add_argument("--estimators", nargs="+", required=True, help="estimator run directories")
    p.add_argument("--edges", type=float, nargs="+", default=list(EDGES),
                   help="window edges in seconds since the rollout's start")
    p.add_argument("--results-dir", default=None)
    p.add_argument("--no-write", action="store_true")
    return p.parse_args(argv)


def transient_rows(est, truth, std, edges) -> list[dict]:
    """One row per window [edges[i], edges[i+1]) of time since the start: error_all and
    error_<group> (mean |est - truth| / std)."""
    import numpy as np

    from experiments.estimator_ablation import group_errors

    z = np.abs(np.asarray(est) - np.asarray(truth))  # (K, T, 43)
    t = np.arange(z.shape[1]) * STEP_S
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (t >= lo - 1e-9) & (t < hi - 1e-9)
        if not m.any():
            continue
        err = z[:, m].mean((0, 1))
        rows.append(dict(t_from=float(lo), t_to=float(min(hi, z.shape[1] * STEP_S)),
                         error_all=float((err / np.asarray(std)).mean()),
                         **group_errors(err, std)))
    return rows


def plot(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharey=True)
    for ax, key in zip(axes, ("error_all", "error_orientation", "error_lin_vel")):
        for name in dict.fromkeys(r["estimator"] for r in rows):
            rs = [r for r in rows if r["estimator"] == name]
            mid = [0.5 * (r["t_from"] + r["t_to"]) for r in rs]
            ax.step(mid, [r[key] for r in rs], where="mid", marker="o", ms=3,
                    label=f"{name} (x{rs[0]['start_oversample']})")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time since the rollout's start [s]")
        ax.set_title(key.replace("error_", ""), fontsize=9)
    axes[0].set_ylabel("|estimate - truth| / data std (test rollouts)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    args = parse(argv)
    if len(args.edges) < 2 or sorted(args.edges) != list(args.edges) or args.edges[0] < 0:
        raise SystemExit("--edges needs two or more increasing times >= 0")
    from experiments import results_io
    from experiments.estimator_ablation import test_split_predictions
    from learning import store, train

    man = store.read_manifest(args.data)
    gait = man["config"].get("gait")
    rows = []
    for run in args.estimators:
        res = train.load(run)
        if res.config.network != "estimator":
            raise SystemExit(f"{run} holds a {res.config.network!r} network, not an estimator")
        pred = res.predictor(0)
        est, truth = test_split_predictions(pred, res.config, args.data)
        for r in transient_rows(est, truth, pred.out_norm.std, args.edges):
            rows.append(dict(gait=gait, estimator=Path(run).name, run=str(run),
                             n_hist=res.config.n_hist, hist_pool=res.config.hist_pool,
                             start_oversample=res.config.start_oversample,
                             epochs=res.epoch, device=results_io.device_name(), **r))
    print(f"{'estimator':>24} {'window s':>12} {'all':>6} {'orient':>6} {'lin_vel':>7} "
          f"{'ang_vel':>7} {'feet':>6}")
    for r in rows:
        print(f"{r['estimator']:>24} {r['t_from']:5.2f}-{r['t_to']:<5.2f} {r['error_all']:6.3f} "
              f"{r['error_orientation']:6.3f} {r['error_lin_vel']:7.3f} "
              f"{r['error_ang_vel']:7.3f} {r['error_feet']:6.3f}")
    if not args.no_write:
        out = Path(args.results_dir) if args.results_dir else None
        path = results_io.write_results("estimator_transient", rows, out)
        plot(rows, path.with_suffix(".png"))
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
