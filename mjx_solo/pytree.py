"""A frozen dataclass registered as a JAX pytree (fields are leaves), with .replace.

Used instead of flax.struct so that mjx_solo depends on jax and mujoco only.
"""

from __future__ import annotations

import dataclasses

import jax


def dataclass(cls):
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])
    cls.replace = lambda self, **kw: dataclasses.replace(self, **kw)
    return cls
