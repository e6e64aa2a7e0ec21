"""Dataset storage: sharded .npz files plus a JSON manifest, written atomically.

    out/manifest.json       configuration, seeds, package versions, per-shard counts
                            and sha256 checksums, totals, complete flag
    out/shard_00000.npz     the kept rollouts of one collection batch (learning.schema)

A shard is written to a temporary file and renamed into place, then the manifest is
rewritten the same way, so an interrupted run leaves either the old or the new
manifest and never a half-written file that the manifest names. Shards are produced
deterministically from (seed, shard index), so a resumed run regenerates exactly the
missing ones: nothing lost, nothing duplicated. `load` validates the manifest, the
checksums, the schema and the counts, and says what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from learning import schema

FORMAT = "sensorloco-dataset"
VERSION = 2  # 2: the state's base orientation without yaw (mjx_solo.env.STATE_VERSION)
MANIFEST = "manifest.json"


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


class ShardWriter:
    """Open (or resume) a dataset directory for a given configuration (JSON-able).
    expert: the resolved parameters of the expert (Expert.parameters()), recorded in the
    manifest; resuming with other ones is refused (a manifest written before they were
    recorded has none and is resumed on its configuration alone)."""

    def __init__(self, out: str | Path, config: dict, versions: dict, overwrite=False,
                 expert: dict | None = None):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / MANIFEST
        fresh = dict(format=FORMAT, version=VERSION, config=config, versions=versions,
                     shards=[], complete=False)
        if expert is not None:
            fresh["expert"] = expert
        if path.exists() and not overwrite:
            man = read_manifest(self.out)
            if man["config"] != config:
                raise ValueError(
                    f"{self.out} holds a dataset collected with another configuration "
                    f"({_diff(man['config'], config)}); use another output directory or "
                    f"--overwrite")
            if expert is not None and "expert" in man and man["expert"] != expert:
                raise ValueError(
                    f"{self.out} was collected by an expert with other parameters "
                    f"({_diff(man['expert'], expert)}); use another output directory or "
                    f"--overwrite")
            for sh in man["shards"]:  # a shard named by the manifest must be intact
                _verify_shard(self.out, sh)
            self.manifest = man
        else:
            for old in self.out.glob("shard_*.npz"):
                old.unlink()
            self.manifest = fresh
            self._write_manifest()

    @property
    def done(self) -> set[int]:
        return {sh["index"] for sh in self.manifest["shards"]}

    def totals(self) -> dict:
        sh = self.manifest["shards"]
        return dict(shards=len(sh), samples=sum(s["samples"] for s in sh),
                    kept_rollouts=sum(s["kept"] for s in sh),
                    dropped_rollouts=sum(s["dropped"] for s in sh))

    def write(self, index: int, arrays: dict, dropped: int, extra: dict | None = None):
        """Write shard `index` with the kept rollouts in arrays (schema fields)."""
        if index in self.done:
            raise ValueError(f"shard {index} is already in {self.out / MANIFEST}")
        k, t = schema.check_arrays(arrays, where=f"shard {index}")
        path = self.out / shard_name(index)
        _atomic_write(path, lambda f: np.savez(f, **arrays))
        entry = dict(index=index, file=path.name, sha256=sha256(path), kept=int(k),
                     dropped=int(dropped), steps=int(t), samples=int(k * t),
                     rollout_ids=[int(i) for i in arrays["rollout_id"]], **(extra or {}))
        self.manifest["shards"] = sorted(self.manifest["shards"] + [entry],
                                         key=lambda s: s["index"])
        self._write_manifest()

    def finish(self, **summary) -> dict:
        self.manifest.update(complete=True, totals=self.totals(), summary=summary)
        self._write_manifest()
        return self.manifest

    def _write_manifest(self) -> None:
        text = json.dumps(self.manifest, indent=1).encode()
        _atomic_write(self.out / MANIFEST, lambda f: f.write(text))


def versions() -> dict:
    """Package versions and the git commit, for the manifest."""
    import subprocess
    from importlib import metadata

    out = {}
    for pkg in ("sensorloco", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "flax"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    commit = os.environ.get("SENSORLOCO_GIT_COMMIT")
    if not commit:
        try:
            commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], text=True,
                                    capture_output=True, timeout=10,
                                    cwd=Path(__file__).parent).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            commit = ""
    out["git_commit"] = commit or "unknown"
    return out


def _flat(d, prefix=""):
    if not isinstance(d, dict):
        return {prefix: d}
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _diff(a: dict, b: dict) -> str:
    """The first differing fields of two (nested) dicts, named by dotted paths."""
    a, b = _flat(a), _flat(b)
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} now" for k in keys[:4])


def read_manifest(out: str | Path) -> dict:
    path = Path(out) / MANIFEST
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: not a dataset directory (collect one "
                                f"with `python -m learning.collect --out {out}`)")
    try:
        man = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); the file is corrupt") from None
    if man.get("format") != FORMAT or man.get("version") != VERSION:
        hint = (" (version 1 stored the state with the base yaw; recollect it with "
                "`python -m learning.collect`)" if man.get("version") == 1 else "")
        raise ValueError(f"{path}: format {man.get('format')!r} version "
                         f"{man.get('version')!r}, expected {FORMAT!r} version {VERSION}{hint}")
    return man


def _verify_shard(out: Path, sh: dict) -> None:
    path = out / sh["file"]
    if not path.exists():
        raise ValueError(f"{path} is named by the manifest but missing; the dataset is "
                         f"incomplete (re-run the collection with the same --out to resume)")
    if sha256(path) != sh["sha256"]:
        raise ValueError(f"{path}: checksum mismatch, the file is corrupt or was modified "
                         f"(delete it and its manifest entry, or re-collect)")


def load(out: str | Path, fields=None, allow_partial: bool = False) -> dict:
    """All kept rollouts as one dict of arrays (K, T, ...), validated."""
    out = Path(out)
    man = read_manifest(out)
    if not man["complete"] and not allow_partial:
        raise ValueError(f"{out}: the collection did not finish ({len(man['shards'])} "
                         f"shards written); resume it, or pass allow_partial=True")
    if not man["shards"]:
        raise ValueError(f"{out}: the dataset has no shards")
    parts = []
    for sh in man["shards"]:
        _verify_shard(out, sh)
        path = out / sh["file"]
        try:
            with np.load(path) as z:
                arrays = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, OSError, ValueError) as e:
            raise ValueError(f"{path} cannot be read ({e}); the file is corrupt") from None
        k, t = schema.check_arrays(arrays, where=str(path))
        if k != sh["kept"] or t != sh["steps"]:
            raise ValueError(f"{path}: {k} rollouts x {t} steps, the manifest says "
                             f"{sh['kept']} x {sh['steps']}")
        parts.append({f: arrays[f] for f in (fields or arrays)})
    return {f: np.concatenate([p[f] for p in parts]) for f in parts[0]}


def load_aggregate(outs, fields=None) -> tuple[dict, list[int]]:
    """Several datasets of one gait (e.g. an expert dataset and its DAgger rounds) as
    one dict of arrays (K, T, ...), and the rollouts of each (train.split_groups)."""
    outs = [Path(o) for o in outs]
    if not outs:
        raise ValueError("load_aggregate needs at least one dataset directory")
    gaits = {str(o): read_manifest(o)["config"].get("gait") for o in outs}
    if len(set(gaits.values())) > 1:
        raise ValueError(f"the datasets hold different gaits ({gaits}); aggregate one gait")
    parts = [load(o, fields) for o in outs]
    steps = {str(o): p["phase"].shape[1] for o, p in zip(outs, parts) if "phase" in p}
    if len(set(steps.values())) > 1:
        raise ValueError(f"the datasets' rollouts differ in length ({steps} steps); "
                         "collect them with the same --episode-s")
    sizes = [len(next(iter(p.values()))) for p in parts]
    return {f: np.concatenate([p[f] for p in parts]) for f in parts[0]}, sizes


__all__ = ["ShardWriter", "load", "load_aggregate", "read_manifest", "sha256", "shard_name",
           "versions"]
