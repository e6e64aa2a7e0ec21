"""Whole-body kinematics and the kinematic OCP's derivatives against MuJoCo C and finite
differences (in the tangent space), in float64."""

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from centroidal import kinematics as K


@pytest.fixture(scope="module")
def setup(env):
    rng = np.random.default_rng(3)
    q = env.q0.copy()
    q[:3] += [0.1, -0.05, 0.02]
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    q[7:] += rng.normal(size=12) * 0.3
    v = rng.normal(size=18)
    return env, q, v


def _c_data(env, q, v):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, v
    mujoco.mj_forward(m, d)
    return m, d


def test_integrate_matches_mujoco_and_difference_inverts_it(setup):
    env, q, v = setup
    m = env.mj_model
    with jax.enable_x64(True):
        q1 = np.asarray(K.integrate(jnp.asarray(q), jnp.asarray(v), 0.01))
        ref = q.copy()
        mujoco.mj_integratePos(m, ref, v, 0.01)
        np.testing.assert_allclose(q1, ref, atol=1e-12)
        d = K.difference(jnp.asarray(q), jnp.asarray(q1))
        np.testing.assert_allclose(d, 0.01 * v, atol=1e-12)
        np.testing.assert_allclose(K.integrate(jnp.asarray(q), jnp.zeros(18)), q, atol=1e-15)


def test_feet_positions_jacobian_and_jdot_match_mujoco(setup):
    env, q, v = setup
    m, d = _c_data(env, q, v)
    with jax.enable_x64(True):
        kin = K.Kinematics.from_env(env)
        qj, vj = jnp.asarray(q), jnp.asarray(v)
        feet = np.asarray(kin.feet_pos(qj))
        jac = np.asarray(kin.feet_jacobian(qj))
        vel = np.asarray(kin.feet_vel(qj, vj))
        jdv = np.asarray(kin.feet_jdot_v(qj, vj))
    for i, b in enumerate(env.ids.foot_bodies):
        np.testing.assert_allclose(feet[i], d.xpos[b], atol=1e-12)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, jp, jr, b)
        np.testing.assert_allclose(jac[i], jp, atol=1e-10)
        np.testing.assert_allclose(vel[i], jp @ v, atol=1e-10)
        jdp, jdr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacDot(m, d, jdp, jdr, d.xpos[b], b)
        np.testing.assert_allclose(jdv[i], jdp @ v, atol=1e-8)


def test_centroidal_momentum_matches_mujoco(setup):
    env, q, v = setup
    m, d = _c_data(env, q, v)
    mujoco.mj_subtreeVel(m, d)
    base = env.ids.base_body
    with jax.enable_x64(True):
        kin = K.Kinematics.from_env(env)
        c, vc, h = (np.asarray(a) for a in kin.centroidal(jnp.asarray(q), jnp.asarray(v)))
    np.testing.assert_allclose(c, d.subtree_com[base], atol=1e-12)
    np.testing.assert_allclose(vc, d.subtree_linvel[base], atol=1e-10)
    np.testing.assert_allclose(h * env.mass, d.subtree_angmom[base], atol=1e-10)


def test_rigid_body_dynamics_match_mujoco_inverse(setup):
    """M, bias, feet Jacobian and J_dot v of Kinematics.dynamics against mj_fullM and
    mj_inverse (contacts off) at a random state and acceleration, in float64."""
    env, q, v = setup
    m = copy.copy(env.mj_model)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    d = mujoco.MjData(m)
    a = np.random.default_rng(5).normal(size=18)
    d.qpos[:], d.qvel[:], d.qacc[:] = q, v, a
    mujoco.mj_inverse(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    with jax.enable_x64(True):
        kin = K.Kinematics.from_env(env)
        qj, vj = jnp.asarray(q), jnp.asarray(v)
        mass, bias, jac, jdv = (np.asarray(x) for x in kin.dynamics(qj, vj))
        jac_ref, jdv_ref = np.asarray(kin.feet_jacobian(qj)), np.asarray(kin.feet_jdot_v(qj, vj))
    np.testing.assert_allclose(mass, full, atol=1e-12)
    np.testing.assert_allclose(mass @ a + bias, d.qfrc_inverse, atol=1e-11)
    np.testing.assert_allclose(jac, jac_ref, atol=1e-12)
    np.testing.assert_allclose(jdv, jdv_ref, atol=1e-12)


def test_quaternion_maps_round_trip():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for w in [np.zeros(3), 1e-8 * rng.normal(size=3), rng.normal(size=3)]:
            w = w / max(1.0, np.linalg.norm(w) / 3.0)  # angles below pi
            np.testing.assert_allclose(K.quat_log(K.quat_exp(jnp.asarray(w))), w, atol=1e-12)
        g = jax.grad(lambda w: K.quat_exp(w)[1])(jnp.zeros(3))  # smooth at zero
        np.testing.assert_allclose(g, [0.5, 0, 0], atol=1e-12)


def _central(fun, n, eps=1e-6):
    """d fun / d delta at delta = 0 by central differences, every direction in one vmap;
    the derivative axis last."""
    d = eps * jnp.eye(n)
    return jnp.moveaxis((jax.vmap(fun)(d) - jax.vmap(fun)(-d)) / (2 * eps), 0, -1)


def test_feet_jacobian_matches_finite_differences_in_the_tangent_space(setup):
    """Foot positions along q (+) delta, the base orientation perturbed on SO(3) (not its
    quaternion components): central differences equal the analytic foot Jacobian."""
    env, q, _ = setup
    with jax.enable_x64(True):
        kin = K.Kinematics.from_env(env)
        qj = jnp.asarray(q)
        jac = np.asarray(kin.feet_jacobian(qj))  # (4, 3, 18)
        fd = np.asarray(_central(lambda d: kin.feet_pos(K.integrate(qj, d)), 18))
    np.testing.assert_allclose(jac, fd, atol=1e-8)


def test_kinematic_ocp_derivatives_match_finite_differences_in_float64(setup):
    """What iLQR differentiates (eq. 2 with the jump's weights, knee-limit term active):
    its dynamics Jacobians A, B and residual Jacobians Rx, Ru, taken by forward-mode
    autodiff in the tangent space, against central differences of x (+) dx (quaternion
    perturbed on SO(3)) and u + du, at a random state, controls and references."""
    from centroidal import ilqr
    from centroidal import wholebody as W

    env, q, v = setup
    rng = np.random.default_rng(11)
    T = 2
    with jax.enable_x64(True):
        kin = K.Kinematics.from_env(env)
        w = W.default_weights("jump")
        assert w.knee_limit > 0
        prob = W.make_problem(kin, w)
        q1 = q.copy()
        q1[W.KNEES[0]] = 0.2  # a front knee bent the wrong way: the knee term is active
        x0 = jnp.asarray(np.concatenate([q1, v]))
        u = jnp.asarray(rng.normal(size=(T, 18)))
        refs = W.KinematicRefs(
            com=jnp.asarray(rng.normal(size=(T + 1, 3)) * 0.1),
            com_vel=jnp.asarray(rng.normal(size=(T + 1, 3)) * 0.3),
            h=jnp.asarray(rng.normal(size=(T + 1, 3)) * 0.1),
            feet=jnp.asarray(rng.normal(size=(T + 1, 4, 3)) * 0.2),
            q_nom=jnp.broadcast_to(jnp.asarray(env.q0, jnp.float64), (T + 1, 19)),
            dt=jnp.asarray([0.01, 0.05]))
        assert np.asarray(W.knee_violation(x0[:19], w.knee_margin)).max() > 0.1

        @jax.jit
        def check(x0, u, refs):
            x = ilqr.rollout(prob, refs, x0, u)
            zx, zu = jnp.zeros(36), jnp.zeros(18)
            fds = []
            for k in range(T + 1):  # k = T: the terminal knot (zero control)
                xk, uk = x[k], (u[k] if k < T else zu)

                def res(dx, du, xk=xk, uk=uk, k=k):
                    return prob.residual(prob.integrate(xk, dx), uk + du, k, refs)

                fd = dict(r=res(zx, zu), Rx=_central(lambda d: res(d, zu), 36))
                if k < T:  # the dynamics of interval k (none after the terminal knot)
                    def dyn(dx, du, xk=xk, uk=uk, k=k):
                        return prob.difference(
                            x[k + 1], prob.dynamics(prob.integrate(xk, dx), uk + du, k, refs))

                    fd |= dict(Ru=_central(lambda d: res(zx, d), 18),
                               A=_central(lambda d: dyn(d, zu), 36),
                               B=_central(lambda d: dyn(zx, d), 18))
                fds.append(fd)
            return ilqr._linearise(prob, refs, x, u), fds

        (A, B, r, Rx, Ru, rT, RT), fds = check(x0, u, refs)

    def close(got, fd):
        fd = np.asarray(fd)
        np.testing.assert_allclose(np.asarray(got), fd, atol=1e-6 * max(1.0, np.abs(fd).max()))

    for k in range(T):
        fd = fds[k]
        np.testing.assert_allclose(np.asarray(r[k]), np.asarray(fd["r"]), rtol=1e-12)
        for got, name in [(A[k], "A"), (B[k], "B"), (Rx[k], "Rx"), (Ru[k], "Ru")]:
            close(got, fd[name])
    np.testing.assert_allclose(np.asarray(rT), np.asarray(fds[T]["r"]), rtol=1e-12)
    close(RT, fds[T]["Rx"])
