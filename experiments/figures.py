"""The paper's figures from a reproduction's outputs (experiments.reproduce).

    python -m experiments.figures --work runs/paper --results experiments/results

fig2_velocity.png   forward velocity of the expert and of the three action spaces
                    (estimator input), mean +- std over successful episodes, per gait
fig3_test_loss.png  test L1 loss (normalized outputs) per epoch of the three policies,
                    per gait
fig4_push.png       push recovery: largest impulse survived per direction (polar), per
                    gait, PD policy with the estimator beside the expert
dagger.png          success per DAgger round beside its control (learning.dagger)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

SPACES = ("torque", "structured", "pd")
COLORS = {"nmpc/expert": "k", "torque": "tab:red", "structured": "tab:orange", "pd": "tab:blue"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig2_velocity(work: Path, gaits, out: Path) -> Path | None:
    data = {g: json.loads((work / g / "velocity_traces.json").read_text())
            for g in gaits if (work / g / "velocity_traces.json").exists()}
    if not data:
        return None
    plt = _plt()
    import numpy as np

    fig, axes = plt.subplots(len(data), 2, figsize=(11, 3.2 * len(data)), squeeze=False)
    for row, (g, d) in zip(axes, data.items()):
        for ax, inp in zip(row, ("state", "estimator")):
            names = ["expert"] + [f"{s}/{inp}" for s in SPACES]
            for name in names:
                tr = d["traces"].get(name)
                if tr is None:
                    continue
                t, m, s = (np.asarray(tr[k], float) for k in ("t", "mean", "std"))
                key = "nmpc/expert" if name == "expert" else name.split("/")[0]
                lab = f"{'NMPC' if name == 'expert' else key} ({tr['n']} ok)"
                ax.plot(t, m, color=COLORS[key], lw=1.2, label=lab)
                ax.fill_between(t, m - s, m + s, color=COLORS[key], alpha=0.15, lw=0)
            ax.axhline(d["command"], color="grey", ls=":", lw=1)
            ax.set(title=f"{g}: policies on the {inp} input", xlabel="time [s]",
                   ylabel="forward velocity [m/s]")
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = out / "fig2_velocity.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig3_test_loss(work: Path, gaits, out: Path) -> Path | None:
    from experiments.reproduce import chosen_path

    curves = {}
    for g in gaits:
        for s in SPACES:  # the networks the evaluation ran (reproduce --seeds: the chosen)
            p = chosen_path(work / g, f"policy_{s}") / "curves.json"
            if p.exists():
                curves[(g, s)] = json.loads(p.read_text())
    if not curves:
        return None
    plt = _plt()
    import numpy as np

    gs = [g for g in gaits if any(k[0] == g for k in curves)]
    fig, axes = plt.subplots(1, len(gs), figsize=(4.2 * len(gs), 3.4), squeeze=False)
    for ax, g in zip(axes[0], gs):
        for s in SPACES:
            c = curves.get((g, s))
            if c is None:
                continue
            te = np.asarray(c["test_loss"], float).reshape(len(c["epoch"]), -1).mean(1)
            ax.plot(c["epoch"], te, color=COLORS[s], label=s)
        ax.set(title=f"{g}: policy test loss", xlabel="epoch", ylabel="L1 (normalized)",
               yscale="log")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "fig3_test_loss.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig4_push(results: Path, gaits, out: Path) -> Path | None:
    p = results / "push_recovery.json"
    if not p.exists():
        return None
    rows = json.loads(p.read_text())["rows"]
    gs = [g for g in gaits if any(r["gait"] == g for r in rows)]
    if not gs:
        return None
    plt = _plt()
    import numpy as np

    fig = plt.figure(figsize=(4.2 * len(gs), 4.2))
    for i, g in enumerate(gs):
        ax = fig.add_subplot(1, len(gs), i + 1, projection="polar")
        for key, color, lab in ((("pd", "estimator"), "tab:blue", "PD policy + estimator"),
                                (("nmpc", "expert"), "k", "NMPC expert")):
            rs = sorted((r for r in rows if r["gait"] == g
                         and (r["action_space"], r["input"]) == key),
                        key=lambda r: r["direction_deg"])
            if not rs:
                continue
            th = np.deg2rad([r["direction_deg"] for r in rs] + [rs[0]["direction_deg"]])
            imp = [r["max_impulse_ns"] for r in rs] + [rs[0]["max_impulse_ns"]]
            ax.plot(th, imp, "o-", color=color, label=lab, ms=3)
        ax.set_title(f"{g}: max impulse [N s]\n(0 deg = forward)", fontsize=9)
        ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(-0.2, -0.2))
    fig.tight_layout()
    path = out / "fig4_push.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig_dagger(results: Path, out: Path) -> Path | None:
    """Closed-loop success per DAgger round (learning.dagger), solid, beside its control
    (the same fine-tuning on the expert data alone), dashed; one curve per run / input."""
    p = results / "dagger.json"
    if not p.exists():
        return None
    rows = json.loads(p.read_text())["rows"]
    if not rows:
        return None
    plt = _plt()
    gaits = sorted({r["gait"] for r in rows})
    fig, axes = plt.subplots(1, len(gaits), figsize=(8.5 * len(gaits), 3.6), squeeze=False)
    for ax, g in zip(axes[0], gaits):
        curves = sorted({(r["run"], r["input"]) for r in rows if r["gait"] == g})
        for i, (run, inp) in enumerate(curves):
            color = f"C{i}"
            for control, style in ((False, "o-"), (True, "s--")):
                rs = sorted((r for r in rows if r["gait"] == g and r["run"] == run
                             and r["input"] == inp
                             and (r["control"] == control or r["round"] == 0)),
                            key=lambda r: r["round"])
                if len(rs) < 2:
                    continue
                beta = next((r["beta"] for r in rs if r["round"] > 0), None)
                lab = (f"{run}, {inp}: control (expert data only)" if control else
                       f"{run}, {inp}: DAgger beta {beta}")
                ax.plot([r["round"] for r in rs], [100 * r["success_rate"] for r in rs],
                        style, color=color, label=lab, ms=4)
        ax.set_xticks(range(1 + max(r["round"] for r in rows if r["gait"] == g)))
        ax.set_xlabel("round (+ fine-tune epochs each)")
        ax.set_ylabel("success [%]")
        ax.set_ylim(-3, 103)  # curves at 0% and 100% stay visible
        ax.set_title(f"{g}: PD policy, {rows[0]['seconds']:g} s episodes")
        ax.grid(alpha=0.3)
        # beside the axes: inside them the legend hid the curves near 100%
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    path = out / "dagger.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def make_all(work, gaits, results) -> list[Path]:
    work, results = Path(work), Path(results)
    results.mkdir(parents=True, exist_ok=True)
    paths = [fig2_velocity(work, gaits, results), fig3_test_loss(work, gaits, results),
             fig4_push(results, gaits, results), fig_dagger(results, results)]
    for p in paths:
        if p is not None:
            print("wrote", p)
    return [p for p in paths if p is not None]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("runs/paper"))
    p.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    p.add_argument("--gaits", nargs="+", default=["trot", "jump", "bound"])
    a = p.parse_args()
    make_all(a.work, a.gaits, a.results)


if __name__ == "__main__":
    main()
