"""Action spaces (eq. 3-5), targets from the schema, and the Normalizer."""

import numpy as np
import pytest

from learning import actions, schema
from learning.actions import PDGains
from learning.normalize import Normalizer


def _rand(rng, *shape, scale=1.0):
    return (scale * rng.standard_normal(shape)).astype(np.float32)


def test_pd_target_inverts_pd_torque():
    rng = np.random.default_rng(0)
    q, v = _rand(rng, 500, 12), _rand(rng, 500, 12, scale=5.0)
    tau = _rand(rng, 500, 12, scale=1.5)
    for gains in (PDGains(), PDGains(kp=3.0, kd=0.05)):
        target = actions.pd_target(tau, q, v, gains)
        assert target.dtype == np.float32
        back = actions.pd_torque(target, q, v, gains)
        np.testing.assert_allclose(back, tau, rtol=1e-5, atol=1e-5 * np.abs(tau).max())
        # and the other way round
        tgt2 = actions.pd_target(actions.pd_torque(q + 0.1, q, v, gains), q, v, gains)
        np.testing.assert_allclose(tgt2, q + 0.1, rtol=1e-5, atol=1e-5)


def test_pd_formulas_and_defaults():
    g = PDGains()
    assert (g.kp, g.kd) == (2.0, 0.1)
    tau = actions.pd_torque(np.float32(1.0), np.float32(0.25), np.float32(2.0), g)
    assert tau == pytest.approx(2.0 * 0.75 - 0.1 * 2.0)
    assert actions.pd_target(np.float32(0.3), np.float32(0.5), np.float32(1.0), g) \
        == pytest.approx(0.5 + (0.3 + 0.1) / 2.0)
    with pytest.raises(ValueError, match="kp > 0"):
        actions.pd_target(0.0, 0.0, 0.0, PDGains(kp=0.0))


def test_structured_and_action_to_torque():
    rng = np.random.default_rng(1)
    tau_ff, q_des, v_des = _rand(rng, 7, 12), _rand(rng, 7, 12), _rand(rng, 7, 12)
    q, v = _rand(rng, 7, 12), _rand(rng, 7, 12)
    kp, kd = 3.0, 0.05
    expect = tau_ff + kp * (q_des - q) + kd * (v_des - v)
    np.testing.assert_allclose(actions.structured_torque(tau_ff, q_des, v_des, q, v, kp, kd),
                               expect, rtol=1e-6)
    a = np.concatenate([tau_ff, q_des, v_des], -1)
    got = actions.action_to_torque("structured", a, q, v, torque_limit=1e9,
                                   tracking_gains=PDGains(kp, kd))
    np.testing.assert_allclose(got, expect, rtol=1e-6)
    lim = 0.5
    got = actions.action_to_torque("structured", a, q, v, torque_limit=lim,
                                   tracking_gains=PDGains(kp, kd))
    np.testing.assert_allclose(got, np.clip(expect, -lim, lim), rtol=1e-6)
    t = actions.action_to_torque("pd", q_des, q, v, torque_limit=1e9)
    np.testing.assert_allclose(t, 2.0 * (q_des - q) - 0.1 * v, rtol=1e-5, atol=1e-6)
    t = actions.action_to_torque("torque", 10 * tau_ff, q, v)  # default limit 2.7
    np.testing.assert_allclose(t, np.clip(10 * tau_ff, -2.7, 2.7))
    assert float(np.abs(t).max()) == pytest.approx(2.7)
    # one robot
    assert actions.action_to_torque("pd", q_des[0], q[0], v[0]).shape == (12,)


def test_bad_inputs():
    z12 = np.zeros(12, np.float32)
    with pytest.raises(ValueError, match=r"unknown action space 'velocity'.*torque"):
        actions.action_to_torque("velocity", z12, z12, z12)
    with pytest.raises(ValueError, match="unknown action space"):
        actions.action_dim("PD")
    with pytest.raises(ValueError, match=r"\(\.\.\., 36\)"):
        actions.action_to_torque("structured", z12, z12, z12, tracking_gains=PDGains())
    with pytest.raises(ValueError, match="tracking_gains"):
        actions.action_to_torque("structured", np.zeros(36), z12, z12)
    with pytest.raises(ValueError, match="q_joints"):
        actions.action_to_torque("pd", z12, np.zeros(19), z12)


def test_targets_follow_schema():
    rng = np.random.default_rng(2)
    k, t = 3, 5
    arrays = {f: _rand(rng, k, t, *schema.STEP_FIELDS[f]) for f in schema.STEP_FIELDS}
    assert actions.targets(arrays, "torque").shape == (k, t, 12)
    np.testing.assert_array_equal(actions.targets(arrays, "pd"), arrays["pd_target"])
    s = actions.targets(arrays, "structured")
    assert s.shape == (k, t, 36)
    np.testing.assert_array_equal(s[..., 12:24], arrays["q_des"])
    np.testing.assert_array_equal(s[..., 24:], arrays["v_des"])
    with pytest.raises(ValueError, match="unknown action space"):
        actions.targets(arrays, "joint")
    bad = dict(arrays, tau=arrays["tau"][..., :6])
    with pytest.raises(ValueError, match="'tau'"):
        actions.targets(bad, "torque")
    with pytest.raises(ValueError, match="pd_target"):
        actions.targets({"tau": arrays["tau"]}, "pd")


def test_normalizer_round_trip_and_floor():
    rng = np.random.default_rng(3)
    scale = np.array([1e-3, 1, 10, 100, 1, 1], np.float32)
    x = _rand(rng, 40, 25, 6) * scale + 5.0 * scale  # offsets well inside float32 range
    x[..., 5] = 0.25  # constant feature
    n = Normalizer.fit(x)
    z = np.asarray(n.apply(x))
    np.testing.assert_allclose(z[..., :5].reshape(-1, 5).mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(z[..., :5].reshape(-1, 5).std(0), 1, rtol=1e-4)
    assert float(n.std[5]) == 1.0  # no information: unit scale, never 1 / floor
    np.testing.assert_allclose(n.invert(n.apply(x)), x, rtol=1e-6, atol=1e-6)
    m = Normalizer.from_json(n.to_json())
    np.testing.assert_array_equal(m.mean, n.mean)
    np.testing.assert_array_equal(m.std, n.std)
    with pytest.raises(ValueError, match="non-finite"):
        Normalizer.fit(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="Normalizer"):
        Normalizer.from_json({"mean": [0.0]})


def test_normalizer_floor_within_groups():
    n = Normalizer(np.zeros(6, np.float32), np.array([0.1, 0.002, 0.09, 3.0, 0.05, 0.5],
                                                     np.float32))
    f = n.floor_within([(0, 1, 2), (3, 4)], 0.25)
    # (0, 1, 2): the largest 0.1 gives a floor of 0.025; (3, 4): 0.75; feature 5 alone
    np.testing.assert_allclose(f.std, [0.1, 0.025, 0.09, 3.0, 0.75, 0.5], rtol=1e-6)
    np.testing.assert_array_equal(f.mean, n.mean)
    np.testing.assert_array_equal(n.floor_within([(0, 1, 2)], 0.0).std, n.std)
    for groups, frac in (([(0, 6)], 0.5), ([(0, 1)], 1.5), ([(0, 1)], -0.1)):
        with pytest.raises(ValueError, match="floor_within"):
            n.floor_within(groups, frac)
