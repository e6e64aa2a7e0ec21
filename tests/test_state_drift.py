"""experiments.state_drift: the state read from the logs is the env's state vector, and
the drift scores compare the window before each fall with the successes' last one."""

import jax
import numpy as np

from experiments import state_drift as D


def test_state_from_log_is_the_state_vector(env):
    s = env.reset(jax.random.PRNGKey(3))
    q, v = np.asarray(s.data.qpos), np.asarray(s.data.qvel)
    v = v + np.linspace(-0.5, 0.5, 18)  # a moving base: the frame change matters
    s = s.replace(data=s.data.replace(qvel=v))
    x, yaw = D.state_from_log(q[None, None], v[None, None])
    ref = np.asarray(env.state_vector(s))[:35]
    np.testing.assert_allclose(x[0, 0], ref, atol=1e-5)
    assert x.shape == (1, 1, len(D.NAMES)) and yaw.shape == (1, 1)


def test_drift_rows_score_the_window_before_each_fall():
    t = np.tile(np.arange(1, 101) * 0.01, (3, 1))  # 1 s at 10 ms
    z = np.zeros((3, 100, len(D.NAMES)))
    z[0, 60:80, 5] = 4.0  # episode 0 falls at 0.8 s, vx off in the 0.2 s before
    z[1, :, 5] = 1.0  # a success, vx at 1 std all along
    z[2, 90:, 5] = 2.0  # another success, 2 std over its last 0.1 s
    fall = np.array([0.8, np.nan, np.nan])
    rows = {r["component"]: r for r in D.drift_rows(z, t, fall, np.array([False, True, True]),
                                                    window_s=0.2)}
    assert rows["vx"]["z_fall"] == 4.0
    assert rows["vx"]["z_success"] == 1.0  # (20 x 1 + 10 x 0 + 10 x 2) / 40
    assert rows["vx"]["ratio"] == 4.0 and rows["height"]["z_fall"] == 0.0


def test_blind_components_read_as_the_training_mean():
    import jax.numpy as jnp

    from learning import networks
    from learning.normalize import Normalizer

    net, d_in, d_out = networks.make_network("policy", "pd", 1, policy_hidden=(8,))
    v = networks.init_variables(net, d_in, jax.random.PRNGKey(0))
    mean = jnp.linspace(0.0, 1.0, d_in)
    pol = networks.Predictor(net, v, Normalizer(mean, jnp.full(d_in, 0.5)),
                             Normalizer.identity(d_out))
    b = D.blind(pol, ["vy", "wx"])
    x = np.asarray(mean) + 0.3
    moved = x.copy()
    moved[[6, 8]] += 100.0  # vy, wx: state indices 6 and 8
    np.testing.assert_allclose(b(jnp.asarray(moved)), b(jnp.asarray(x)), atol=1e-5)
    assert np.abs(np.asarray(pol(jnp.asarray(moved)) - pol(jnp.asarray(x)))).max() > 1e-3


def test_error_rows_compare_the_falls_with_the_successes_at_the_same_times():
    """error_rows: a component whose error grows before each fall scores high there, and
    the successful episodes are read over the same spans since their start."""
    import numpy as np

    n, t, dt = 4, 1000, 1e-3
    err = np.full((n, t, len(D.NAMES)), 0.5)
    err[0, 300:400, 3] = 4.0  # episode 0 falls at 0.4 s, component qy off before it
    err[1:, 300:400, 5] = 2.0  # the successful ones: vx off at the same time
    err[1:, 900:, :] = 9.0  # later, outside the fall's span: not counted
    fall = np.array([0.4, np.nan, np.nan, np.nan])
    success = np.array([False, True, True, True])
    rows = {r["component"]: r for r in D.error_rows(err, fall, success, 0.1, dt)}
    assert rows["qy"]["err_fall"] == 4.0 and rows["qy"]["err_success"] == 0.5
    assert rows["qy"]["ratio"] == 8.0
    assert rows["vx"]["err_fall"] == 0.5 and rows["vx"]["err_success"] == 2.0
    assert rows["height"]["err_fall"] == rows["height"]["err_success"] == 0.5
