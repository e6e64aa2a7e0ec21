"""Input checks that give clear errors.

Shapes are checked at trace time (they are static). Values (NaN, inf) are checked
only when the array is concrete, i.e. outside jit; inside jit a non-finite state is
caught by SoloEnv.failure instead, so a failed rollout is flagged, never kept.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def check_array(name: str, x, shape: tuple[int, ...]) -> jax.Array:
    x = jnp.asarray(x)
    if x.shape != shape:
        raise ValueError(
            f"{name} must have shape {shape} for one robot (vmap for a batch), "
            f"got {x.shape}"
        )
    if not isinstance(x, jax.core.Tracer):
        arr = np.asarray(x)
        if not np.isfinite(arr).all():
            bad = np.flatnonzero(~np.isfinite(arr.reshape(-1)))[:5].tolist()
            raise ValueError(f"{name} has non-finite entries at flat indices {bad}")
    return x
