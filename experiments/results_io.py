"""Results convention: experiments/results/<name>.json = {"meta": {...}, "rows": [...]}.

Files are written atomically (temporary file + rename), so an interrupted run never
leaves a half-written result.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import tempfile
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
MAX_RUNS = 20  # entries of meta["runs"] kept in a file merged by keys
# when this process started: a run's entry in meta["runs"] is replaced by its later writes
_STARTED = (f"{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')} "
            f"pid {os.getpid()}")


def device_name() -> str:
    import jax

    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"cpu ({os.cpu_count()} cores)"
    return d.device_kind


def meta() -> dict:
    import jax
    import mujoco

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, cwd=RESULTS.parent, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        # A copy of the tree (a remote GPU machine, whose .git may be absent or stale)
        # names its commit through SENSORLOCO_GIT_COMMIT, which wins when set.
        "git_commit": os.environ.get("SENSORLOCO_GIT_COMMIT") or commit or "unknown",
        "host": platform.node(),
        "device": device_name(),
        "n_devices": jax.device_count(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
    }


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_results(name: str, rows: list[dict], out_dir: Path | None = None,
                  merge_other_devices: bool = True, complete: bool = True,
                  keys: tuple[str, ...] | dict | None = None, **extra_meta) -> Path:
    """Write rows; rows of other devices already in the file are kept (CPU + GPU). The
    devices replaced are this process's and every device the new rows name (a CPU run
    also writes rows labelled "cpu (numpy)": rewriting them must not double them).

    keys: those devices' earlier rows are kept too where their values of `keys` differ
    from every new row's (a run of some settings leaves the rows of the others); the new
    rows then carry their run's git_commit, and meta["runs"] keeps every run's entry.
    A dict of keys gives the value a row without the field has (one written before it);
    a function of a row gives the key itself (where settings that differ in their fields
    ran the same program, e.g. a CPU's precisions).

    A benchmark writes after every row with complete=False and once more at its end
    (complete=True): a run cut off by a time limit keeps the rows it measured, and its
    entry in meta["runs"] says "complete": false.

    A file that experiments.assemble_results wrote (meta["assembled_by"]) is replaced
    whole: its rows are other runs' measurements, kept in their own folders."""
    path = (out_dir or RESULTS) / f"{name}.json"
    m = meta() | extra_meta | {"complete": complete}
    mine = {m["device"]} | {r.get("device") for r in rows}
    if callable(keys):
        key = keys
    else:
        items = list(keys.items() if isinstance(keys, dict) else ((k, None) for k in keys or ()))
        key = (lambda r: tuple(r.get(k, d) for k, d in items)) if items else None
    if key:
        rows = [{**r, "git_commit": r.get("git_commit", m["git_commit"])} for r in rows]
    kept, runs = [], []
    if merge_other_devices and path.exists():
        new = {key(r) for r in rows} if key else set()
        try:
            old = json.loads(path.read_text())
            if old.get("meta", {}).get("assembled_by"):  # a file assembled from other runs
                old = {}  # (experiments.assemble_results): a run's own rows replace it whole
            kept = [r for r in old.get("rows", []) if r.get("device") not in mine
                    or (key and key(r) not in new)]
            runs = [x for x in old.get("meta", {}).get("runs", [])
                    if key or x.get("device") != m["device"]]
        except (json.JSONDecodeError, AttributeError):
            kept, runs = [], []
    entry = {k: m[k] for k in ("date", "git_commit", "device", "jax", "complete")}
    if key:
        runs = [x for x in runs if x.get("started") != _STARTED]  # this process's earlier
        #                                                            (partial) writes
        entry["started"] = _STARTED
    m["runs"] = (runs + [entry])[-MAX_RUNS:]
    atomic_write_text(path, json.dumps({"meta": m, "rows": kept + rows}, indent=1) + "\n")
    return path


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    """Rows as a Markdown table (numbers with thousands separators)."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 100 else f"{v:,.0f}"
        if isinstance(v, int):
            return f"{v:,}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
