"""Networks of Fig. 1: layer widths, BatchNorm, eval-mode apply, measurement history."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from learning import networks as N
from learning.normalize import Normalizer


def _widths(params):
    """[(kernel shape)] of the dense layers of an MLP params dict, in order."""
    names = sorted((k for k in params if k.startswith("dense_")), key=lambda s: int(s[6:]))
    return [params[k]["kernel"].shape for k in names] + [params["out"]["kernel"].shape]


def test_paper_sizes():
    net, d_in, d_out = N.make_network("policy", "pd")
    assert (d_in, d_out) == (44, 12)
    v = N.init_variables(net, d_in, jax.random.key(0))
    assert _widths(v["params"]) == [(44, 256), (256, 256), (256, 256), (256, 12)]
    assert sorted(v["batch_stats"]) == ["bn_0", "bn_1", "bn_2"]
    assert v["params"]["bn_1"]["scale"].shape == (256,)
    assert N.num_params(net, d_in) == (44 * 256 + 2 * 256 * 256 + 256 * 12 + 12
                                       + 3 * 2 * 256)

    net, d_in, d_out = N.make_network("estimator", n_hist=10)
    assert (d_in, d_out) == (331, 43)
    v = N.init_variables(net, d_in, jax.random.key(0))
    assert _widths(v["params"]) == [(331, 256), (256, 256), (256, 43)]
    assert sorted(v["batch_stats"]) == ["bn_0", "bn_1"]

    net, d_in, d_out = N.make_network("end_to_end", "structured", n_hist=10)
    assert (d_in, d_out) == (331, 36)
    v = N.init_variables(net, d_in, jax.random.key(0))
    assert _widths(v["params"]["estimator"]) == [(331, 256), (256, 256), (256, 43)]
    assert _widths(v["params"]["policy"]) == [(44, 256), (256, 256), (256, 256), (256, 36)]
    e2e = N.num_params(net, d_in)
    sep = N.num_params(*N.make_network("estimator")[:2]) + \
        N.num_params(*N.make_network("policy", "structured")[:2])
    assert e2e == sep  # same layers as estimator + policy


def test_end_to_end_uses_phase_in_latent():
    net = N.EndToEnd((8,), (8,), 3, latent_dim=5)
    v = N.init_variables(net, 7, jax.random.key(1))
    assert v["params"]["policy"]["dense_0"]["kernel"].shape == (6, 8)  # latent 5 + phase
    x = jax.random.normal(jax.random.key(2), (4, 7))
    est = N.MLP((8,), 5)
    pol = N.MLP((8,), 3)
    lat = est.apply({"params": v["params"]["estimator"],
                     "batch_stats": v["batch_stats"]["estimator"]}, x)
    y = pol.apply({"params": v["params"]["policy"], "batch_stats": v["batch_stats"]["policy"]},
                  jnp.concatenate([lat, x[:, -1:]], -1))
    np.testing.assert_allclose(net.apply(v, x), y, rtol=1e-6)


def test_circle_phase_is_continuous_across_the_wrap():
    x = np.array([[5.0, 0.999], [5.0, 0.0], [5.0, 0.25]], np.float32)
    np.testing.assert_array_equal(N.phase_features(x, "linear"), x)
    f = N.phase_features(x, "circle")
    assert f.shape == (3, 3) and (f[:, 0] == 5.0).all()
    np.testing.assert_allclose(f[2, 1:], [1.0, 0.0], atol=1e-6)
    assert np.abs(f[0] - f[1]).max() < 0.01  # 0.999 and 0 are neighbours on the circle
    np.testing.assert_allclose(np.asarray(N.phase_features(jnp.asarray(x), "circle")), f,
                               atol=1e-6)
    for name, d_in in (("policy", 45), ("estimator", 332), ("end_to_end", 332)):
        net, d, _ = N.make_network(name, n_hist=10, phase_encoding="circle")
        assert d == d_in
    net, d_in, _ = N.make_network("end_to_end", n_hist=1, policy_hidden=(8,),
                                  estimator_hidden=(8,), phase_encoding="circle")
    v = N.init_variables(net, d_in, jax.random.key(0))
    assert v["params"]["policy"]["dense_0"]["kernel"].shape == (43 + 2, 8)  # latent + 2
    # the Predictor maps the raw [input, phase] itself
    p = N.Predictor(net, v, Normalizer.identity(d_in), Normalizer.identity(12),
                    phase_encoding="circle")
    raw = np.ones((2, N.MEAS_DIM + 1), np.float32)
    np.testing.assert_allclose(p(raw), net.apply(v, N.phase_features(raw, "circle")),
                               rtol=1e-6)
    with pytest.raises(ValueError, match="phase encoding"):
        N.make_network("policy", phase_encoding="fourier")


def test_batchnorm_train_and_eval():
    net = N.MLP((16, 16), 2)
    v = N.init_variables(net, 3, jax.random.key(0))
    x = 5.0 + 3.0 * jax.random.normal(jax.random.key(1), (64, 3))
    y_train, upd = net.apply(v, x, train=True, mutable=["batch_stats"])
    # train mode normalizes with batch statistics: BatchNorm after the first Dense
    # removes any constant shift of the input
    y_shift, _ = net.apply(v, x + 7.0, train=True, mutable=["batch_stats"])
    np.testing.assert_allclose(y_shift, y_train, rtol=1e-4, atol=1e-4)
    mean0 = upd["batch_stats"]["bn_0"]["mean"]
    assert not np.allclose(mean0, 0)  # running statistics were updated
    y_eval = net.apply(v, x, train=False)
    assert not np.allclose(y_eval, y_train)
    # eval mode is per sample: one row alone gives the same output as inside a batch
    np.testing.assert_allclose(net.apply(v, x[3]), y_eval[3], rtol=1e-5, atol=1e-6)


def test_predictor_one_robot_jit():
    net, d_in, d_out = N.make_network("policy", "pd", policy_hidden=(8, 8, 8))
    v = N.init_variables(net, d_in, jax.random.key(0))
    rng = np.random.default_rng(0)
    in_n = Normalizer.fit(rng.standard_normal((100, d_in)) * 3 + 1)
    out_n = Normalizer.fit(rng.standard_normal((100, d_out)) * 0.1 + 0.5)
    p = N.Predictor(net, v, in_n, out_n)
    x = jnp.asarray(rng.standard_normal((5, d_in)), jnp.float32)
    f = jax.jit(N.apply)
    y1 = f(p, x[0])
    assert y1.shape == (12,)
    np.testing.assert_allclose(y1, f(p, x)[0], rtol=1e-5, atol=1e-6)
    z = net.apply(v, (x[0] - in_n.mean) / in_n.std)
    np.testing.assert_allclose(y1, z * out_n.std + out_n.mean, rtol=1e-5, atol=1e-6)


def test_measurement_history():
    k, t, h = 3, 6, 4
    meas = np.arange(k * t * 30, dtype=np.float32).reshape(k, t, 30)
    out = N.measurement_history(meas, h)
    assert out.shape == (k, t, h * 30)
    blocks = out.reshape(k, t, h, 30)
    for r in range(k):
        for s in range(t):
            for j in range(h):
                np.testing.assert_array_equal(blocks[r, s, j], meas[r, max(s - (h - 1 - j), 0)])
    np.testing.assert_array_equal(blocks[..., -1, :], meas)  # current step last
    np.testing.assert_array_equal(N.measurement_history(jnp.asarray(meas), h), out)
    assert N.measurement_history(meas, 1).shape == (k, t, 30)
    # closed-loop helpers give the same rows
    hist = N.init_history(jnp.asarray(meas[1, 0]), h)
    np.testing.assert_array_equal(hist, out[1, 0])
    for s in range(1, t):
        hist = N.push_history(hist, jnp.asarray(meas[1, s]))
        np.testing.assert_array_equal(hist, out[1, s])


def test_pooled_measurement_history():
    k, t, h, q = 2, 13, 3, 4
    rng = np.random.default_rng(0)
    meas = rng.normal(0, 1, (k, t, 30)).astype(np.float32)
    out = N.measurement_history(meas, h, q)
    assert out.shape == (k, t, h * 30)
    blocks = out.reshape(k, t, h, 30)
    for r in range(k):
        for s in range(t):
            for j in range(h):
                steps = [max(i, 0) for i in range(s - q * (h - j) + 1, s - q * (h - 1 - j) + 1)]
                np.testing.assert_allclose(blocks[r, s, j], meas[r, steps].mean(0), atol=1e-6)
    np.testing.assert_allclose(N.measurement_history(jnp.asarray(meas), h, q), out, atol=1e-5)
    # the closed-loop raw buffer's features give the same rows
    hist = N.init_history(jnp.asarray(meas[1, 0]), h, q)
    assert hist.shape == (h * q * 30,)
    np.testing.assert_allclose(N.history_features(hist, h, q), out[1, 0], atol=1e-6)
    for s in range(1, t):
        hist = N.push_history(hist, jnp.asarray(meas[1, s]))
        np.testing.assert_allclose(N.history_features(hist, h, q), out[1, s], atol=1e-6)
    with pytest.raises(ValueError, match="pool must be >= 1"):
        N.measurement_history(meas, h, 0)


def test_bad_names():
    with pytest.raises(ValueError, match=r"unknown network 'critic'.*end_to_end"):
        N.make_network("critic")
    with pytest.raises(ValueError, match="unknown action space"):
        N.make_network("policy", "velocity")
    with pytest.raises(ValueError, match=r"\(K, T, nm\)"):
        N.measurement_history(np.zeros((5, 30)), 3)
