"""experiments.phase_only: phase-bin tables of recorded actions and their controller."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import phase_only as PO
from learning import actions


def _recs(t, fn):
    return dict(t=t, torque=fn(t, 12), structured=fn(t, 36), pd=fn(t, 12))


def test_tables_are_phase_bin_means_and_report_their_l1():
    period, dt = 0.01, 0.001  # 10 bins
    t = (np.arange(40) * dt)[None].repeat(2, 0).astype(np.float32)  # float32 clock
    t0 = np.zeros(2)
    bump = np.array([[1.0], [-1.0]])  # two episodes around the same phase profile

    def fn(t, d):
        return (np.sin(2 * np.pi * t / period)[..., None] + bump[:, None]) * np.ones(d)

    tabs, l1 = PO.tables(_recs(t, fn), t0, period, dt, skip=0.0, keep=[True, True])
    want = np.sin(2 * np.pi * np.arange(10) * dt / period)
    for s in PO.SPACES:
        np.testing.assert_allclose(tabs[s][:, 0], want, atol=1e-5)
        assert tabs[s].shape == (10, actions.action_dim(s))
    a = fn(t, 1)[..., 0]
    assert l1["torque"] == pytest.approx(np.mean(1.0 / a.std()), rel=1e-5)  # |a - mean| = 1
    # a dropped episode and the skipped start are left out of the means
    tabs, _ = PO.tables(_recs(t, fn), t0, period, dt, skip=0.02, keep=[True, False])
    np.testing.assert_allclose(tabs["pd"][:, 0], want + 1.0, atol=1e-5)


def test_tables_interpolate_a_few_empty_bins_and_refuse_many():
    period, dt = 0.1, 0.001  # 100 bins
    t = np.delete(np.arange(100) * dt, [50, 51])[None]  # two bins without a sample

    def fn(t, d):
        return (t / period)[..., None] * np.ones(d)

    tabs, _ = PO.tables(_recs(t, fn), [0.0], period, dt, skip=0.0, keep=[True])
    np.testing.assert_allclose(tabs["torque"][48:54, 0], np.arange(48, 54) / 100, atol=1e-5)
    with pytest.raises(SystemExit, match="phase bins have no sample"):
        PO.tables(_recs(t[:, :50], fn), [0.0], period, dt, skip=0.0, keep=[True])


def test_the_pd_table_applies_eq_4_with_the_true_joints(env):
    s = env.reset(jax.random.PRNGKey(0))
    tab = jnp.tile(s.data.qpos[7:] + 0.1, (4, 1))  # the target 0.1 rad above the pose
    ctrl = PO.PhaseTable(env, 0.4, "pd", tab, jnp.array([2.0, 0.1, 3.0, 0.05]))
    tau, _ = ctrl.act((), s, None, jnp.float32(0.3))
    np.testing.assert_allclose(tau, actions.pd_torque(tab[1], s.data.qpos[7:], s.data.qvel[6:]),
                               atol=1e-6)
    ctrl = PO.PhaseTable(env, 0.4, "torque", tab, jnp.zeros(4))
    assert float(jnp.abs(ctrl.act((), s, None, jnp.float32(0.99))[0]).max()) <= env.torque_limit
