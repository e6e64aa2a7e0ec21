"""Centroidal dynamics (eq. 1b-d) and the exact friction-cone projection (eq. 1e)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from centroidal.dynamics import cone_violation, project_cone, residual, step


def test_residual_zero_on_integrated_trajectory_and_linear_in_x():
    rng = np.random.default_rng(0)
    n = 8
    f = jnp.asarray(rng.normal(size=(n, 4, 3)) + [0, 0, 3.0])
    contact = jnp.asarray(rng.integers(0, 2, size=(n + 1, 4)).astype(np.float32))
    feet = jnp.asarray(rng.normal(size=(n + 1, 4, 3)) * 0.2)
    dt = jnp.full(n, 0.05).at[0].set(0.02)
    x = [jnp.asarray(rng.normal(size=9))]
    for k in range(n):
        x.append(step(x[-1], f[k], contact[k], feet[k], dt[k]))
    x = jnp.stack(x)
    np.testing.assert_allclose(residual(x, f, contact, feet, dt), 0, atol=1e-6)
    # Swing feet (flag 0) exert nothing: changing their forces changes nothing.
    f2 = f + (1 - contact[:-1, :, None]) * 100.0
    np.testing.assert_allclose(residual(x, f2, contact, feet, dt), 0, atol=1e-6)
    # Free fall: with no contact the CoM accelerates at g and h is constant.
    x1 = step(x[0], f[0], jnp.zeros(4), feet[0], 0.1)
    np.testing.assert_allclose(x1[3:6] - x[0, 3:6], [0, 0, -0.981], atol=1e-6)
    np.testing.assert_allclose(x1[6:9], x[0, 6:9], atol=1e-7)


@pytest.mark.parametrize("mu", [0.5, 0.8, 1.0])
def test_cone_projection_is_exact(mu):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(200, 3)) * 3.0
    proj = np.asarray(project_cone(jnp.asarray(pts), mu))
    assert np.asarray(cone_violation(jnp.asarray(proj), mu)).max() < 1e-6
    np.testing.assert_allclose(project_cone(jnp.asarray(proj), mu), proj, atol=1e-6)  # idempotent
    for p, q in zip(pts[:25], proj[:25]):  # optimal: matches a general constrained solver
        cons = {"type": "ineq", "fun": lambda y: mu * y[2] - np.linalg.norm(y[:2])}
        ref = minimize(lambda y: np.sum((y - p) ** 2), x0=np.array([0, 0, 1.0]),
                       constraints=[cons], method="SLSQP", options={"ftol": 1e-12}).x
        assert np.sum((q - p) ** 2) <= np.sum((ref - p) ** 2) + 1e-5
    inside = np.array([[0.1, 0.1, 1.0]])
    np.testing.assert_allclose(project_cone(jnp.asarray(inside), mu), inside, rtol=1e-7)
    np.testing.assert_allclose(project_cone(jnp.array([[0.0, 0.0, -1.0]]), mu), 0, atol=1e-7)
    assert jax.jit(project_cone, static_argnums=1)(jnp.ones((2, 4, 3)), mu).shape == (2, 4, 3)
