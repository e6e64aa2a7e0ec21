"""Issue 6's result files at their named paths, assembled from the runs that measured them.

    python -m experiments.assemble_results

A paper-scale `experiments.reproduce` on one GPU writes experiments/results/{eval_success,
push_recovery, timing}.json itself. Where a run went on elsewhere (another folder, another
machine) or only some runs hold the rows, this script gathers the paper-scale measurement
of each row from the run folders under experiments/results/ (each written by its own
reproduce or learning.cli call; by default h100_paper, the one run of all three gaits),
and writes:

- eval_success.json: one row per (gait, action_space, input); a later --eval source
  replaces an earlier one's row of the same key (e.g. gpu_bound_floor's retrained bound
  PD policy and estimator replace gpu_paper's bound PD rows);
- push_recovery.json: one row per (gait, action_space, input, direction_deg), from --push;
- timing.json: one row per (gait, what, device), from --timing (timing.json or
  compute_time.json of each folder).

Every row keeps its measured fields and gains `source` (the folder) and `git_commit`
(its own, else its file's); meta["sources"] lists each file with its date, commit and
device. Nothing is computed here: a missing folder or file, a corrupt file, or a row
without its key fields is an error that names it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments.results_io import RESULTS, atomic_write_text, meta

TABLES = {  # name: (key fields, the file names a source may hold it under)
    "eval_success": (("gait", "action_space", "input"), ("eval_success",)),
    "push_recovery": (("gait", "action_space", "input", "direction_deg"), ("push_recovery",)),
    "timing": (("gait", "what", "device"), ("timing", "compute_time")),
}
# h100_pipeline: the whole pipeline of all three gaits as one command on one H100
# (2026-12-22, `reproduce --gait-procs 3 --group-gaits`, 1,454 s). Its timing rows were
# measured on the GPU host's CPU beside the other gaits' compiles (slower: in its own
# REPORT.md); the timing table takes h100_paper's (an earlier reproduction: collect,
# train and trot's and jump's evaluate and push on an H100, the rest on the 2-core CPU),
# measured on the quiet 2-core CPU. Earlier: --eval gpu_paper gpu_bound_floor --push gpu_bound_floor
# --timing cpu_matrix gpu_bound_floor (networks trained separately, partly lost)
# h200_tuned_trot (2026-12-24): trot alone with --recipe tuned's trot (four seeds of the PD
# policy and the estimator, the pair chosen by validation on other starts), collected,
# trained, selected and evaluated on an H200, push and timing on the quiet 2-core CPU: its
# rows replaced h100_pipeline's trot rows. cpu_tuned_trot_redraw (2026-12-24): the same
# trot networks evaluated again on the 2-core CPU with invalid starts redrawn (100 valid
# episodes, where h200_tuned_trot's 100 draws held 98): its success rows replace
# h200_tuned_trot's. h200_tuned_jump_bound (2026-12-24): jump and bound with --recipe
# tuned, collected, trained, evaluated and pushed on an H200, timing on the quiet 2-core
# CPU: its rows replace h100_pipeline's jump and bound rows, so every default row now
# comes from a --recipe tuned run (the older sources stay named for --eval, --push, --timing)
DEFAULTS = {"eval_success": ["h100_pipeline", "h200_tuned_trot", "cpu_tuned_trot_redraw",
                             "h200_tuned_jump_bound"],
            "push_recovery": ["h100_pipeline", "h200_tuned_trot", "h200_tuned_jump_bound"],
            "timing": ["h100_paper", "h200_tuned_trot", "h200_tuned_jump_bound"]}


def _load(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"{path}: not valid JSON ({e}); regenerate it with the script that "
                         "wrote it") from None
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        raise SystemExit(f"{path}: no 'rows' list; not a results file of this project")
    return data


def assemble(name: str, sources: list[str], root: Path = RESULTS) -> tuple[list[dict], list]:
    """The rows of table `name` from the source folders, later sources winning per key."""
    keys, files = TABLES[name]
    merged, used = {}, []
    for src in sources:
        folder = root / src
        if not folder.is_dir():
            raise SystemExit(f"source folder {folder} does not exist (sources of {name}: "
                             f"{', '.join(sources)})")
        found = [folder / f"{f}.json" for f in files if (folder / f"{f}.json").exists()]
        if not found:
            raise SystemExit(f"{folder} holds none of {', '.join(f + '.json' for f in files)}")
        for path in found:
            data = _load(path)
            m = data.get("meta", {})
            used.append({"source": src, "file": path.name, "date": m.get("date"),
                         "git_commit": m.get("git_commit"), "device": m.get("device"),
                         "rows": len(data["rows"])})
            for i, row in enumerate(data["rows"]):
                missing = [k for k in keys if k not in row]
                if missing:
                    raise SystemExit(f"{path}: row {i} lacks {', '.join(missing)}")
                merged[tuple(row[k] for k in keys)] = {
                    **row, "source": src,
                    "git_commit": row.get("git_commit", m.get("git_commit", "unknown"))}
    return list(merged.values()), used


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name in TABLES:
        p.add_argument("--" + name.split("_")[0], dest=name, nargs="+", default=DEFAULTS[name],
                       metavar="FOLDER", help=f"folders of experiments/results/ for {name}.json, "
                       f"later ones winning (default: {' '.join(DEFAULTS[name])})")
    p.add_argument("--out", type=Path, default=RESULTS, help="where to write the three files")
    a = p.parse_args(argv)
    here = meta()
    for name in TABLES:
        rows, used = assemble(name, getattr(a, name))
        m = {k: here[k] for k in ("date", "git_commit")}  # not this machine's device: the
        m |= {"assembled_by": "experiments.assemble_results", "sources": used}  # rows say theirs
        path = a.out / f"{name}.json"
        atomic_write_text(path, json.dumps({"meta": m, "rows": rows}, indent=1) + "\n")
        per = {}
        for r in rows:
            per[r["source"]] = per.get(r["source"], 0) + 1
        print(f"wrote {path}: {len(rows)} rows ("
              + ", ".join(f"{n} from {s}" for s, n in per.items()) + ")")


if __name__ == "__main__":
    main()
