"""Sensor noise: configured statistics, seeding, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_solo import sensors as S


def test_noise_statistics_match_config():
    cfg = S.NoiseConfig()
    clean = jnp.zeros(S.N_RAW)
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
    clean = jnp.arange(S.N_RAW, dtype=jnp.float32)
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
    assert noisy.shape == (33,) and not np.allclose(noisy[:30], m)
    np.testing.assert_allclose(noisy[30:33], [0, 0, 1], atol=0.01)  # the up vector
    assert not bool(failed)


def _rotation_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_attitude_filter_tracks_a_rotation_from_gyro_and_accelerometer():
    """A base rolling at 1 rad/s about x with the accelerometer reading the weight: the
    up channels follow R^T e_z (the first reading already gives the tilt), and through a
    second of free fall (acc 0) the gyro alone carries them."""
    cfg = S.NoiseConfig(enabled=False)
    st = S.init_sensors(cfg, jax.random.PRNGKey(0))
    rate, dt, roll0 = 1.0, 1e-3, 0.3
    step = jax.jit(lambda st, clean, t: S.measure(cfg, st, clean, t))
    errs = []
    for i in range(2000):
        t = i * dt
        up_true = _rotation_x(roll0 + rate * t).T @ np.array([0.0, 0.0, 1.0])
        acc = S.GRAVITY * up_true if i < 1000 else np.zeros(3)  # then free fall
        clean = np.concatenate([acc, [rate, 0.0, 0.0], np.zeros(24)]).astype(np.float32)
        m, st = step(st, jnp.asarray(clean), t)
        errs.append(np.linalg.norm(np.asarray(m[30:33]) - up_true))
    errs = np.array(errs)
    assert errs[0] < 1e-5  # the first reading's direction
    assert errs[:1000].max() < 2e-3 and errs[1000:].max() < 3e-3


def test_attitude_filter_corrects_a_wrong_start_and_can_be_off():
    """From a wrong up vector the correction converges with time constant tau; with
    attitude_tau 0 the up channels read zeros."""
    cfg = S.NoiseConfig(enabled=False)
    st = S.init_sensors(cfg, jax.random.PRNGKey(0)).replace(
        up=jnp.array([0.0, np.sin(0.2), np.cos(0.2)]), weight=jnp.asarray(1e4))
    clean = jnp.concatenate([jnp.array([0.0, 0.0, S.GRAVITY]), jnp.zeros(27)])
    step = jax.jit(lambda st, t: S.measure(cfg, st, clean, t))
    tilt = []
    for i in range(1001):
        m, st = step(st, i * 1e-3)
        tilt.append(np.arcsin(float(m[31])))
    # first-order decay: after one tau (500 samples) about e^-1 of the 0.2 rad is left
    assert 0.2 * np.exp(-1) * 0.9 < tilt[500] < 0.2 * np.exp(-1) * 1.1
    assert tilt[1000] < 0.2 * np.exp(-2) * 1.1
    off = S.NoiseConfig(attitude_tau=0.0)
    m, _ = S.measure(off, S.init_sensors(off, jax.random.PRNGKey(0)), clean, 0.0)
    np.testing.assert_array_equal(np.asarray(m[30:33]), 0.0)
    with pytest.raises(ValueError, match="attitude_gate"):
        S.NoiseConfig(attitude_gate=0.0).validate()
