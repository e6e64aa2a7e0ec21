"""Gauss-Newton iLQR on a manifold state, in JAX (the solver of the kinematic OCP, eq. 2).

Notation: T intervals; states x_0..x_T in their own representation (e.g. q, v with a
quaternion), controls u_0..u_{T-1} (nu,); the tangent space of x has dimension ndx.

    min_u  1/2 sum_k ||r(x_k, u_k, k)||^2 + 1/2 ||r_T(x_T)||^2
    s.t.   x_{k+1} = f(x_k, u_k, k),  x_0 given.

Residuals carry their weights (r = sqrt(W) (y - y_ref)), so the Gauss-Newton Hessian
J^T J is positive semi-definite. Linearisation is in the tangent space: with
retraction integrate(x, dx) and its inverse difference(x, y),
    dx_{k+1} = A_k dx_k + B_k du_k,   A, B = d difference(x_{k+1}, f(x_k (+) dx, u + du)).
Backward pass with Levenberg-Marquardt regularisation mu on Q_uu; forward pass at
several step sizes alpha at once (vmapped, one of them is taken: the lowest cost);
a step is accepted only if it lowers the cost, otherwise mu grows tenfold. Fixed
maximum iterations under lax.while_loop with a convergence flag (relative cost
decrease below tol, or a best step that changes the cost by less than tol), so a
vmapped batch keeps each problem's own count.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp

from centroidal import batching
from mjx_solo import pytree
from mjx_solo.precision import full_precision


@dataclass(frozen=True)
class ILQRConfig:
    max_iters: int = 20
    tol: float = 1e-4  # stop when the relative cost decrease of an accepted step is below
    mu_init: float = 1e-6
    mu_min: float = 1e-9
    mu_max: float = 1e6
    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03)
    # Under vmap (batching.compacted): the batch iterates lockstep_iters together, then
    # the problems still going are finished straggler_chunk of the batch at a time
    # (batching.plain: 0 or >= max_iters, plain vmap).
    lockstep_iters: int = 4
    straggler_chunk: float = 0.25

    def validate(self) -> None:
        if self.max_iters < 1 or not self.alphas or min(self.alphas) <= 0:
            raise ValueError("ILQRConfig needs max_iters >= 1 and positive alphas")
        batching.check_settings("ILQRConfig", self.lockstep_iters, self.straggler_chunk)


@dataclass(frozen=True)
class ILQRProblem:
    """Static description: the functions of one problem (params carries its data)."""

    dynamics: Callable[[Any, Any, Any, Any], Any]  # f(x, u, k, params) -> x_next
    residual: Callable[[Any, Any, Any, Any], Any]  # r(x, u, k, params) -> (nr,)
    terminal_residual: Callable[[Any, Any], Any] | None  # r_T(x, params) -> (nrT,)
    integrate: Callable[[Any, Any], Any]  # x (+) dx
    difference: Callable[[Any, Any], Any]  # dx with x (+) dx = y
    # terminal_residual None: the terminal residual is residual(x_T, 0, T, params), so
    # running and terminal knots share one (vmapped) linearisation and one compile.


@pytree.dataclass
class ILQRSolution:
    x: Any  # (T+1, ...) states
    u: jnp.ndarray  # (T, nu)
    K: jnp.ndarray  # (T, nu, ndx) feedback gains of the last backward pass
    cost: jnp.ndarray  # ()
    costs: jnp.ndarray  # (max_iters + 1,) cost after each iteration (inf if not run)
    iters: jnp.ndarray  # ()
    mu: jnp.ndarray  # () regularisation at exit
    converged: jnp.ndarray  # () bool


def rollout(prob: ILQRProblem, params, x0, u):
    """States (T+1, ...) from x0 under controls u (T, nu)."""
    def step(x, ku):
        k, uk = ku
        x1 = prob.dynamics(x, uk, k, params)
        return x1, x1

    _, xs = jax.lax.scan(step, x0, (jnp.arange(u.shape[0]), u))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), x0, xs)


def _residual_knots(prob: ILQRProblem, x, u):
    """States, controls and knot indices that `residual` is evaluated at: all T+1 knots
    (zero control at the last) when the terminal residual is unified, else the first T."""
    T = u.shape[0]
    if prob.terminal_residual is None:
        return x, jnp.concatenate([u, jnp.zeros_like(u[:1])]), jnp.arange(T + 1)
    return jax.tree.map(lambda a: a[:-1], x), u, jnp.arange(T)


def total_cost(prob: ILQRProblem, params, x, u):
    xs, us, ks = _residual_knots(prob, x, u)
    r = jax.vmap(prob.residual, in_axes=(0, 0, 0, None))(xs, us, ks, params)
    cost = jnp.sum(r**2)
    if prob.terminal_residual is not None:
        cost += jnp.sum(prob.terminal_residual(jax.tree.map(lambda a: a[-1], x), params) ** 2)
    return 0.5 * cost


def _linearise(prob, params, x, u):
    """A (T, ndx, ndx), B (T, ndx, nu), residual Jacobians and values."""
    T = u.shape[0]
    x0 = jax.tree.map(lambda a: a[0], x)
    ndx = prob.difference(x0, x0).shape[0]
    zx, zu = jnp.zeros(ndx, u.dtype), jnp.zeros(u.shape[1], u.dtype)

    def dyn_jac(xk, xk1, uk, k):
        def g(dx, du):
            return prob.difference(xk1, prob.dynamics(prob.integrate(xk, dx), uk + du, k, params))

        return jax.jacfwd(g, argnums=(0, 1))(zx, zu)

    def res_jac(xk, uk, k):
        def res(dx, du):
            return prob.residual(prob.integrate(xk, dx), uk + du, k, params)

        return (res(zx, zu),) + jax.jacfwd(res, argnums=(0, 1))(zx, zu)

    xs, xs1 = jax.tree.map(lambda a: a[:-1], x), jax.tree.map(lambda a: a[1:], x)
    A, B = jax.vmap(dyn_jac)(xs, xs1, u, jnp.arange(T))
    r, Rx, Ru = jax.vmap(res_jac)(*_residual_knots(prob, x, u))
    if prob.terminal_residual is None:  # the last knot is the terminal one
        return A, B, r[:-1], Rx[:-1], Ru[:-1], r[-1], Rx[-1]
    xT = jax.tree.map(lambda a: a[-1], x)

    def resT(dx):
        return prob.terminal_residual(prob.integrate(xT, dx), params)

    return A, B, r, Rx, Ru, resT(zx), jax.jacfwd(resT)(zx)


def _backward(A, B, r, Rx, Ru, rT, RT, mu):
    """Feedforward k (T, nu) and feedback K (T, nu, ndx) gains."""
    Vx, Vxx = RT.T @ rT, RT.T @ RT
    nu = B.shape[-1]

    def step(carry, kin):
        Vx, Vxx = carry
        A_k, B_k, r_k, Rx_k, Ru_k = kin
        Qx = Rx_k.T @ r_k + A_k.T @ Vx
        Qu = Ru_k.T @ r_k + B_k.T @ Vx
        Qxx = Rx_k.T @ Rx_k + A_k.T @ Vxx @ A_k
        Quu = Ru_k.T @ Ru_k + B_k.T @ Vxx @ B_k
        Qux = Ru_k.T @ Rx_k + B_k.T @ Vxx @ A_k
        Quu_reg = Quu + mu * jnp.eye(nu)
        L = jnp.linalg.cholesky(0.5 * (Quu_reg + Quu_reg.T))
        solve = lambda M: jax.scipy.linalg.cho_solve((L, True), M)  # noqa: E731
        k = -solve(Qu)
        K = -solve(Qux)
        Vx = Qx + K.T @ Quu @ k + K.T @ Qu + Qux.T @ k
        Vxx = Qxx + K.T @ Quu @ K + K.T @ Qux + Qux.T @ K
        return (Vx, 0.5 * (Vxx + Vxx.T)), (k, K)

    _, (k, K) = jax.lax.scan(step, (Vx, Vxx), (A, B, r, Rx, Ru), reverse=True)
    return k, K


def _forward(prob, params, x, u, k, K, alpha):
    T = u.shape[0]
    x0 = jax.tree.map(lambda a: a[0], x)

    def step(xn, kin):
        i, xb, ub, kk, KK = kin
        un = ub + alpha * kk + KK @ prob.difference(xb, xn)
        x1 = prob.dynamics(xn, un, i, params)
        return x1, (x1, un)

    xs_bar = jax.tree.map(lambda a: a[:-1], x)
    _, (xs, us) = jax.lax.scan(step, x0, (jnp.arange(T), xs_bar, u, k, K))
    xn = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), x0, xs)
    return xn, us, total_cost(prob, params, xn, us)


@full_precision
def solve(prob: ILQRProblem, cfg: ILQRConfig, params, x0, u_init) -> ILQRSolution:
    """iLQR from controls u_init (T, nu) (a warm start: the previous solution shifted).
    Under vmap each problem gets the iterations it would get alone, and a batch of at
    least batching.COMPACT_MIN_BATCH does not wait for its slowest problem. The
    problem's functions take every traced value through params (they are compiled in
    as constants of the loop)."""
    x = rollout(prob, params, x0, u_init)
    cost = total_cost(prob, params, x, u_init)
    T, nu = u_init.shape
    ndx = prob.difference(x0, x0).shape[0]
    costs = jnp.full(cfg.max_iters + 1, jnp.inf, u_init.dtype).at[0].set(cost)
    s = ILQRSolution(x=x, u=u_init, K=jnp.zeros((T, nu, ndx), u_init.dtype), cost=cost,
                     costs=costs, iters=jnp.array(0), mu=jnp.asarray(cfg.mu_init, u_init.dtype),
                     converged=jnp.array(False))
    if batching.plain(cfg.lockstep_iters, cfg.max_iters):
        return _one(prob, cfg, params, s)
    return _solver(prob, cfg)(params, s)


def _step(prob: ILQRProblem, cfg: ILQRConfig):
    """One iLQR iteration of one problem: step(params, s) -> s."""
    def body(params, s: ILQRSolution) -> ILQRSolution:
        alphas = jnp.asarray(cfg.alphas, s.u.dtype)
        lin = _linearise(prob, params, s.x, s.u)
        k, K = _backward(*lin, s.mu)
        xs, us, cs = jax.vmap(lambda a: _forward(prob, params, s.x, s.u, k, K, a))(alphas)
        cs = jnp.where(jnp.isfinite(cs), cs, jnp.inf)
        best = jnp.argmin(cs)
        c_new = cs[best]
        accept = c_new < s.cost
        x_new = jax.tree.map(lambda a, b: jnp.where(accept, a[best], b), xs, s.x)
        u_new = jnp.where(accept, us[best], s.u)
        cost = jnp.where(accept, c_new, s.cost)
        rel = (s.cost - cost) / jnp.maximum(jnp.abs(s.cost), 1e-12)
        mu = jnp.clip(jnp.where(accept, s.mu / 10.0, s.mu * 10.0), cfg.mu_min, cfg.mu_max)
        # A rejected best step that changes the cost by less than tol (relative) is a
        # minimum to that tolerance: at float32 resolution the step can leave the cost
        # exactly equal, and raising mu would only repeat it until max_iters.
        stalled = ~accept & (c_new - s.cost <= cfg.tol * jnp.abs(s.cost))
        converged = (accept & (rel < cfg.tol)) | stalled | (~accept & (s.mu >= cfg.mu_max))
        return s.replace(x=x_new, u=u_new, K=K, cost=cost, iters=s.iters + 1, mu=mu,
                         costs=s.costs.at[s.iters + 1].set(cost), converged=converged)

    return body


def _one(prob, cfg, params, s: ILQRSolution) -> ILQRSolution:
    s = pytree.batched_like(s, (s.x, s.u))  # one batching pass of the loop under vmap
    return batching.iterate(_step(prob, cfg), params, s, cfg.max_iters)


@functools.lru_cache(maxsize=64)
def _solver(prob: ILQRProblem, cfg: ILQRConfig):
    """The loop of solve for one problem type: per problem, and under vmap without
    waiting for the batch's slowest problem (batching.compacted)."""
    return batching.batched_solver(
        lambda params, s: _one(prob, cfg, params, s),
        lambda params, s: batching.compacted(_step(prob, cfg), params, s, cfg.max_iters,
                                             cfg.lockstep_iters, cfg.straggler_chunk))
