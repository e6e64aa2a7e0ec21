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


def batched_like(tree, ref):
    """tree with every leaf made batched under vmap wherever a leaf of ref is (the
    values unchanged: select(flag, x, x)). A loop state that starts out batched lets
    vmap batch a while_loop's body in one pass instead of finding its batched leaves
    over several (nested loops multiply those passes)."""
    jnp = jax.numpy
    r = sum(jnp.ravel(x)[:1].astype(jnp.float32).sum() for x in jax.tree.leaves(ref))
    flag = r == r  # a traced boolean, batched wherever ref is; its value is unused
    return jax.tree.map(lambda x: jax.lax.select(jnp.broadcast_to(flag, x.shape), x, x)
                        if x.dtype != jax.dtypes.float0 else x, tree)
