"""Shared test set-up: two CPU devices (to test sharding) and session-scoped
environments so compiled functions are shared across tests."""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # quiet XLA cache-loader logs
# the C controller's library (learning.export_c) is built into the build folder
os.environ.setdefault("SENSORLOCO_CACHE", os.path.join(os.path.dirname(__file__), "..",
                                                       "build", "cache"))

import jax

jax.config.update("jax_num_cpu_devices", 2)
# No persistent compilation cache on CPU: with jaxlib 0.9 reloading a large cached
# executable (an expert rollout) overflows a worker thread's stack in LLVM's ORC linker
# (about 2000 recursive frames under CpuAotLoader::LoadAotCompilationResult) and the
# process dies with SIGSEGV. Measured here; in one pytest process compiled functions
# are shared in memory through the session/module fixtures instead.
jax.config.update("jax_enable_compilation_cache", False)

import pytest  # noqa: E402

from mjx_solo.env import SoloEnv  # noqa: E402


@pytest.fixture(scope="session")
def env():
    return SoloEnv()
