"""XLA's two CPU runtimes, chosen per process before JAX starts its CPU backend.

jaxlib 0.9 (this project's CPU pin) runs a CPU program by default through the "thunk"
runtime (one call per operation, independent operations on several cores); the flag
--xla_cpu_use_thunk_runtime=false selects the older "legacy" runtime (the whole
program compiled into one function, no per-operation overhead), deprecated by XLA but
supported in that version (later ones may reject the flag: select() refuses there).
Measured on the 2-core CPU (experiments/bench_centroidal.py --cpu-runtime, bench_sim,
bench_train, bench_mpc): the legacy runtime is faster for the latency-bound programs of
one robot (a centroidal ADMM replan of the jump 5.1 -> 3.5 ms, trot 2.5 -> 1.9 ms, MJX
batch 1 4.0k -> 5.3k steps/s, a training epoch 0.57 -> 0.49 s) and not for every batched
one (batch-16 NMPC replans 93 -> 64 per s), so it is a choice per process, not a default.
"""

from __future__ import annotations

import os

RUNTIMES = ("thunk", "legacy")
LEGACY_FLAG = "--xla_cpu_use_thunk_runtime=false"
# the jaxlib releases whose XLA still accepts LEGACY_FLAG (checked: 0.9.2)
SUPPORTED = ("0.9.",)


def current() -> str:
    """The runtime the CPU backend of this process uses or will use (from XLA_FLAGS)."""
    return "legacy" if LEGACY_FLAG in os.environ.get("XLA_FLAGS", "").split() else "thunk"


def select(runtime: str) -> None:
    """Use `runtime` ("thunk" or "legacy") for this process's CPU backend; must run before
    JAX's first computation (it sets XLA_FLAGS, read when the backend starts)."""
    if runtime not in RUNTIMES:
        raise ValueError(f"unknown CPU runtime {runtime!r}; one of {RUNTIMES}")
    if runtime == current():
        return
    import jaxlib
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError("the CPU runtime must be chosen before JAX's first computation "
                           "(call cpu_runtime.select first, or set XLA_FLAGS)")
    if runtime == "legacy" and not jaxlib.__version__.startswith(SUPPORTED):
        raise ValueError(f"jaxlib {jaxlib.__version__} may not accept {LEGACY_FLAG} (checked "
                         f"with {SUPPORTED}); use the thunk runtime")
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if f != LEGACY_FLAG]
    os.environ["XLA_FLAGS"] = " ".join(flags + ([LEGACY_FLAG] if runtime == "legacy" else []))


__all__ = ["LEGACY_FLAG", "RUNTIMES", "current", "select"]
