"""Full float32 matrix products for the physics and the expert's optimal control.

On NVIDIA GPUs since Ampere (A100, H100, H200), XLA computes a float32 dot product
of DEFAULT precision on the tensor cores in TensorFloat32: the operands are rounded
to a 10-bit mantissa (relative error about 5e-4). That is fine for a neural network
and wrong for a Riccati sweep, a Gauss-Jordan inverse, a null-space projection or a
contact solver: the centroidal ADMM stops at a dynamics residual of 1e-3, the
perturbation sampler promises A_c [dq; dv] = 0 to 1e-6. A CPU computes in full
float32 whatever the setting, so without this module the numbers measured on the CPU
would not be those a GPU computes. `python -m experiments.bench_centroidal
--precisions highest default` compares the two: on an H200 (2026-12-20) jump replans
took the same iterations either way (24.5-24.6 on average) and TF32 was 8% (batch 4096)
to 21% (16384) faster. Full float32 stays the default for its guarantees; what TF32
does to the sampler's null space and to the physics on a GPU is not measured.

`full_precision` runs a function with jax's default matmul precision set to
"highest" while it is traced: every dot product it builds, in our code and inside
MJX, then asks for true float32 (precision is fixed in the traced program, so it
holds under an outer jit, vmap, scan and differentiation). The physics (SoloEnv),
the expert (centroidal ADMM, iLQR, whole-body control, kinematics) and the
perturbation sampler are wrapped; the policy and estimator networks are not (their
training and inference keep the device's default). The environment variable
SENSORLOCO_MATMUL_PRECISION (highest, high or default) changes the setting for a run.
"""

from __future__ import annotations

import contextlib
import functools
import os

import jax

CHOICES = ("highest", "high", "default")  # float32; bf16_3x / TF32; the device's default
_ENV = "SENSORLOCO_MATMUL_PRECISION"


def _checked(value: str) -> str:
    if value not in CHOICES:
        raise ValueError(f"matmul precision must be one of {CHOICES}, got {value!r} "
                         f"(from {_ENV} or precision.use)")
    return value


PRECISION = _checked(os.environ.get(_ENV, "highest"))


@contextlib.contextmanager
def use(value: str):
    """Within the block every dot product traced (wrapped functions and any other)
    asks for `value`: for a benchmark comparing precisions in one run. It sets jax's
    own default too, which is part of jit's cache key, so a function compiled at one
    precision is not reused at another."""
    global PRECISION
    old, PRECISION = PRECISION, _checked(value)
    try:
        with jax.default_matmul_precision(value):
            yield
    finally:
        PRECISION = old


def full_precision(fn):
    """fn, traced and run with jax.default_matmul_precision(PRECISION)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision(PRECISION):
            return fn(*args, **kwargs)

    return wrapped
