"""Batched iterative solvers that do not wait for their slowest problem.

Under plain vmap a while_loop runs every problem of the batch until the last one
stops: a batch of ADMM or iLQR solves costs its slowest member's iterations. Here the
batch first iterates in lockstep for a fixed number of iterations; then, while any
problem is still going, a chunk of them is gathered, iterated to the end by itself,
and written back. Each problem gets exactly the iterations it would get alone, so
the solutions are those of plain vmap (bit for bit on a CPU).

A solver state is a pytree with an `iters` (int) and a `converged` (bool) leaf;
`step(operands, state) -> state` is one iteration of one problem. `batched_solver`
wraps a per-problem function into one whose vmap rule (jax.custom_batching) calls a
batch function instead; the functions must take every traced value as an argument
(closures over traced values are not allowed by custom_vmap).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_solo.precision import full_precision

# Smaller batches run in plain lockstep: little to gain, and the second loop is more to
# compile (a closed-loop rollout at batch 2 in CI).
COMPACT_MIN_BATCH = 64


def check_settings(owner: str, lockstep_iters: int, straggler_chunk: float) -> None:
    """Clear error for impossible compaction settings of a solver configuration."""
    if lockstep_iters < 0 or not 0 < straggler_chunk <= 1:
        raise ValueError(f"{owner} needs lockstep_iters >= 0 and straggler_chunk in (0, 1], "
                         f"got {lockstep_iters}, {straggler_chunk}")


def plain(lockstep_iters: int, max_iters: int) -> bool:
    """Compaction off: lockstep_iters 0 or at least max_iters (plain vmap, the batch runs
    to its slowest problem)."""
    return lockstep_iters == 0 or lockstep_iters >= max_iters


def iterate(step: Callable, operands, s, cap):
    """One problem: step until it converges or has used cap iterations."""
    return jax.lax.while_loop(lambda s: (s.iters < cap) & ~s.converged,
                              lambda s: step(operands, s), s)


def compacted(step: Callable, operands, s, max_iters: int, lockstep_iters: int,
              chunk_fraction: float):
    """vmap(iterate(step, ., ., max_iters)) of a batch (leading axis of every leaf of
    operands and s): lockstep_iters together, then chunks of chunk_fraction x batch."""
    n = jax.tree.leaves(s)[0].shape[0]
    run = jax.vmap(lambda o, s, cap: iterate(step, o, s, cap), in_axes=(0, 0, None))
    s = run(operands, s, min(lockstep_iters, max_iters))
    if lockstep_iters >= max_iters:
        return s
    chunk = max(1, min(n, int(np.ceil(chunk_fraction * n))))

    def going(s):
        return ~s.converged & (s.iters < max_iters)

    def finish(s):
        a = going(s)
        # fill past the problems still going with one that has stopped (it runs 0 more)
        idx = jnp.nonzero(a, size=chunk, fill_value=jnp.argmin(a))[0]
        take = lambda t: jax.tree.map(lambda x: x[idx], t)  # noqa: E731
        sub = run(take(operands), take(s), max_iters)
        return jax.tree.map(lambda x, y: x.at[idx].set(y), s, sub)

    return jax.lax.while_loop(lambda s: going(s).any(), finish, s)


def batched_solver(one: Callable[..., Any], batch: Callable[..., Any]) -> Callable[..., Any]:
    """f(*args) = one(*args); under vmap, batch(*args) with every leaf batched (one
    vmapped for batches below COMPACT_MIN_BATCH)."""
    f = jax.custom_batching.custom_vmap(one)

    @f.def_vmap
    @full_precision  # the rule may run after the caller's trace (vmap of a jit)
    def rule(axis_size, in_batched, *args):
        def full(x, batched):
            return x if batched else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))

        args = jax.tree.map(full, args, tuple(in_batched))
        out = jax.vmap(one)(*args) if axis_size < COMPACT_MIN_BATCH else batch(*args)
        return out, jax.tree.map(lambda _: True, out)

    return f
