"""NMPC expert robustness: survival of perturbed starts against perturbation scale.

    python -m experiments.mpc_robustness                    # GPU: 256 rollouts x 5 s
    python -m experiments.mpc_robustness --n 8 --seconds 1 --gaits trot   # CPU

For each gait, the start points are the replanning times of the nominal trajectory
(learning.collect); rollout r starts from point r // 2 with a contact-consistent
perturbation (eq. 6-7) at the data-collection scales times each factor, and the expert
runs --seconds from there (cold start). Survival = no SoloEnv.failure over the whole
rollout (a start with a foot over 2 mm in the floor counts as a failure;
success_rate_valid leaves those starts out). Rows
{gait, factor, scale, n, success_rate, invalid_starts, success_rate_valid, ...} go to
experiments/results/mpc_robustness.json, with survival against factor and against time
in mpc_robustness.png. A gait whose own nominal trajectory falls gets a row saying so.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gaits", nargs="*", default=["trot", "bound", "jump"])
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--factors", type=float, nargs="*", default=[0.25, 0.5, 1.0, 2.0])
    p.add_argument("--scale", type=float, default=None,
                   help="data-collection scale (multiple of the public sigmas); "
                        "default: CollectConfig's")
    from experiments.bench_centroidal import solver_settings

    p.add_argument("--centroidal", default={}, metavar="K=V,...", type=solver_settings,
                   help="ADMM settings for the expert's centroidal solver in place of the "
                        "gait's defaults (as bench_centroidal --solver, e.g. "
                        "'rho_scale=(1,0.5,1),relax=1.0'); rows carry them as `centroidal`")
    p.add_argument("--start-batch", type=int, default=0,
                   help="which batch of perturbed starts (Collector.run_batch's index): "
                        "another index draws other starts")
    p.add_argument("--no-write", action="store_true")
    p.add_argument("--drop-other-devices", action="store_true",
                   help="keep no earlier rows (they predate a change of the expert); by "
                        "default rows of other devices, and this device's of other "
                        "(gait, n), stay")
    return p.parse_args()


def main() -> None:
    args = parse()
    import dataclasses
    import json

    import numpy as np

    from centroidal import mpc as MPC
    from experiments.bench_centroidal import solver_text
    from experiments.results_io import RESULTS, device_name
    from learning.cli import merge_rows
    from learning.collect import CollectConfig, Collector

    dev = device_name()
    rows, curves = [], {}
    print(f"{'gait':>6} {'factor':>6} {'scale':>6} {'n':>5} {'survive':>7} {'invalid':>7} "
          f"{'wall s':>7}")
    solver = solver_text(args.centroidal)
    for gait in args.gaits:
        cfg = CollectConfig(gait=gait, batch=args.n, episode_s=args.seconds,
                            nominal_s=min(2.0, args.seconds - 0.5),
                            expert=MPC.ExpertConfig(gait=gait, centroidal=args.centroidal))
        if args.scale is not None:
            cfg = dataclasses.replace(cfg, scale=args.scale)
        col = Collector(cfg)
        try:
            col.nominal()
        except RuntimeError as e:
            print(f"{gait:>6}: {e}")
            rows.append(dict(device=dev, gait=gait, n=0, success_rate=0.0,
                             note=f"nominal falls: {e}"))
            continue
        for f in args.factors:
            t0 = time.perf_counter()
            _, _, info = col.run_batch(args.start_batch, factor=f)
            wall = time.perf_counter() - t0
            failed = info["failed"]  # (n, R) failed by the end of each period
            ok = 1.0 - failed[:, -1].mean()
            n_valid = args.n - info["invalid_starts"]  # an invalid start counts as failed
            ok_valid = (args.n - failed[:, -1].sum()) / n_valid if n_valid else None
            t_fail = (np.argmax(failed, 1) + 1) * 0.05
            rows.append(dict(device=dev, gait=gait, factor=f, scale=round(cfg.scale * f, 4),
                             n=args.n, seconds=args.seconds, success_rate=round(float(ok), 4),
                             invalid_starts=info["invalid_starts"],
                             success_rate_valid=(None if ok_valid is None
                                                 else round(float(ok_valid), 4)),
                             median_failure_s=(float(np.median(t_fail[failed[:, -1]]))
                                               if failed[:, -1].any() else None),
                             velocity=cfg.resolved().velocity, wall_s=round(wall, 2),
                             **({"centroidal": solver} if solver else {}),
                             **({"start_batch": args.start_batch} if args.start_batch else {})))
            curves[(gait, f)] = 1.0 - failed.mean(0)
            print(f"{gait:>6} {f:>6.2f} {cfg.scale * f:>6.3f} {args.n:>5} {ok:>7.1%} "
                  f"{info['invalid_starts']:>7} {wall:>7.1f}", flush=True)
    if args.no_write:
        return
    # this device's rows of other gaits, batch sizes or factors stay (a jump-only rerun
    # keeps trot's, a rerun of some factors the others)
    path = merge_rows("mpc_robustness", rows, ("gait", "n", "factor", "centroidal",
                                               "start_batch"),
                      drop_others=args.drop_other_devices)
    print("wrote", path)
    plot(json.loads(path.read_text())["rows"], curves, RESULTS / "mpc_robustness.png")


def plot(rows, curves, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    styles = ("-", "--", "-.", ":", (0, (1, 3)), (0, (5, 5)))
    rows = [r for r in rows if "factor" in r]
    def run_of(r):  # rows of other solver settings or other starts are runs of their own
        return (r.get("device", "?"), r["n"], r.get("centroidal") or "",
                int(r.get("start_batch") or 0))

    runs = sorted({run_of(r) for r in rows})
    for j, gait in enumerate(sorted({r["gait"] for r in rows})):
        for i, run in enumerate(runs):  # one line per gait, device, batch, settings, starts
            rs = sorted((r for r in rows if r["gait"] == gait and run_of(r) == run),
                        key=lambda r: r["factor"])
            if rs:
                dev, n, solver, starts = run
                extra = (f", ADMM {solver}" if solver else "") + \
                    (f", starts {starts}" if starts else "")
                a.plot([r["factor"] for r in rs], [r["success_rate"] for r in rs],
                       "os^vD*"[i % 6], ls=styles[i % len(styles)], color=f"C{j}",
                       label=f"{gait} ({dev}, n {n}{extra})" if len(runs) > 1 else gait)
        fs = sorted(f for g, f in curves if g == gait)
        for i, f in enumerate(fs):
            c = curves[(gait, f)]
            b.plot(0.05 * np.arange(1, len(c) + 1), c, color=f"C{j}",
                   ls=styles[i % len(styles)], label=f"{gait} x{f:g}")
    factors = sorted({r["factor"] for r in rows})
    a.set_xscale("log")  # before the ticks: setting the scale brings the minor ones back
    a.set_xticks(factors, [f"{f:g}" for f in factors])
    a.minorticks_off()
    a.axhline(0.95, color="k", ls=":", lw=1)
    a.set(xlabel="perturbation factor (x data-collection scale)",
          ylabel="survival rate", ylim=(0, 1.02), title="survival vs perturbation scale")
    b.set(xlabel="time since the perturbed start [s]", ylabel="surviving fraction",
          ylim=(0, 1.02), title="survival over time")
    a.legend(fontsize=6)
    if curves:
        b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print("wrote", path)


if __name__ == "__main__":
    main()
