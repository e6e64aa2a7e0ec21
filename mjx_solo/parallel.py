"""Spread a batched function over all local devices along its leading (batch) axis.

Works for any number of devices: GPUs, or CPU devices (set
`jax.config.update("jax_num_cpu_devices", N)` before JAX starts, or
XLA_FLAGS=--xla_force_host_platform_device_count=N). Each device runs the same
per-shard program on its slice of the batch (jax.shard_map), so results equal the
single-device ones and the work scales with the device count.
"""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    devices = jax.local_devices() if devices is None else devices
    return Mesh(np.asarray(devices), (AXIS,))


def check_divisible(batch: int, mesh: Mesh) -> None:
    n = mesh.devices.size
    if batch % n:
        raise ValueError(
            f"batch {batch} is not divisible by the {n} devices; use a multiple of {n}"
        )


def shard_batch(tree, mesh: Mesh):
    """Place a batched pytree with its leading axis split over the mesh."""
    sharding = NamedSharding(mesh, P(AXIS))
    return jax.device_put(tree, sharding)


def sharded(fn: Callable, mesh: Mesh | None = None) -> Callable:
    """jit(shard_map(fn)): fn maps batched pytrees to batched pytrees (leading axis)."""
    mesh = batch_mesh() if mesh is None else mesh
    if mesh.devices.size == 1:
        return jax.jit(fn)
    mapped = jax.shard_map(fn, mesh=mesh, in_specs=P(AXIS), out_specs=P(AXIS),
                           check_vma=False)
    # Fixed output sharding: otherwise zero-size leaves (e.g. mjx.Data.act) come back
    # replicated, and feeding outputs back in (a carried state) would recompile.
    return jax.jit(mapped, out_shardings=NamedSharding(mesh, P(AXIS)))
