"""Gauss-Newton iLQR: exact on a linear-quadratic problem, monotone on a manifold one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from centroidal import ilqr
from centroidal import kinematics as K

DT, T = 0.05, 12


def _lq_problem():
    goal = jnp.array([1.0, -0.5, 0.0, 0.0])
    wx, wu = jnp.array([1.0, 1.0, 0.1, 0.1]), 0.01

    def f(x, u, k, p):
        return jnp.concatenate([x[:2] + DT * x[2:], x[2:] + DT * u])

    return ilqr.ILQRProblem(
        dynamics=f,
        residual=lambda x, u, k, p: jnp.concatenate([jnp.sqrt(wx) * (x - goal), jnp.sqrt(wu) * u]),
        terminal_residual=lambda x, p: 10.0 * (x - goal),
        integrate=lambda x, dx: x + dx, difference=lambda x, y: y - x)


def test_linear_quadratic_is_solved_exactly_in_one_step():
    with jax.enable_x64(True):
        prob = _lq_problem()
        x0, u0 = jnp.zeros(4), jnp.zeros((T, 2))
        sol = ilqr.solve(prob, ilqr.ILQRConfig(mu_init=1e-12, mu_min=1e-12), None, x0, u0)
        # reference: the same problem as one linear least-squares problem in u
        cost = jax.jit(lambda u: ilqr.total_cost(prob, None, ilqr.rollout(prob, None, x0, u), u))
        flat = lambda v: cost(v.reshape(T, 2))  # noqa: E731
        g = jax.grad(flat)(jnp.zeros(2 * T))
        Hm = jax.hessian(flat)(jnp.zeros(2 * T))
        u_ref = -jnp.linalg.solve(Hm, g).reshape(T, 2)
        np.testing.assert_allclose(sol.u, u_ref, atol=1e-8)
        assert abs(float(sol.costs[1]) - float(cost(u_ref))) < 1e-10
        assert int(sol.iters) <= 2 and bool(sol.converged)


def _attitude_problem():
    """Rigid body: x = (quaternion, angular velocity), u = angular acceleration."""
    def f(x, u, k, p):
        q, w = x[:4], x[4:]
        q1 = K.quat_mul(q, K.quat_exp(w * DT))
        return jnp.concatenate([q1 / jnp.linalg.norm(q1), w + DT * u])

    def err(x):
        return K.quat_log(x[:4])  # to the identity

    def integrate(x, dx):
        q = K.quat_mul(x[:4], K.quat_exp(dx[:3]))
        return jnp.concatenate([q, x[4:] + dx[3:]])

    def difference(x, y):
        conj = x[:4] * jnp.array([1.0, -1.0, -1.0, -1.0])
        return jnp.concatenate([K.quat_log(K.quat_mul(conj, y[:4])), y[4:] - x[4:]])

    return ilqr.ILQRProblem(
        dynamics=f,
        residual=lambda x, u, k, p: jnp.concatenate([err(x), 0.3 * x[4:], 0.05 * u]),
        terminal_residual=lambda x, p: 10.0 * jnp.concatenate([err(x), x[4:]]),
        integrate=integrate, difference=difference)


def _start(rng):
    axis = rng.normal(size=3)
    w = 2.5 * axis / np.linalg.norm(axis)
    return jnp.concatenate([K.quat_exp(jnp.asarray(w)), jnp.zeros(3)])


@pytest.fixture(scope="module")
def attitude():
    prob = _attitude_problem()
    cfg = ilqr.ILQRConfig(max_iters=30, tol=1e-6)
    return prob, cfg, jax.jit(lambda x0: ilqr.solve(prob, cfg, None, x0, jnp.zeros((T, 3))))


def test_cost_never_increases_and_reaches_the_goal(attitude):
    prob, cfg, solve = attitude
    sol = solve(_start(np.random.default_rng(0)))
    c = np.asarray(sol.costs[: int(sol.iters) + 1])
    assert np.all(np.diff(c) <= 0.0), c
    assert bool(sol.converged)
    long = jax.jit(lambda x0: ilqr.solve(prob, ilqr.ILQRConfig(max_iters=200, tol=1e-12), None,
                                         x0, jnp.zeros((T, 3))))(sol.x[0])
    assert float(sol.cost) <= float(long.cost) * (1 + 1e-4)  # at the optimum
    final = sol.x[-1]
    assert float(jnp.linalg.norm(K.quat_log(final[:4]))) < 0.05 * 2.5  # rad, 5% of the start
    # the states are the rollout of the controls (dynamically consistent)
    x = ilqr.rollout(prob, None, sol.x[0], sol.u)
    np.testing.assert_allclose(x, sol.x, atol=1e-5)


# The two comparisons below of differently compiled programs (vmapped against one by
# one, compacted against plain vmap) run in float64. In float32 their round-off differs
# enough to move the stopping test (relative decrease 1e-6) by one iteration and the
# controls by 2.5e-4 relative, depending on XLA's CPU optimisation level (levels 1 and 2:
# 20 against 21 iterations; 0 and 3: equal): what is compared is the batching, not the
# compiler's luck.


def test_batched_equals_looped_and_no_recompile(attitude):
    prob, cfg, solve = attitude
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        x0 = jnp.stack([_start(rng) for _ in range(3)])
        vsolve = jax.jit(jax.vmap(lambda x: ilqr.solve(prob, cfg, None, x,
                                                        jnp.zeros((T, 3)))))
        out = vsolve(x0)
        assert out.u.dtype == jnp.float64
        for i in range(3):
            one = solve(x0[i])
            assert int(one.iters) == int(out.iters[i])
            np.testing.assert_allclose(out.u[i], one.u, atol=1e-4)
        vsolve(x0 + 0.0)
        assert vsolve._cache_size() == 1


def test_straggler_compaction_gives_the_plain_vmap_solutions(attitude):
    """A batch of 64 rotations of 0.3-3.2 rad with random spins (4 to 21 iterations):
    lockstep for 5, then chunks of 7, against plain vmap (the whole batch to its
    slowest) and one by one."""
    from centroidal import batching

    prob, cfg, solve = attitude
    rng = np.random.default_rng(2)
    n = batching.COMPACT_MIN_BATCH

    def start(i):
        axis = rng.normal(size=3)
        w = (0.3 + 2.9 * i / n) * axis / np.linalg.norm(axis)
        return jnp.concatenate([K.quat_exp(jnp.asarray(w)), jnp.asarray(rng.normal(size=3) * 3.0)])

    with jax.enable_x64(True):
        _compaction_equals_plain_vmap(prob, solve, n, jnp.stack([start(i) for i in range(n)]))


def _compaction_equals_plain_vmap(prob, solve, n, x0):
    assert x0.dtype == jnp.float64

    def vsolve(c):
        return jax.jit(jax.vmap(lambda x: ilqr.solve(prob, c, None, x, jnp.zeros((T, 3)))))(x0)

    plain = vsolve(ilqr.ILQRConfig(max_iters=30, tol=1e-6, lockstep_iters=30))
    out = vsolve(ilqr.ILQRConfig(max_iters=30, tol=1e-6, lockstep_iters=5, straggler_chunk=0.1))
    it = np.asarray(out.iters)
    assert (it > 5).sum() > 2 * 7, it  # several chunk rounds
    np.testing.assert_array_equal(it, plain.iters)
    np.testing.assert_allclose(out.u, plain.u, atol=1e-5)
    np.testing.assert_allclose(out.costs, plain.costs, rtol=1e-5)
    i = int(np.argmax(it))
    one = solve(x0[i])
    assert int(one.iters) == it[i]
    np.testing.assert_allclose(one.u, out.u[i], atol=1e-4)


def test_unified_terminal_residual_gives_the_same_solution():
    """terminal_residual=None: residual(x_T, 0, T) is the terminal residual."""
    with jax.enable_x64(True):
        prob = _lq_problem()

        def residual(x, u, k, p):
            run = prob.residual(x, u, k, p)
            term = jnp.concatenate([prob.terminal_residual(x, p), jnp.zeros(2)])
            return jnp.where(k == T, term, run)

        unified = ilqr.ILQRProblem(dynamics=prob.dynamics, residual=residual,
                                   terminal_residual=None, integrate=prob.integrate,
                                   difference=prob.difference)
        cfg = ilqr.ILQRConfig(mu_init=1e-12, mu_min=1e-12)
        a = ilqr.solve(prob, cfg, None, jnp.zeros(4), jnp.zeros((T, 2)))
        b = ilqr.solve(unified, cfg, None, jnp.zeros(4), jnp.zeros((T, 2)))
        np.testing.assert_allclose(b.u, a.u, atol=1e-10)
        np.testing.assert_allclose(b.cost, a.cost, rtol=1e-12)
