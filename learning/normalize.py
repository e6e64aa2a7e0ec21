"""Per-feature affine normalization of network inputs and outputs.

Notation: x (..., d) raw values, z (..., d) normalized, z = (x - mean) / std.
A Normalizer is fit on the training split only (never on test rollouts) over all
leading axes of its samples. Networks see normalized inputs and learn normalized
outputs, so losses of different action spaces are comparable (the paper's Fig. 3).

A feature whose training std is below `abs_floor + rel_floor * |mean|` carries no
information; its std is set to 1 (not to the floor), so a value seen only at test time
is shifted by the mean but never amplified by 1 / floor. The floors (1e-4, 1e-3) sit
below every informative feature of the datasets (the smallest: 0.0025 m, feet of the
jump in place) and above the second-order components of a unit quaternion: the state's
w and z of the yaw-free orientation vary by 5.5e-5 and 3.5e-5 (jump). With the former
floors (1e-6, 1e-6) those were scaled by 1/std, so a roll and pitch of 0.05 rad, which
a policy can drift into in closed loop, reached the network as 10-20 std.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Normalizer:
    """mean, std: (d,) float32 (pytree; stacks and vmaps like any other)."""

    mean: jnp.ndarray
    std: jnp.ndarray

    @classmethod
    def fit(cls, x, abs_floor: float = 1e-4, rel_floor: float = 1e-3) -> Normalizer:
        """x: (..., d) training samples -> Normalizer of width d (statistics in float64)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim < 1 or x.size == 0:
            raise ValueError(f"Normalizer.fit needs a non-empty (..., d) array, got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("Normalizer.fit: non-finite values in the samples")
        flat = x.reshape(-1, x.shape[-1])
        mean, std = flat.mean(0), flat.std(0)
        std = np.where(std > abs_floor + rel_floor * np.abs(mean), std, 1.0)
        return cls(jnp.asarray(mean, jnp.float32), jnp.asarray(std, jnp.float32))

    def floor_within(self, groups, fraction: float) -> Normalizer:
        """A copy where, inside each group of features (index sequences, e.g. the three
        components of one vector quantity), no std is below fraction x the group's
        largest: such a feature is amplified at most 1 / fraction times more than the
        group's widest. fraction 0: unchanged."""
        if not 0 <= fraction <= 1:
            raise ValueError(f"floor_within: fraction must be in [0, 1], got {fraction}")
        std = np.asarray(self.std, np.float64).copy()
        for g in groups:
            g = np.asarray(g, int)
            if g.size == 0 or g.min() < 0 or g.max() >= std.shape[-1]:
                raise ValueError(f"floor_within: group {g.tolist()} outside 0..{std.shape[-1] - 1}")
            std[g] = np.maximum(std[g], fraction * std[g].max())
        return Normalizer(self.mean, jnp.asarray(std, jnp.float32))

    @classmethod
    def identity(cls, d: int) -> Normalizer:
        return cls(jnp.zeros(d, jnp.float32), jnp.ones(d, jnp.float32))

    @property
    def dim(self) -> int:
        return self.mean.shape[-1]

    def apply(self, x):
        """(..., d) raw -> (..., d) normalized."""
        return (x - self.mean) / self.std

    def invert(self, z):
        """(..., d) normalized -> (..., d) raw."""
        return z * self.std + self.mean

    def to_json(self) -> dict:
        return {"mean": np.asarray(self.mean).tolist(), "std": np.asarray(self.std).tolist()}

    @classmethod
    def from_json(cls, d: dict) -> Normalizer:
        try:
            mean, std = np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not a Normalizer JSON record: {e}") from e
        if mean.shape != std.shape or mean.ndim != 1 or not (std > 0).all():
            raise ValueError(f"bad Normalizer record: mean {mean.shape}, std {std.shape}")
        return cls(jnp.asarray(mean), jnp.asarray(std))
