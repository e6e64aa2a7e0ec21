"""Closed-loop rollouts of SoloEnv under lax.scan (one robot; vmap for a batch)."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from mjx_solo.env import EnvState, SoloEnv, pd_torque

Policy = Callable[[EnvState], jax.Array]  # state -> (12,) torques


def rollout(env: SoloEnv, state: EnvState, policy: Policy, n_steps: int,
            record: Callable[[EnvState], object] | None = None):
    """Run n_steps at 1 kHz. Returns (final state, stacked record(s) per step or None,
    failed: () bool, True if the failure set was entered at any step)."""

    def body(carry, _):
        s, failed = carry
        s = env.step(s, policy(s))
        failed = failed | env.failure(s)
        return (s, failed), (record(s) if record is not None else None)

    (state, failed), trace = jax.lax.scan(body, (state, jnp.zeros((), bool)), None,
                                          length=n_steps)
    return state, trace, failed


def pd_hold(env: SoloEnv, kp: float = 5.0, kd: float = 0.2, q_des=None) -> Policy:
    """Joint PD towards q_des (default the nominal pose q0)."""
    target = jnp.asarray(env.q0[7:] if q_des is None else q_des)

    def policy(s: EnvState) -> jax.Array:
        return pd_torque(target, 0.0, s.data.qpos[7:], s.data.qvel[6:], kp, kd)

    return policy
