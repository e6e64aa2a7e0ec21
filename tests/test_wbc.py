"""Whole-body control (eq. 3): feedforward against MuJoCo C, plan interpolation."""

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from centroidal import kinematics as K
from centroidal import wbc


@pytest.fixture(scope="module")
def ctl(env):
    kin = K.Kinematics.from_env(env)
    return {m: wbc.WholeBodyController(env.mj_model, kin, 3.0, 0.05, env.torque_limit, m)
            for m in ("plan", "consistent")}


def _c_feedforward(env, q, v, a, f):
    """[ID(q, v, a) - sum J^T f]_actuated by MuJoCo C on a contact-free copy."""
    m = copy.copy(env.mj_model)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.qacc[:] = q, v, a
    mujoco.mj_inverse(m, d)
    gen = d.qfrc_inverse.copy()
    for i, b in enumerate(env.ids.foot_bodies):
        jp = np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, jp, None, b)
        gen -= jp.T @ f[i]
    return gen


def test_feedforward_equals_mujoco_inverse_dynamics_with_the_planned_forces(env, ctl):
    rng = np.random.default_rng(0)
    q = env.q0.copy()
    q[7:] += rng.normal(size=12) * 0.2
    v, a = rng.normal(size=18), rng.normal(size=18) * 3
    f = rng.normal(size=(4, 3)) + [0, 0, 6.0]
    ref = _c_feedforward(env, q, v, a, f)[6:]
    tau = jax.jit(ctl["plan"].feedforward)(*(jnp.asarray(x, jnp.float32) for x in (q, v, a, f)))
    np.testing.assert_allclose(tau, ref, atol=2e-4 * np.abs(ref).max())


def test_static_stance_balances_and_both_modes_agree(env, ctl):
    """Standing at q0 with forces that balance gravity (least-norm solution of the base
    rows): eq. 3 equals MuJoCo's inverse dynamics, the unactuated rows are zero, and the
    contact-consistent accelerations stay zero."""
    q, z = env.q0.copy(), np.zeros(18)
    m = copy.copy(env.mj_model)
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_inverse(m, d)
    jac = np.zeros((12, 18))
    for i, b in enumerate(env.ids.foot_bodies):
        mujoco.mj_jacBody(m, d, jac[3 * i:3 * i + 3], None, b)
    f = np.linalg.lstsq(jac[:, :6].T, d.qfrc_bias[:6], rcond=None)[0].reshape(4, 3)
    assert f[:, 2].sum() == pytest.approx(env.mass * 9.81, rel=1e-3)
    ref = _c_feedforward(env, q, z, z, f)
    np.testing.assert_allclose(ref[:6], 0.0, atol=1e-8)
    args = [jnp.asarray(x, jnp.float32) for x in (q, z, z, f)]
    for mode in ("plan", "consistent"):
        tau = jax.jit(ctl[mode].feedforward)(*args)
        np.testing.assert_allclose(tau, ref[6:], atol=1e-4)


def test_plan_is_read_by_linear_interpolation_between_knots(env):
    rng = np.random.default_rng(1)
    qs = np.stack([env.q0] * 3).astype(np.float32)
    qs[:, 7:] += rng.normal(size=(3, 12)) * 0.1
    qs[1, 3:7] = [np.cos(0.1), np.sin(0.1), 0, 0]
    plan = wbc.Plan(t=jnp.array([0.0, 0.05, 0.1]), q=jnp.asarray(qs),
                    v=jnp.asarray(rng.normal(size=(3, 18)), jnp.float32),
                    a=jnp.asarray(rng.normal(size=(2, 18)), jnp.float32),
                    f=jnp.arange(24.0).reshape(2, 4, 3), contact=jnp.ones((2, 4)))
    q, v, a, f, _ = wbc.plan_at(plan, 0.05)
    np.testing.assert_allclose(q, qs[1], atol=1e-6)
    np.testing.assert_allclose(f, plan.f[1])
    q, v, a, f, _ = wbc.plan_at(plan, 0.025)
    np.testing.assert_allclose(q[7:], 0.5 * (qs[0, 7:] + qs[1, 7:]), atol=1e-6)
    np.testing.assert_allclose(q[3:7], [np.cos(0.05), np.sin(0.05), 0, 0], atol=1e-6)
    np.testing.assert_allclose(v, plan.v[0] + 0.025 * plan.a[0], atol=1e-6)
    np.testing.assert_allclose(f, plan.f[0])


def test_bad_gains_raise(env):
    kin = K.Kinematics.from_env(env)
    with pytest.raises(ValueError, match="kp, kd"):
        wbc.WholeBodyController(env.mj_model, kin, -1.0, 0.1, 2.7)
    with pytest.raises(ValueError, match="acceleration"):
        wbc.WholeBodyController(env.mj_model, kin, 3.0, 0.1, 2.7, "exact")


def test_pd_off_legs_run_on_the_feedforward_and_eq3_still_holds(env, ctl):
    """pd_off: those legs get tau = tau_ff (their PD targets are the measured state),
    the others the full eq. 3; the structured parts reproduce tau through eq. 3."""
    c = ctl["consistent"]
    rng = np.random.default_rng(3)
    q = env.q0.copy()
    q[7:] += rng.normal(size=12) * 0.05
    q_des = q.copy()
    q_des[7:] += rng.normal(size=12) * 0.1
    v, v_des = rng.normal(size=18) * 0.5, rng.normal(size=18) * 0.5
    f = np.zeros((4, 3))
    f[:, 2] = 6.0
    args = [jnp.asarray(x, jnp.float32) for x in (q_des, v_des, np.zeros(18), f, q, v)]
    off = jnp.array([1.0, 0.0, 0.0, 1.0])
    tau, ff, qd, vd = jax.jit(c.torque_parts)(*args, jnp.ones(4), off)
    tau_all, ff_all, _, _ = jax.jit(c.torque_parts)(*args, jnp.ones(4))
    np.testing.assert_allclose(ff, ff_all)
    legs = np.repeat(np.asarray(off), 3) > 0
    np.testing.assert_allclose(tau[legs], np.clip(ff[legs], -c.torque_limit, c.torque_limit))
    np.testing.assert_allclose(tau[~legs], tau_all[~legs])
    assert np.abs(tau[legs] - tau_all[legs]).max() > 0.05  # the PD did act there
    eq3 = np.clip(ff + c.kp * (qd - q[7:]) + c.kd * (vd - v[6:]), -c.torque_limit, c.torque_limit)
    np.testing.assert_allclose(tau, eq3, atol=1e-6)


def test_liftoff_legs_are_the_stance_legs_whose_next_interval_is_swing():
    contact = jnp.array([[1, 1, 1, 1], [1, 0, 1, 0], [0, 0, 1, 1]], jnp.float32)
    plan = wbc.Plan(t=jnp.array([0.0, 0.05, 0.1, 0.15]), q=jnp.zeros((4, 19)),
                    v=jnp.zeros((4, 18)), a=jnp.zeros((3, 18)), f=jnp.zeros((3, 4, 3)),
                    contact=contact)
    np.testing.assert_array_equal(wbc.liftoff_legs(plan, 0.01), [0, 1, 0, 1])
    np.testing.assert_array_equal(wbc.liftoff_legs(plan, 0.07), [1, 0, 0, 0])
    np.testing.assert_array_equal(wbc.liftoff_legs(plan, 0.12), [0, 0, 0, 0])  # last interval
