"""Sensor noise: configured statistics, seeding, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_solo import sensors as S


def test_noise_statistics_match_config():
    cfg = S.NoiseConfig()
    clean = jnp.zeros(S.N_MEAS)
    n_ep, n_t = 2000, 200

    def episode(key):
        st = S.init_sensors(cfg, key)

        def body(st, _):
            y, st = S.corrupt(cfg, st, clean)
            return st, y

        return jax.lax.scan(body, st, None, length=n_t)[1]

    y = np.asarray(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(0), n_ep)))
    bias = y.mean(1)  # (n_ep, 30): per-episode mean ~ bias (+ white / sqrt(n_t))
    white = (y - bias[:, None]).std(axis=(0, 1)) * np.sqrt(n_t / (n_t - 1))
    np.testing.assert_allclose(white, cfg.white_std(), rtol=0.03)
    bias_std = np.sqrt(np.maximum(bias.var(0) - np.asarray(cfg.white_std()) ** 2 / n_t, 0))
    expect_bias = np.asarray(cfg.bias_std())
    nz = expect_bias > 0
    np.testing.assert_allclose(bias_std[nz], expect_bias[nz], rtol=0.08)
    assert np.abs(bias[:, ~nz]).max() < 5 * np.asarray(cfg.white_std())[~nz].max() / np.sqrt(n_t)
    np.testing.assert_allclose(y.mean(axis=(0, 1)), 0, atol=4 * expect_bias.max() / np.sqrt(n_ep))


def test_noise_is_seeded_and_disable_gives_clean():
    cfg = S.NoiseConfig()
    clean = jnp.arange(S.N_MEAS, dtype=jnp.float32)
    a, _ = S.corrupt(cfg, S.init_sensors(cfg, jax.random.PRNGKey(1)), clean)
    b, _ = S.corrupt(cfg, S.init_sensors(cfg, jax.random.PRNGKey(1)), clean)
    c, _ = S.corrupt(cfg, S.init_sensors(cfg, jax.random.PRNGKey(2)), clean)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    off = S.NoiseConfig(enabled=False)
    d, _ = S.corrupt(off, S.init_sensors(off, jax.random.PRNGKey(1)), clean)
    np.testing.assert_array_equal(d, clean)


def test_negative_noise_rejected():
    with pytest.raises(ValueError, match="acc_std"):
        S.NoiseConfig(acc_std=-1.0).validate()


def test_measurement_at_rest(env):
    """Standing still: the accelerometer reads +g along base z, the gyro zero."""
    import jax.numpy as jnp

    from mjx_solo.rollout import pd_hold, rollout

    s = env.reset(jax.random.PRNGKey(0), q=jnp.asarray(env.q0))
    s, _, failed = jax.jit(lambda s: rollout(env, s, pd_hold(env), 1500))(s)
    m = np.asarray(env.clean_measurement(s))
    np.testing.assert_allclose(m[0:3], [0, 0, 9.81], atol=0.05)
    np.testing.assert_allclose(m[3:6], 0, atol=1e-3)
    np.testing.assert_allclose(m[6:18], np.asarray(s.data.qpos[7:]))
    noisy, s2 = env.measure(s)
    assert noisy.shape == (30,) and not np.allclose(noisy, m)
    assert not bool(failed)
