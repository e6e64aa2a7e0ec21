"""The brax Env adapter under brax's own wrappers, and sharding over devices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_solo import parallel
from mjx_solo.brax_env import BraxConfig, SoloBraxEnv
from mjx_solo.rollout import pd_hold, rollout


def test_brax_wrappers_drive_the_env():
    from brax.envs.wrappers import training

    env = training.wrap(SoloBraxEnv(BraxConfig(substeps=5)), episode_length=4, action_repeat=1)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    state = jax.jit(env.reset)(keys)
    assert state.obs.shape == (2, 36)  # 33 measurement channels + the command
    step = jax.jit(env.step)
    for _ in range(5):  # past episode_length: the auto-reset wrapper resets
        state = step(state, jnp.zeros((2, 12)))
    assert np.isfinite(np.asarray(state.reward)).all()
    assert state.info["steps"].shape == (2,)
    assert float(state.pipeline_state.t[0]) < 5 * 5 * 0.001  # was reset at step 4


def test_brax_bad_config():
    with pytest.raises(ValueError, match="action_mode"):
        SoloBraxEnv(BraxConfig(action_mode="velocity"))


@pytest.fixture(scope="module")
def states(env):
    """Four sampled resets (one compiled reset for both sharding tests)."""
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 4))


def test_sharded_equals_single_device(env, states):
    assert jax.local_device_count() == 2, "tests run with two CPU devices (conftest)"
    fn = jax.vmap(lambda s: rollout(env, s, pd_hold(env), 50)[0].data.qpos)
    jfn = jax.jit(fn)
    mesh = parallel.batch_mesh()
    sharded = parallel.sharded(fn, mesh)(parallel.shard_batch(states, mesh))
    assert len(sharded.sharding.device_set) == 2
    # Each device runs the per-shard program on its half. XLA compiles the shard_map
    # program and a batch of 4 differently, so results agree to float32 rounding
    # (amplified by the landing impacts of the sampled resets), not bit for bit:
    # measured 2e-5 against the halves and 1.7e-4 against the batch of 4, in rad / m.
    halves = [np.asarray(jfn(jax.tree.map(lambda x: x[i:i + 2], states))) for i in (0, 2)]
    np.testing.assert_allclose(np.asarray(sharded), np.concatenate(halves), atol=2e-4)
    np.testing.assert_allclose(np.asarray(sharded), np.asarray(jfn(states)), atol=1e-3)
    with pytest.raises(ValueError, match="not divisible"):
        parallel.check_divisible(3, mesh)


def test_sharded_state_carry_does_not_recompile(env, states):
    traces = []

    def step(s):
        traces.append(1)
        return env.step(s, jnp.zeros(12))

    mesh = parallel.batch_mesh()
    fn = parallel.sharded(jax.vmap(step), mesh)
    s = parallel.shard_batch(states, mesh)
    for _ in range(3):
        s = fn(s)
    assert len(traces) == 1
