"""Compute time per action (section 4.2: ~0.5 ms for the policy, ~35 ms per NMPC replan).

Both are measured the same way on one robot: the step is jitted and compiled first, then
called n times with block_until_ready; the calls are cut into 5 consecutive blocks and
the smallest block median is reported in microseconds (the shared 2-core machine has
slow periods of seconds that would otherwise move a median by up to 2x; measured). The
learned controller's step is Controller.act_core (network forward passes and, for
"estimator" / "end_to_end", the history update; inputs are the robot-side arrays, not
the simulator state). The expert's is Expert.replan (contact plan, ADMM, iLQR) from a
warm MPC state. By default both run on the CPU device.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from learning.controllers import Controller
from learning.networks import MEAS_DIM, STATE_DIM

BLOCKS = 5  # blocks of a timing series (block_median_us)


def _cpu():
    return jax.devices("cpu")[0]


def block_median_us(times_s, blocks: int = BLOCKS) -> float:
    """µs of a timing series: the series is cut into `blocks` consecutive blocks and the
    smallest block median is reported (a slow period of a shared machine inflates the
    blocks it falls in, not the estimate; one block: the plain median)."""
    t = np.asarray(times_s, np.float64)
    k = max(1, min(int(blocks), t.size))
    return float(min(np.median(b) for b in np.array_split(t, k)) * 1e6)


def median_us(fn, args, n: int, blocks: int = BLOCKS) -> float:
    """Wall time of fn(*args) in µs over n calls (after one warm-up call): the smallest
    median of `blocks` consecutive blocks of calls (block_median_us)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    jax.block_until_ready(fn(*args))
    times = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times[i] = time.perf_counter() - t
    return block_median_us(times, blocks)


def controller_us(ctrl: Controller, n: int = 1000, device=None) -> float:
    """Median µs of one jitted controller step (act_core) of one robot."""
    device = _cpu() if device is None else device
    with jax.default_device(device):
        carry = ctrl.init(None, jnp.float32(0.0))  # (no env state needed)
        args = (ctrl, carry, jnp.zeros(STATE_DIM), jnp.ones(MEAS_DIM), jnp.float32(0.3),
                jnp.zeros(12), jnp.zeros(12))
        args = jax.device_put(args, device)
        fn = jax.jit(lambda c, *a: c.act_core(*a))
        return median_us(fn, args, n)


def numpy_controller_us(pol, n: int = 2000) -> float:
    """Median µs of one NumpyController.step (learning.export: the deployable form,
    numpy on one thread) on a fixed measurement."""
    meas = np.linspace(-1.0, 1.0, MEAS_DIM).astype(np.float32)
    pol.reset()
    return median_us(lambda: pol.step(meas, 0.3), (), n)


def c_controller_us(exp, n: int = 20000) -> float:
    """Median µs of one step of the C controller (learning.export_c) of an export, timed
    inside C on a fixed measurement (no Python in the measured interval; block_median_us)."""
    from learning.export_c import CController

    return block_median_us(CController(exp).bench_ns(n) * 1e-9)


def expert_replan_us(expert, command, n: int = 20, device=None) -> float:
    """Median µs of jit(expert.replan) on one robot at q0, warm-started from one replan."""
    device = _cpu() if device is None else device
    with jax.default_device(device):
        s = jax.jit(expert.env.reset)(jax.random.PRNGKey(0))
        cmd = jnp.asarray(command, jnp.float32)
        fn = jax.jit(expert.replan)
        mpc, _ = fn(expert.blank(s, cmd), s, cmd)  # the cold first replan
        return median_us(fn, (mpc, s, cmd), n)


__all__ = ["c_controller_us", "controller_us", "expert_replan_us", "median_us", "block_median_us",
           "numpy_controller_us"]
