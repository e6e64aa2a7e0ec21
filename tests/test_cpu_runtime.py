"""mjx_solo.cpu_runtime: the choice is read from XLA_FLAGS and refused once JAX runs."""

import jax
import pytest

from mjx_solo import cpu_runtime


def test_current_reads_xla_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert cpu_runtime.current() == "thunk"
    monkeypatch.setenv("XLA_FLAGS", f"--foo=1 {cpu_runtime.LEGACY_FLAG}")
    assert cpu_runtime.current() == "legacy"


def test_select_refuses_unknown_and_late_choices(monkeypatch):
    with pytest.raises(ValueError, match="unknown CPU runtime"):
        cpu_runtime.select("fast")
    jax.devices()  # the backend runs now: another runtime can no longer be chosen
    monkeypatch.setenv("XLA_FLAGS", "")
    cpu_runtime.select("thunk")  # the one in use: nothing to do
    with pytest.raises(RuntimeError, match="before JAX's first computation"):
        cpu_runtime.select("legacy")
    assert cpu_runtime.current() == "thunk"
