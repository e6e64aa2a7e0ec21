"""Shared test set-up: two CPU devices (to test sharding), a persistent compile cache
inside the build folder, and session-scoped environments so compiled functions are
shared across tests."""

import os
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # quiet XLA cache-loader logs

import jax

_ROOT = Path(__file__).resolve().parents[1]
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("JAX_COMPILATION_CACHE_DIR", str(_ROOT / "build" / "jax_cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

import pytest  # noqa: E402

from mjx_solo.env import SoloEnv  # noqa: E402


@pytest.fixture(scope="session")
def env():
    return SoloEnv()
