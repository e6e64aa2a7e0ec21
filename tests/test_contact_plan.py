"""Gait library and contact plans."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from centroidal.contact_plan import contact_plan, knot_times, predict_base
from centroidal.gaits import GAITS, KNOT_DT, get_gait

FEET = jnp.array([[0.19, 0.15, 0.016], [0.19, -0.15, 0.016], [-0.19, 0.15, 0.016],
                  [-0.19, -0.15, 0.016]])


def _plan(gait, t0, cmd=(0.5, 0.0, 0.0), v=(0.5, 0.0)):
    return contact_plan(gait, t0, jnp.zeros(2), 0.0, jnp.asarray(v), FEET, jnp.asarray(cmd))


def test_library_and_errors():
    assert {"trot", "jump", "bound", "air_bound", "gallop", "walk", "pace", "stand"} <= set(GAITS)
    for g in GAITS.values():
        g.validate()
    assert get_gait("trot").n_knots == 10 and get_gait("trot").n_kinematic_knots == 5
    with pytest.raises(ValueError, match="unknown gait 'canter'"):
        get_gait("canter")
    with pytest.raises(ValueError, match="horizon"):
        get_gait("trot", horizon=-1.0)
    with pytest.raises(ValueError, match="stance"):
        get_gait("bound", stance=1.5)


@pytest.mark.parametrize("name", ["trot", "jump", "bound", "walk", "stand"])
def test_flags_follow_phase_rule_and_grid(name):
    g = get_gait(name)
    plan = jax.jit(lambda t0: _plan(g, t0))(0.123)
    t = np.asarray(plan.t)
    assert t.shape == (g.n_knots + 1,)
    assert t[0] == pytest.approx(0.123, abs=1e-6) and t[1] == pytest.approx(0.15, abs=1e-6)
    np.testing.assert_allclose(np.diff(t)[1:], KNOT_DT, atol=1e-6)
    phi = np.mod(t[:, None] + np.asarray(g.offsets) * g.period, g.period)
    standing = t[:, None] <= g.first_liftoff() + 1e-6
    np.testing.assert_array_equal(np.asarray(plan.contact),
                                  (phi <= g.stance * g.period + 1e-6) | standing)
    np.testing.assert_allclose(plan.phase, np.mod(t, g.period) / g.period, atol=1e-6)


def test_footholds_and_swing():
    g = get_gait("trot")
    plan = _plan(g, 0.0)
    c, feet = np.asarray(plan.contact), np.asarray(plan.feet)
    for i in range(4):  # a foot never moves while in stance
        for k in range(1, len(c)):
            if c[k, i] and c[k - 1, i]:
                np.testing.assert_allclose(feet[k, i], feet[k - 1, i], atol=1e-6)
    np.testing.assert_allclose(feet[c == 1][:, 2], 0.016, atol=1e-7)
    assert feet[c == 0][:, 2].max() <= 0.016 + g.step_height + 1e-6
    # Forward command: new footholds land ahead, by about v T stance / 2 beyond the hip.
    fl_new = feet[-1, 0]
    assert fl_new[0] > 0.19 + 0.5 * 0.5 * 0.5 * 0.6


def test_standing_start_then_the_first_full_push_off():
    # public jump timing (stance 0.4; the library's jump uses 0.6, see its notes): at
    # t = 0 only 0.05 s of stance were left
    g = get_gait("jump", stance=0.4)
    np.testing.assert_allclose(g.first_liftoff(), 0.55, atol=1e-9)
    plan = _plan(g, 0.0, cmd=(0.3, 0.0, 0.0), v=(0.0, 0.0))
    t, c, feet = np.asarray(plan.t), np.asarray(plan.contact), np.asarray(plan.feet)
    assert (c[t <= 0.55 + 1e-6] == 1).all() and (c[(t > 0.56) & (t < 0.85)] == 0).all()
    # standing feet stay where they are, and the first swing starts from there
    down = feet[t <= 0.55 + 1e-6]
    np.testing.assert_allclose(down, np.broadcast_to(FEET, down.shape), atol=1e-6)
    k = np.argmax(t > 0.56)
    assert np.abs(feet[k, :, :2] - FEET[:, :2]).max() < 0.05
    b = get_gait("bound")
    np.testing.assert_allclose(b.first_liftoff(), [0.45, 0.45, 0.3, 0.3], atol=1e-9)
    trot = get_gait("trot")  # no standing start: the first lift-off is the phase rule's
    np.testing.assert_allclose(trot.first_liftoff(), [0.3, 0.05, 0.05, 0.3], atol=1e-9)


def test_apex_height_at_mid_swing():
    g = get_gait("bound")
    t_mid = (g.stance + 0.5 * (1 - g.stance) + 2) * g.period  # FL mid-swing (offset 0)
    plan = _plan(g, t_mid - 1e-4)
    assert float(plan.feet[0, 0, 2]) == pytest.approx(0.016 + g.step_height, abs=1e-4)


def test_base_prediction_turns_exactly():
    xy, yaw = predict_base(jnp.zeros(2), 0.0, jnp.array([1.0, 0.0, jnp.pi]), jnp.array(1.0))
    np.testing.assert_allclose(xy, [0.0, 2 / np.pi], atol=1e-6)  # half circle of radius 1/pi
    assert float(yaw) == pytest.approx(np.pi)


def test_batched_equals_looped():
    g = get_gait("trot")
    t0s = jnp.array([0.0, 0.07, 0.31])
    batched = jax.vmap(lambda t0: _plan(g, t0))(t0s)
    for i, t0 in enumerate(t0s):
        one = _plan(g, t0)
        np.testing.assert_allclose(batched.feet[i], one.feet, atol=1e-6)
        np.testing.assert_array_equal(batched.contact[i], one.contact)
    assert knot_times(jnp.float32(0.1), 3).shape == (4,)


def test_clock_drift_off_the_grid_keeps_a_full_first_interval():
    for t0 in [0.3 - 3e-7, 0.3, 0.3 + 3e-7, 9.95 - 5e-5]:
        t = np.asarray(knot_times(jnp.float32(t0), 3))
        assert abs(t[1] - t0 - KNOT_DT) < 1e-4, (t0, t)
    t = np.asarray(knot_times(jnp.float32(0.349), 2))
    assert t[1] == pytest.approx(0.35, abs=1e-6)
