"""Contact-consistent perturbations (eq. 6-7): null space, first order, statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from centroidal import kinematics as K
from learning import perturb as P

TROT_CONTACT = np.array([1.0, 0.0, 0.0, 1.0])  # FL and HR in stance


@pytest.fixture(scope="module")
def setup(env):
    kin = K.Kinematics.from_env(env)
    rng = np.random.default_rng(0)
    q = np.asarray(env.q0, np.float64).copy()
    q[7:] += rng.normal(size=12) * 0.1
    v = rng.normal(size=18) * 0.3
    return kin, q, v


def test_projected_perturbation_is_in_the_contact_null_space_float32(setup):
    kin, q, v = setup
    scales = P.public_scales("trot")
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    qf, vf = jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)
    fn = jax.jit(jax.vmap(lambda k: P.perturb(kin, k, qf, vf, TROT_CONTACT, scales)))
    _, _, d_c = fn(keys)
    A = np.asarray(P.constraint_matrix(kin, qf, vf, TROT_CONTACT))
    res = np.abs(np.asarray(d_c) @ A.T).max()
    assert res < 1e-6, res
    # the swing feet rows are zero, the stance rows are not
    rows = np.abs(A).sum(1).reshape(2, 4, 3).sum((0, 2))
    assert (rows[[1, 2]] == 0).all() and (rows[[0, 3]] > 0).all()
    # and the perturbation is not trivially zero: it keeps most of the joint motion
    assert np.asarray(d_c)[:, 6:18].std() > 0.5 * scales.joints


def test_stance_feet_do_not_move_or_slide_to_first_order(setup):
    kin, q, v = setup
    with jax.enable_x64(True):
        qd, vd = jnp.asarray(q), jnp.asarray(v)
        _, _, d_c = jax.jit(lambda k: P.perturb(kin, k, qd, vd, TROT_CONTACT,
                                                P.PerturbScales(0.05, 0.2, 0.2, 0.2)))(
            jax.random.PRNGKey(2))
        feet = jax.jit(lambda q, v: (kin.feet_pos(q), kin.feet_vel(q, v)))  # not op by op
        feet0, vel0 = feet(qd, vd)
        errs = []
        for eps in (1e-2, 5e-3):
            q1 = K.integrate(qd, eps * d_c[:18])
            v1 = vd + eps * d_c[18:]
            fp, fv = feet(q1, v1)
            dp, dv = np.asarray(fp - feet0), np.asarray(fv - vel0)
            stance = TROT_CONTACT > 0
            errs.append((np.abs(dp[stance]).max(), np.abs(dv[stance]).max(),
                         np.abs(dp[~stance]).max()))
        (p1, w1, s1), (p2, w2, s2) = errs
        # second order: halving eps divides the stance error by ~4, not ~2
        assert p1 / p2 > 3.5 and w1 / w2 > 3.5, (p1 / p2, w1 / w2)
        assert p1 < 1e-2 * s1  # while the swing feet move at first order


def test_statistics_match_the_configured_scales_in_the_null_space(setup):
    kin, q, v = setup
    scales = P.PerturbScales(0.05, 0.2, 0.1, 0.3)
    qf, vf = jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(3), 20000)
    fn = jax.jit(jax.vmap(lambda k, c: P.perturb(kin, k, qf, vf, c, scales)[2], (0, None)))
    # no contact: the perturbation is the sampled Gaussian itself
    d = np.asarray(fn(keys, np.zeros(4)))
    np.testing.assert_allclose(d.std(0), scales.sigma(), rtol=0.03)
    assert (np.abs(d.mean(0)) < 0.03 * scales.sigma()).all()
    # stance: the covariance is P diag(sigma^2) P^T with P the null-space projector
    d = np.asarray(fn(keys, TROT_CONTACT))
    A = np.asarray(P.constraint_matrix(kin, jnp.asarray(q), jnp.asarray(v), TROT_CONTACT))
    proj = np.eye(36) - np.linalg.pinv(A) @ A
    cov = proj @ np.diag(scales.sigma() ** 2) @ proj.T
    emp = np.cov(d.T)
    np.testing.assert_allclose(np.diag(emp), np.diag(cov), rtol=0.05, atol=1e-8)
    assert np.abs(emp - cov).max() < 0.05 * np.diag(cov).max()


def test_bad_inputs_raise(setup):
    kin, q, v = setup
    with pytest.raises(ValueError, match="PerturbScales.joints"):
        P.PerturbScales(0.1, 0.1, -1.0, 0.1).validate()
    with pytest.raises(ValueError, match="scale factor"):
        P.public_scales("trot").scaled(float("nan"))
    bad = q.copy()
    bad[8] = np.nan
    with pytest.raises(ValueError, match="q has non-finite"):
        P.perturb(kin, jax.random.PRNGKey(0), bad, v, TROT_CONTACT, P.public_scales("trot"))
    with pytest.raises(ValueError, match="contact must have shape"):
        P.perturb(kin, jax.random.PRNGKey(0), q, v, np.ones(3), P.public_scales("trot"))
