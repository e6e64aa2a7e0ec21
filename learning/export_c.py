"""The exported controller in C (learning/c/): for a robot's computer, and timed per action.

learning.export folds a trained proprioceptive controller into plain affine layers and
runs them in numpy (`NumpyController`), where most of a step is Python's call overhead.
The same computation in C99 (`learning/c/sensorloco_controller.{h,c}`, no dependencies
beyond libc) is what a robot would run; this module writes it out with the parameters as
a C header, builds it into a shared library and drives it from Python:

    exp = export.load("trot_pd.npz")                 # or export.from_controller(ctrl)
    write_sources(exp, "robot/")                     # .c, .h and controller_params.h
    pol = CController(exp)                           # compiled with `cc` (cached)
    tau = pol.step(meas, phase)                      # as NumpyController.step
    ns = pol.bench_ns(20000)                         # per-step times, measured in C

    python -m learning.export_c trot_pd.npz --out robot/   # the same from a shell

The library is built once per source and flag set into a cache folder
($SENSORLOCO_CACHE, else ~/.cache/sensorloco) with `$CC` (default `cc`).
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from learning.actions import action_dim
from learning.export import NumpyController
from learning.export import load as load_export
from learning.networks import MEAS_DIM, phase_dim

SRC = Path(__file__).resolve().parent / "c"
NAME = "sensorloco_controller"
VERSION = 3  # SLC_VERSION of the header (3: 33-channel measurements)
KINDS, SPACES = ("estimator", "end_to_end"), ("torque", "pd", "structured")
DEFAULT_FLAGS = ("-O3", "-march=native", "-std=c99")


def pack(exp) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ints, floats, weights) of an export (its dict, a NumpyController or a saved
    .npz path), in the layout of sensorloco_controller.h."""
    if isinstance(exp, (str, os.PathLike)):
        exp = load_export(exp)
    if isinstance(exp, NumpyController):
        kind, space, n_hist, pool, measured = exp.kind, exp.space, exp.n_hist, exp.pool, \
            exp.measured
        gains = (exp.kp, exp.kd, exp.kp_track, exp.kd_track)
        limit, encodings = exp.limit, exp.phase_encodings
        stages = [[(w[:-1], w[-1]) for w in st] for st in exp._w]
    else:
        kind, space, n_hist = exp["kind"], exp["action_space"], exp["n_hist"]
        pool, measured = exp.get("hist_pool", 1), exp.get("measured", False)
        gains, limit, stages = exp["gains"], exp["torque_limit"], exp["stages"]
        encodings = exp.get("phase_encodings", ["linear", "linear"])
    k = [phase_dim(e) for e in encodings]
    if kind not in KINDS or space not in SPACES:
        raise ValueError(f"kind must be one of {KINDS} and action space one of {SPACES}, "
                         f"got {kind!r}, {space!r}")
    if len(stages) != 2:
        raise ValueError(f"an export has two stages of layers, got {len(stages)}")
    dims, weights = [], []
    for st in stages:
        d = [int(np.shape(st[0][0])[0])]
        for w, b in st:
            w, b = np.asarray(w, np.float32), np.asarray(b, np.float32).reshape(1, -1)
            if w.shape[0] != d[-1] or b.shape[1] != w.shape[1]:
                raise ValueError(f"layer shapes do not chain: {w.shape} after width {d[-1]}")
            d.append(int(w.shape[1]))
            weights.append(np.vstack([w, b]).ravel())
        dims.append(d)
    n_act = action_dim(space)
    if dims[0][0] != int(n_hist) * MEAS_DIM + k[0] or dims[1][0] != dims[0][-1] + k[1] \
            or dims[1][-1] != n_act:
        raise ValueError(f"stage widths do not chain: {dims[0]} then {dims[1]} (want input "
                         f"{int(n_hist) * MEAS_DIM + k[0]} = history + phase ({k[0]}), the "
                         f"second stage taking the first's output + phase ({k[1]}), action "
                         f"{n_act})")
    w = np.concatenate(weights).astype(np.float32)
    if not np.isfinite(w).all():
        raise ValueError("the export has non-finite weights: retrain or re-export it")
    ints = [VERSION, KINDS.index(kind), SPACES.index(space), int(n_hist), int(pool),
            int(bool(measured)), len(stages[0]), len(stages[1]), *k, *dims[0], *dims[1]]
    floats = [*map(float, gains), float(limit)]
    return np.asarray(ints, np.int32), np.asarray(floats, np.float32), w


def _cache_dir() -> Path:
    env = os.environ.get("SENSORLOCO_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "sensorloco"


def build(flags=DEFAULT_FLAGS, cc: str | None = None, out_dir=None) -> Path:
    """The shared library of the C controller, compiled with `cc flags` (cached by the
    source's and the flags' hash; written atomically)."""
    cc = cc or os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise RuntimeError(f"no C compiler {cc!r} on PATH: install one (e.g. gcc) or set CC")
    src = SRC / f"{NAME}.c"
    key = hashlib.sha256(src.read_bytes() + (SRC / f"{NAME}.h").read_bytes()
                         + " ".join([cc, *flags]).encode()).hexdigest()[:16]
    out = Path(out_dir) if out_dir is not None else _cache_dir() / "c"
    lib = out / f"lib{NAME}-{key}.so"
    if lib.exists():
        return lib
    out.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out)
    os.close(fd)
    cmd = [cc, *flags, "-shared", "-fPIC", "-o", tmp, str(src), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        os.unlink(tmp)
        raise RuntimeError(f"compiling the C controller failed ({' '.join(cmd)}):\n{r.stderr}")
    os.replace(tmp, lib)
    return lib


def _library(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    P, F = ctypes.c_void_p, ctypes.POINTER(ctypes.c_float)
    lib.slc_create.restype, lib.slc_create.argtypes = P, [P, P, P]
    lib.slc_free.argtypes = lib.slc_reset.argtypes = [P]
    lib.slc_step.restype = ctypes.c_int
    lib.slc_step.argtypes = [P, P, ctypes.c_float, P]
    for f in (lib.slc_first_output, lib.slc_history):
        f.restype, f.argtypes = F, [P, ctypes.POINTER(ctypes.c_int)]
    lib.slc_set_resum_every.argtypes = [P, ctypes.c_long]
    lib.slc_bench.argtypes = [P, P, ctypes.c_float, ctypes.c_int, P]
    return lib


class CController:
    """The C controller of an export, one robot: step / reset / estimate as
    NumpyController, plus bench_ns (per-step times measured inside C)."""

    def __init__(self, exp, flags=DEFAULT_FLAGS, cc: str | None = None):
        ints, floats, w = pack(exp)
        self.flags = tuple(flags)
        self._lib = _library(build(self.flags, cc))
        self._ptr = self._lib.slc_create(ints.ctypes.data, floats.ctypes.data, w.ctypes.data)
        if not self._ptr:
            raise ValueError("the C controller refused the export's layout (widths of the "
                             "history, the stages or the action do not fit)")
        self.kind, self.space = KINDS[ints[1]], SPACES[ints[2]]
        self._tau = np.zeros(12, np.float32)
        n = ctypes.c_int()
        out = self._lib.slc_first_output(self._ptr, ctypes.byref(n))
        self._first = np.ctypeslib.as_array(out, (n.value,))  # a view, kept current
        out = self._lib.slc_history(self._ptr, ctypes.byref(n))
        self.history = np.ctypeslib.as_array(out, (n.value,))  # [features, phase input]
        self.estimate = self._first if self.kind == "estimator" else None

    def __del__(self):
        if getattr(self, "_ptr", None):
            self._lib.slc_free(self._ptr)
            self._ptr = None

    def reset(self) -> None:
        self._lib.slc_reset(self._ptr)

    def set_resum_every(self, n: int) -> None:
        self._lib.slc_set_resum_every(self._ptr, int(n))

    def step(self, meas, phase) -> np.ndarray:
        """(33,) measurement, () phase -> (12,) torque (an internal buffer: copy to keep)."""
        meas = np.ascontiguousarray(meas, np.float32)
        if meas.shape != (MEAS_DIM,):
            raise ValueError(f"meas must be a finite ({MEAS_DIM},) array, got {meas.shape}")
        if self._lib.slc_step(self._ptr, meas.ctypes.data, float(phase), self._tau.ctypes.data):
            raise ValueError(f"meas must be a finite ({MEAS_DIM},) array, got {meas}")
        return self._tau

    def bench_ns(self, n: int, meas=None, phase: float = 0.3) -> np.ndarray:
        """(n,) ns of n steps on one measurement, each timed in C (after a reset)."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        meas = np.ascontiguousarray(np.linspace(-1.0, 1.0, MEAS_DIM) if meas is None
                                    else meas, np.float32)
        ns = np.zeros(int(n), np.float64)
        self.reset()
        self._lib.slc_bench(self._ptr, meas.ctypes.data, float(phase), int(n), ns.ctypes.data)
        return ns


def _c_array(ctype: str, name: str, a: np.ndarray, per_line: int) -> str:
    if ctype == "int32_t":
        vals = [str(int(v)) for v in np.ravel(a)]
    else:  # 9 digits round-trip a float32; a literal with a point or exponent takes "f"
        vals = [(t if any(c in t for c in ".e") else t + ".0") + "f"
                for t in (f"{float(v):.9g}" for v in np.ravel(a))]
    lines = [", ".join(vals[i:i + per_line]) for i in range(0, len(vals), per_line)]
    return (f"static const {ctype} {name}[{len(vals)}] = {{\n    "
            + ",\n    ".join(lines) + "\n};\n")


def write_sources(exp, out_dir) -> Path:
    """The C controller's sources and its parameters (controller_params.h: SLC_INTS,
    SLC_FLOATS, SLC_WEIGHTS for slc_create) in out_dir, each written atomically."""
    ints, floats, w = pack(exp)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = ("/* Parameters of one exported controller (learning.export_c.write_sources):\n"
              f" * {KINDS[ints[1]]}, {SPACES[ints[2]]} action space, history {ints[3]} x "
              f"{ints[4]} ms. */\n#include <stdint.h>\n"
              + _c_array("int32_t", "SLC_INTS", ints, 16)
              + _c_array("float", "SLC_FLOATS", floats, 8)
              + _c_array("float", "SLC_WEIGHTS", w, 8))
    files = {f"{NAME}.c": (SRC / f"{NAME}.c").read_text(),
             f"{NAME}.h": (SRC / f"{NAME}.h").read_text(), "controller_params.h": params}
    for name, text in files.items():
        tmp = out / (name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, out / name)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="write an exported controller (.npz of "
                                "learning.export) as C sources and time its step")
    p.add_argument("export", type=Path, help="the .npz of learning.export.save")
    p.add_argument("--out", type=Path, default=None, help="write the C sources here")
    p.add_argument("--steps", type=int, default=20000, help="steps to time")
    a = p.parse_args(argv)
    exp = load_export(a.export)
    if a.out is not None:
        print(f"wrote {write_sources(exp, a.out)}")
    ns = CController(exp).bench_ns(a.steps)
    print(f"C step ({' '.join(DEFAULT_FLAGS)}): median {np.median(ns) / 1e3:.2f} us, "
          f"p99 {np.percentile(ns, 99) / 1e3:.2f} us per action over {a.steps} steps")


if __name__ == "__main__":
    main()


__all__ = ["CController", "build", "pack", "write_sources"]
