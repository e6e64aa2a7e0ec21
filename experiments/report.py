"""REPORT.md from a reproduction's results: tables, figures, and the paper's claims
marked reproduced or not, each with our number.

    python -m experiments.report --results experiments/results --work runs/paper

A controller counts as stable on a gait when at least STABLE (95%) of its episodes
succeed, as failing below FAILING (50%), and as partial in between; a claim of the
paper about a cell is reproduced when our class matches it (partial matches neither).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

STABLE, FAILING = 0.95, 0.5
GAITS = ("trot", "jump", "bound")
# The paper's outcomes (section 4): True = stable gait, False = the robot falls.
PAPER = {
    ("torque", "state"): {"trot": True, "jump": False, "bound": False},
    ("structured", "state"): {"trot": True, "jump": True, "bound": True},
    ("pd", "state"): {"trot": True, "jump": True, "bound": True},
    ("torque", "estimator"): {"trot": False, "jump": False, "bound": False},
    ("structured", "estimator"): {"trot": True, "jump": True, "bound": False},
    ("pd", "estimator"): {"trot": True, "jump": True, "bound": True},
    ("pd", "end_to_end"): {"trot": True, "jump": False, "bound": False},
}
PAPER_POLICY_MS, PAPER_NMPC_MS = 0.5, 35.0
TARGET_C_US = 50.0  # issue 6: policy compute time per action on one CPU core


def _redrawn_note(ev: list[dict]) -> str:
    """The invalid draws (a foot in the floor) replaced by further ones, per gait, or
    the invalid starts left out by an evaluation without redraw."""
    red = {r["gait"]: r["n_redrawn"] for r in ev if r.get("n_redrawn")}
    out = {r["gait"]: r["n_invalid"] for r in ev if r.get("n_invalid")}
    parts = []
    if red:
        parts.append("; invalid draws (a foot more than 2 mm in the floor) replaced by "
                     "further draws: " + ", ".join(f"{g} {n}" for g, n in red.items()))
    if out:
        parts.append("; invalid starts left out: " + ", ".join(f"{g} {n}" for g, n in out.items()))
    return "".join(parts)


def _rows(results: Path, name: str) -> list[dict]:
    p = results / f"{name}.json"
    if not p.exists():
        return []
    d = json.loads(p.read_text())
    return d.get("rows", [])


def _meta(results: Path) -> dict:
    for name in ("eval_success", "train_time", "pipeline_stages"):
        p = results / f"{name}.json"
        if p.exists():
            return json.loads(p.read_text()).get("meta", {})
    return {}


def _shared(row: dict) -> str:
    return f" (together with {', '.join(row['shared_with'])})" if row.get("shared_with") else ""


def _compiles(row: dict) -> str:
    """A stage's XLA compile time (reproduce.CompileClock; a train stage's seconds are
    its epochs' and leave its compiles out)."""
    return f", compiles {row['compile_s']:.0f} s" if "compile_s" in row else ""


def pipeline_seconds(rows, phases=()) -> tuple[float, list[str]]:
    """The wall time of pipeline_stages rows, a stage shared by several gaits (their
    networks trained together) counted once, and the devices they ran on. phases:
    pipeline_phases rows (reproduce --gait-procs), each the wall clock of stages that ran
    side by side: their stages count through it, not one by one."""
    names = {p["phase"] for p in phases}
    seen, total = set(), float(sum(p["seconds"] for p in phases))
    for r in rows:
        if r.get("phase") in names:
            continue
        key = (r["stage"], tuple(r["shared_with"])) if r.get("shared_with") else id(r)
        if key not in seen:
            seen.add(key)
            total += float(r["seconds"])
    return total, sorted({r["device"] for r in [*rows, *phases]})


def _phase_row(p: dict) -> str:
    """A pipeline_phases row of the wall-time table: stages of several gaits side by side
    in processes (reproduce --gait-procs), or the training in the parent process."""
    what = ", ".join(p["stages"])
    if p["stages"] != ["train"]:
        where = "the CPU" if str(p["device"]).startswith("cpu") else "the accelerator"
        what += f" side by side ({p['procs']} processes at a time on {where})"
    what += ", wall clock" + ("" if p.get("complete", True) else ", interrupted")
    return f"| {', '.join(p['gaits'])} | {what} | {p['device']} | {p['seconds']:.0f} |"


def classify(rate: float | None) -> str:
    if rate is None:
        return "not run"
    return "stable" if rate >= STABLE else ("fails" if rate < FAILING else "partial")


def pct(rate: float) -> str:
    """A success rate in whole percent, or to a tenth where whole percent would round it
    across a threshold (94.9% is partial, not the stable "95%")."""
    return f"{rate:.0%}" if classify(round(rate, 2)) == classify(rate) else f"{rate:.1%}"


def _fmt(x, nd=2, unit=""):
    return "-" if x is None else f"{x:.{nd}f}{unit}"


def success_table(rows: list[dict], gaits) -> tuple[str, list[dict]]:
    by = {(r["gait"], r["action_space"], r["input"]): r for r in rows}
    head = "| action space | input | " + " | ".join(f"{g}: ours (paper)" for g in gaits) + " |"
    lines = [head, "|" + "---|" * (2 + len(gaits))]
    claims = []
    keys = [("nmpc", "expert")] + list(PAPER)
    for space, inp in keys:
        cells = []
        for g in gaits:
            r = by.get((g, space, inp))
            rate = None if r is None else r["success_rate"]
            paper = PAPER.get((space, inp), {}).get(g)
            ours = "-" if r is None else f"{pct(rate)} of {r['n']}"
            ptxt = "" if paper is None else (" (stable)" if paper else " (falls)")
            cells.append(ours + ptxt)
            if paper is not None and r is not None:
                c = classify(rate)
                claims.append(dict(gait=g, action_space=space, input=inp, paper=paper,
                                   ours=c, rate=rate,
                                   reproduced=(c == "stable") == paper and c != "partial"))
        lines.append(f"| {space} | {inp} | " + " | ".join(cells) + " |")
    return "\n".join(lines), claims


def write(results, work, gaits=GAITS, quick: bool = False) -> Path:
    results, work = Path(results), Path(work)
    ev = _rows(results, "eval_success")
    gaits = [g for g in gaits if any(r["gait"] == g for r in ev)] or list(gaits)
    meta = _meta(results)
    title = " (quick run: tiny sizes, numbers not meaningful)" if quick else ""
    out = [f"# Reproduction report{title}",
           "",
           f"Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by "
           f"`python -m experiments.reproduce{' --quick' if quick else ''}` from the JSON "
           f"in this folder; commit {meta.get('git_commit', '?')}, device "
           f"{meta.get('device', '?')}.", ""]
    table, claims = success_table(ev, gaits)
    out += ["## Success rates (closed loop, perturbed starts)", "",
            f"Stable: at least {STABLE:.0%} of the episodes succeed; fails: below "
            f"{FAILING:.0%}. Episodes of {ev[0]['seconds'] if ev else '?'} s from "
            "contact-consistent perturbed starts (the collection's scales)"
            + _redrawn_note(ev) + ".", "", table, ""]
    out += selection_section(_rows(results, "seed_selection"), ev, gaits)
    vel = [r for r in ev if r.get("velocity_error") is not None]
    if vel:
        out += ["## Velocity tracking (successful episodes, second half)", "",
                "| gait | action space | input | forward velocity | error vs command | "
                "error vs expert |", "|---|---|---|---|---|---|"]
        for r in vel:
            out.append(f"| {r['gait']} | {r['action_space']} | {r['input']} | "
                       f"{_fmt(r.get('v_forward'), 3)} | {_fmt(r.get('velocity_error'), 3)} | "
                       f"{_fmt(r.get('velocity_error_expert'), 3)} |")
        out.append("")
    out += ["## The paper's claims", "", "| claim | gait | paper | ours | reproduced |",
            "|---|---|---|---|---|"]
    for c in claims:
        out.append(f"| {c['action_space']} policy, {c['input']} input | {c['gait']} | "
                   f"{'stable' if c['paper'] else 'falls'} | {c['ours']} ({pct(c['rate'])}) | "
                   f"{'yes' if c['reproduced'] else 'NO'} |")
    tm = _rows(results, "timing")
    if tm:
        pol = [r["us_per_call"] for r in tm if r["what"] != "nmpc replan"]
        nm = [r["us_per_call"] for r in tm if r["what"] == "nmpc replan"]
        if pol:
            out.append(f"| policy compute time per action <= {PAPER_POLICY_MS} ms | all | "
                       f"{PAPER_POLICY_MS} ms | {max(pol) / 1000:.3f} ms (slowest) | "
                       f"{'yes' if max(pol) / 1000 <= PAPER_POLICY_MS else 'NO'} |")
        cexp = [r["us_per_call"] for r in tm if r["what"].endswith("C export")]
        if cexp:  # the form a robot runs (learning/c): the 50 µs per action
            out.append(f"| deployed controller (C export) per action <= {TARGET_C_US:.0f} µs "
                       f"| all | {PAPER_POLICY_MS} ms | {max(cexp):.1f} µs (slowest) | "
                       f"{'yes' if max(cexp) <= TARGET_C_US else 'NO'} |")
        if nm:
            out.append(f"| NMPC replan about {PAPER_NMPC_MS:.0f} ms | all | {PAPER_NMPC_MS} ms "
                       f"| {min(nm) / 1000:.1f}-{max(nm) / 1000:.1f} ms | (ours, measured "
                       "the same way) |")
    out.append("")
    if tm:
        out += ["## Compute time per call (CPU)", "", "| gait | what | device | µs |",
                "|---|---|---|---|"]
        out += [f"| {r['gait']} | {r['what']} | {r['device']} | {r['us_per_call']:.1f} |"
                for r in tm]
        out.append("")
    tt = _rows(results, "train_time")
    st = _rows(results, "pipeline_stages")
    if tt or st or _rows(results, "pipeline_phases"):
        out += ["## Wall time", "", "| gait | stage / network | device | seconds |",
                "|---|---|---|---|"]
        out += [f"| {r['gait']} | {r['stage']}{_shared(r)}{_compiles(r)} | {r['device']} | "
                f"{r['seconds']:.0f} |" for r in st]
        out += [f"| {r['gait']} | train {r['network']} ({r['epochs']} epochs, "
                f"{r['samples']:,} samples){_shared(r)} | {r['device']} | {r['seconds']:.0f} |"
                for r in tt]
        ph = _rows(results, "pipeline_phases")
        out += [_phase_row(p) for p in ph]
        if st or ph:
            total, devs = pipeline_seconds(st, ph)
            how = "the phases above, side by side" if ph else "the stages above, a shared one once"
            out.append(f"| all | whole pipeline ({how}) | {', '.join(devs)} | {total:.0f} |")
            if len(devs) > 1:  # a pipeline continued on another machine: each one's part
                for d in devs:
                    part = pipeline_seconds([r for r in st if r["device"] == d],
                                            [p for p in ph if p["device"] == d])[0]
                    out.append(f"| all | the stages that ran on {d} | {d} | {part:.0f} |")
        out.append("")
    pu = _rows(results, "push_recovery")
    if pu:
        out += ["## Push recovery (largest impulse survived, N s)", "",
                "| gait | controller | " + " | ".join(
                    f"{d:g}°" for d in sorted({r['direction_deg'] for r in pu})) + " |",
                "|---|---|" + "---|" * len({r['direction_deg'] for r in pu})]
        for key in sorted({(r["gait"], r["action_space"], r["input"]) for r in pu}):
            rs = sorted((r for r in pu if (r["gait"], r["action_space"], r["input"]) == key),
                        key=lambda r: r["direction_deg"])
            out.append(f"| {key[0]} | {key[1]} / {key[2]} | " +
                       " | ".join(f"{r['max_impulse_ns']:.2f}" for r in rs) + " |")
        out.append("")
    out += dagger_section(_rows(results, "dagger"), gaits)
    figs = [f for f in ("fig2_velocity.png", "fig3_test_loss.png", "fig4_push.png",
                        "dagger.png") if (results / f).exists()]
    if figs:
        out += ["## Figures", ""] + [f"![{f}]({f})" for f in figs] + [""]
    vids = []
    for g in gaits:
        info = {}
        for path, key in ((work / g / "videos" / "videos.json", None),
                          (work / g / "evaluate.json", "videos")):  # older runs: here
            try:
                info = json.loads(path.read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                continue
            info = info.get(key, {}) if key else info
            if info:
                break
        vids += [(g, label, v) for label, v in info.items()]
    if vids:
        out += ["## Videos", "", "One episode each, rendered with MuJoCo (not in git: "
                "`experiments.reproduce` writes them into its work folder).", "",
                "| gait | controller | episode | outcome | file |", "|---|---|---|---|---|"]
        out += [f"| {g} | {label} | {v['episode']} | "
                f"{'succeeds' if v['success'] else 'falls'} | `{v['path']}` |"
                for g, label, v in vids]
        out.append("")
    path = results / "REPORT.md"
    path.write_text("\n".join(out))
    return path


def selection_section(rows: list[dict], ev: list[dict], gaits) -> list[str]:
    """Beyond the paper (reproduce --seeds K): every candidate's validation success, the
    chosen seed's, and the chosen controller's success on the evaluation's own starts."""
    rows = [r for r in rows if r["gait"] in gaits]
    if not rows:
        return []
    test = {(r["gait"], r["action_space"], r["input"]): r["success_rate"] for r in ev}
    out = ["## Seed selection (beyond the paper)", "",
           "Each network trained with several seeds; the select stage ran every candidate "
           "(each policy seed on the true state, every PD policy seed with every estimator "
           "seed, each end-to-end seed) from validation starts drawn apart from the "
           f"evaluation's (perturbation seed {rows[0]['episodes_seed']}), and the evaluation "
           "above uses the chosen ones. The spread is what one seed would be a draw from.", "",
           "| gait | network | input | candidates | validation: worst / mean / best | chosen "
           "| chosen: validation | chosen: evaluation |", "|---|---|---|---|---|---|---|---|"]
    for g in gaits:
        keys = dict.fromkeys((r["network"], r["input"]) for r in rows if r["gait"] == g)
        for net, inp in keys:
            rs = [r for r in rows if (r["gait"], r["network"], r["input"]) == (g, net, inp)]
            s = [r["success_rate"] for r in rs]
            ch = next((r for r in rs if r.get("chosen")), None)
            space = "pd" if net == "end_to_end" else net.removeprefix("policy_")
            name = "-" if ch is None else f"seed {ch['seed']}" + (
                "" if ch["estimator_seed"] is None else f", estimator seed {ch['estimator_seed']}")
            t = test.get((g, space, inp))
            out.append(f"| {g} | {net} | {inp} | {len(rs)} | {pct(min(s))} / "
                       f"{pct(sum(s) / len(s))} / {pct(max(s))} | {name} | "
                       f"{'-' if ch is None else pct(ch['success_rate'])} | "
                       f"{'-' if t is None else pct(t)} |")
    return out + [""]


def dagger_section(rows: list[dict], gaits) -> list[str]:
    """Beyond the paper: success per DAgger round of the reproduction's own run (the
    stage dagger, run name "dagger") beside its control, per gait and input."""
    rows = [r for r in rows if r.get("run") == "dagger" and r["gait"] in gaits]
    if not rows:
        return []
    out = ["## Beyond the paper: DAgger with the NMPC as teacher", "",
           "The PD policy + estimator fine-tuned on the expert's labels at the states a "
           "mixture of its torque and the expert's visits (`learning.dagger`), beside a "
           "control fine-tuned the same epochs on the expert data alone; success from the "
           "evaluation's starts.", "",
           "| gait | input | round | DAgger | control | mixed rollouts kept / fell |",
           "|---|---|---|---|---|---|"]
    by = {(r["gait"], r["input"], r["round"], bool(r["control"])): r for r in rows}
    for g, inp, k in sorted({(r["gait"], r["input"], r["round"]) for r in rows}):
        d, c = by.get((g, inp, k, False)), by.get((g, inp, k, True))
        kept = ("-" if d is None or d.get("dropped_rollouts") is None or k == 0
                else f"{d['kept_rollouts']} / {d['dropped_rollouts']}")
        out.append(f"| {g} | {inp} | {k} | "
                   f"{'-' if d is None else format(d['success_rate'], '.0%')} | "
                   f"{'-' if c is None else format(c['success_rate'], '.0%')} | {kept} |")
    for g in sorted({r["gait"] for r in rows}):
        est = [r for r in rows if r["gait"] == g and r["input"] == "estimator"]
        last = max((r["round"] for r in est), default=0)
        d = by.get((g, "estimator", last, False))
        c = by.get((g, "estimator", last, True))
        if d is not None and c is not None and last > 0:
            ahead = d["success_rate"] > c["success_rate"]
            out += ["", f"{g}, round {last}, PD + estimator: DAgger {d['success_rate']:.0%} "
                        f"against the control's {c['success_rate']:.0%} "
                        f"({'DAgger ahead' if ahead else 'no gain from DAgger'})."]
    return out + [""]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    p.add_argument("--work", type=Path, default=Path("runs/paper"))
    p.add_argument("--quick", action="store_true")
    a = p.parse_args()
    print("wrote", write(a.results, a.work, quick=a.quick))


if __name__ == "__main__":
    main()
