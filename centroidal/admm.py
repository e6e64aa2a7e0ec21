"""ADMM for the centroidal OCP (eq. 1), exploiting its biconvex structure.

Notation as in ocp.py. The dynamics D(x, f) = x_{k+1} - step(x_k, f_k) = 0 are
relaxed with the scaled dual P (N, 9), the CoM box with a copy z of the CoM (N+1, 3)
and its dual U:

    L = J(x, f) + rho/2 ||D(x, f) + P||^2 + rho/2 ||c - z + U||^2,  z in the box.

Each iteration:
  X-step  forces fixed, D is affine in x: an equality-free LQ problem whose "controls"
          are the dynamics defects, solved exactly by a Riccati sweep (9 x 9 blocks).
  F-step  states fixed, D is affine in f and decouples per interval: a strongly convex
          12-variable QP per knot over the friction cones, solved by accelerated
          projected gradient (constant-momentum FISTA) with the exact cone projection;
          swing forces are zero by construction.
  Z-step  z = clip(c + U) onto the box (exact).
  duals   P += D(x, f), U += c - z.
Stop when ||D|| (with the box gap) < tol_primal and the dual residual
rho ||M(f) - M(f_prev)|| < tol_dual ||rho P|| (relative to the multipliers), or
after max_iters; under vmap each problem keeps its own count (convergence mask).
Residual balancing (Boyd et al. 2011, 3.4.1) adapts rho by factors of 2; a warm start
restarts at factor 1 with the multipliers rho P kept (carrying the factor over made
replans from perturbed states slower: 47 against 30 iterations on trot).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from centroidal import batching, dynamics
from centroidal.ocp import (
    CentroidalConfig,
    CentroidalProblem,
    box_bounds,
    gravity_forces,
    objective,
    state_weights,
)
from mjx_solo import pytree
from mjx_solo.precision import full_precision

_E_C = jnp.array([1.0, 1, 1, 0, 0, 0, 0, 0, 0])  # selects the CoM position


@pytree.dataclass
class Solution:
    x: jnp.ndarray  # (N+1, 9) [c, cd, h]
    f: jnp.ndarray  # (N, 4, 3) forces / mass, zero in swing, inside the cones
    P: jnp.ndarray  # (N, 9) scaled dynamics duals
    z: jnp.ndarray  # (N+1, 3) box copy of the CoM
    U: jnp.ndarray  # (N+1, 3) its scaled dual
    t: jnp.ndarray  # (N+1,) knot times (for shifting a warm start)
    iters: jnp.ndarray  # () outer iterations used
    primal: jnp.ndarray  # () ||dynamics violation|| incl. the box gap
    dual: jnp.ndarray  # () dual residual
    converged: jnp.ndarray  # () bool
    cost: jnp.ndarray  # () objective (1a)
    rho_factor: jnp.ndarray  # () adaptive penalty factor


def _rho_rows(cfg: CentroidalConfig, factor=1.0):
    """(9,) penalty per dynamics row: rho times rho_scale of (c, cd, h) times the
    adaptive factor."""
    return cfg.rho * factor * jnp.repeat(jnp.asarray(cfg.rho_scale), 3)


def _skew(v):
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack([jnp.stack([z, -v[..., 2], v[..., 1]], -1),
                      jnp.stack([v[..., 2], z, -v[..., 0]], -1),
                      jnp.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _forcing(problem: CentroidalProblem, f):
    """F (N, 3) total force / mass per interval and b (N, 9), the dynamics' affine part:
    step(x_k, f_k) = A_k x_k + b_k for fixed forces."""
    fs = f * problem.contact[:-1, :, None]
    F = fs.sum(1)
    tau = jnp.cross(problem.feet[:-1], fs).sum(1)
    b = jnp.concatenate([jnp.zeros_like(F), (F + dynamics.GRAVITY) * problem.dt[:, None],
                         tau * problem.dt[:, None]], -1)
    return F, b


def _linear_dynamics(problem: CentroidalProblem, f):
    """A (N, 9, 9), b (N, 9) with step(x_k, f_k) = A_k x_k + b_k for fixed forces, as
    dense matrices (the Riccati sweep applies A_k by _apply_A / _apply_At instead)."""
    F, b = _forcing(problem, f)
    dt = problem.dt[:, None, None]
    n = dt.shape[0]
    eye3 = jnp.broadcast_to(jnp.eye(3), (n, 3, 3))
    zero = jnp.zeros((n, 3, 3))
    A = jnp.eye(9) + jnp.concatenate([
        jnp.concatenate([zero, dt * eye3, zero], -1),
        jnp.concatenate([zero, zero, zero], -1),
        jnp.concatenate([dt * _skew(F), zero, zero], -1)], -2)
    return A, b


# A_k = [[I, dt I, 0], [0, I, 0], [dt [F]x, 0, I]]: the CoM rows integrate the velocity,
# the momentum rows pick up (p - c) x f's -c x F = F x c. Applied block by block it
# costs two 3 x 3 products where a dense 9 x 9 one costs 27: the sweep's A^T M A
# dropped from 1,458 to about 160 multiply-adds per knot.
def _apply_A(x, F, dt):
    """A_k x for one interval: x (9,), F (3,) its total force / mass, dt ()."""
    c, cd, h = x[0:3], x[3:6], x[6:9]
    return jnp.concatenate([c + dt * cd, cd, h + dt * jnp.cross(F, c)])


def _apply_At(X, F, dt):
    """A_k^T X for one interval: X (9, m)."""
    Xc, Xcd, Xh = X[0:3], X[3:6], X[6:9]
    # [F]x^T Xh = -F x Xh, column by column = Xh x F
    return jnp.concatenate([Xc + dt * jnp.cross(Xh.T, F).T, Xcd + dt * Xc, Xh], 0)


def spd_solve(A, B):
    """A^-1 B for a small symmetric positive-definite A (n, n) and B (n, m), by Gauss-Jordan
    elimination of [A | B] without pivoting, unrolled in plain jnp ops. For SPD matrices
    every pivot is positive and elimination without pivoting is as stable as Cholesky.
    In the Riccati sweep it replaces jnp.linalg.inv (an LU custom call per matrix: a jump
    solve on 2 CPU cores 4.28 -> 3.12 ms with an inverse by the same elimination) and,
    solving for [S | s] at once, the products G S and G s after it (2.46 -> 1.89 ms, the
    same 37 iterations)."""
    if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise ValueError(f"spd_solve takes one square matrix and one right-hand side matrix "
                         f"of as many rows (vmap for a batch), got {A.shape} and {B.shape}")
    n = A.shape[-1]
    M = jnp.concatenate([A, B], -1)
    for k in range(n):
        row = M[k] / M[k, k]
        M = (M - jnp.outer(M[:, k], row)).at[k].set(row)
    return M[:, n:]


def spd_inverse(A):
    """Inverse of a small SPD matrix (n, n): spd_solve(A, I)."""
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"spd_inverse takes one square matrix (vmap for a batch), got {A.shape}")
    return spd_solve(A, jnp.eye(A.shape[0], dtype=A.dtype))


def x_step(problem, cfg: CentroidalConfig, rv, f, P, z, U):
    """Exact minimiser over x of L for fixed f, z (Riccati sweep); x_0 = problem.x0.

    With R = diag(rv), cost-to-go S_{k+1}, s_{k+1} and G = (R + S_{k+1})^-1, the knot
    after x_k is x_{k+1} = G (R w + s_{k+1}), w = A_k x_k + d_k, and x_k's cost-to-go is
    S_k = H_k + A_k^T R G S_{k+1} A_k, s_k = g_k - A_k^T (R G S_{k+1} d_k - R G s_{k+1}).
    One elimination gives G S and G s; the forward pass uses G R = I - G S:
    x_{k+1} = w - (G S) w + G s (its rounding is eps |w|, that of w itself)."""
    F, b = _forcing(problem, f)
    d = b - P
    q = state_weights(cfg, problem.dt.shape[0])
    h_diag = 2.0 * q + rv[0] * _E_C  # (N+1, 9) stage Hessians (row 0 unused)
    g = 2.0 * q * problem.x_ref + rv[0] * jnp.pad(z - U, ((0, 0), (0, 6)))

    def back(carry, k_in):
        S, s = carry
        F_k, dt_k, d_k, h_k, g_k = k_in
        Y = spd_solve(jnp.diag(rv) + S, jnp.concatenate([S, s[:, None]], 1))
        GS, Gs = Y[:, :-1], Y[:, -1]
        Mr = rv[:, None] * GS  # R G S, symmetric
        Mr = 0.5 * (Mr + Mr.T)
        S_new = jnp.diag(h_k) + _apply_At(_apply_At(Mr, F_k, dt_k).T, F_k, dt_k)
        s_new = g_k - _apply_At((Mr @ d_k - rv * Gs)[:, None], F_k, dt_k)[:, 0]
        return (S_new, s_new), (GS, Gs)

    init = (jnp.diag(h_diag[-1]), g[-1])
    _, (GS, Gs) = jax.lax.scan(back, init, (F, problem.dt, d, h_diag[:-1], g[:-1]),
                               reverse=True, unroll=True)

    def fwd(x_k, k_in):
        GS_k, Gs_k, F_k, dt_k, d_k = k_in
        w = _apply_A(x_k, F_k, dt_k) + d_k
        x1 = w - GS_k @ w + Gs_k
        return x1, x1

    _, xs = jax.lax.scan(fwd, problem.x0, (GS, Gs, F, problem.dt, d), unroll=True)
    return jnp.concatenate([problem.x0[None], xs], 0)


def _force_map(problem, x):
    """r (N, 4, 3) foot positions relative to the CoM, M f and M^T u operators."""
    r = problem.feet[:-1] - x[:-1, None, :3]
    n = problem.contact[:-1, :, None]
    dt = problem.dt[:, None]

    def M(f):  # (N, 4, 3) -> (N, 6)
        fs = f * n
        return dt * jnp.concatenate([fs.sum(1), jnp.cross(r, fs).sum(1)], -1)

    def Mt(u):  # (N, 6) -> (N, 4, 3)
        return dt[:, None] * n * (u[:, None, :3] + jnp.cross(u[:, None, 3:], r))

    return r, M, Mt


def f_step(problem, cfg: CentroidalConfig, rv, x, f, P):
    """Approximate minimiser over the cones of L for fixed x: cfg.inner_iters steps of
    accelerated projected gradient, warm-started at f. Returns the forces, the force map
    M at x and a (N, 6), the state's side of the (cd, h) dynamics rows (D = a - M f),
    over-relaxed with cfg.relax against the forces f it started from."""
    rv = rv[3:]
    rho_v, rho_h = rv[0], rv[3]
    w = jnp.asarray(cfg.weights.force)
    n = problem.contact[:-1]
    r, M, Mt = _force_map(problem, x)
    a = jnp.concatenate([x[1:, 3:6] - x[:-1, 3:6] - dynamics.GRAVITY * problem.dt[:, None],
                         x[1:, 6:9] - x[:-1, 6:9]], -1)
    if cfg.relax != 1.0:
        a = cfg.relax * a + (1.0 - cfg.relax) * M(f)
    y_target = a + P[:, 3:9]
    # Lipschitz bound: ||R^1/2 M||^2 <= dt^2 (max(rho_v sum n, rho_h sum n |r|^2)
    #                                          + sqrt(rho_v rho_h) |sum n r|).
    ns = n.sum(-1)
    r2 = (n * (r**2).sum(-1)).sum(-1)
    rs = jnp.linalg.norm((n[..., None] * r).sum(1), axis=-1)
    L = 2.0 * w.max() + problem.dt**2 * (jnp.maximum(rho_v * ns, rho_h * r2)
                                          + jnp.sqrt(rho_v * rho_h) * rs)  # (N,)
    mu_sc = 2.0 * w.min()
    kappa = jnp.sqrt(L / mu_sc)
    beta = ((kappa - 1.0) / (kappa + 1.0))[:, None, None]
    step = (1.0 / L)[:, None, None]
    mask = n[..., None]

    f_ref = gravity_forces(n)

    def grad(v):
        return 2.0 * w * (v - f_ref) - Mt(rv * (y_target - M(v)))

    def body(carry, _):
        f_prev, y = carry
        f_new = dynamics.project_cone(y - step * grad(y), cfg.mu) * mask
        return (f_new, f_new + beta * (f_new - f_prev)), None

    (f_out, _), _ = jax.lax.scan(body, (f * mask, f * mask), None, length=cfg.inner_iters)
    return f_out, M, a


def _admm_iteration(problem, cfg, lo, hi, s: Solution) -> Solution:
    rv = _rho_rows(cfg, s.rho_factor)
    x = x_step(problem, cfg, rv, s.f, s.P, s.z, s.U)
    f, M, a = f_step(problem, cfg, rv, x, s.f, s.P)
    c = x[:, :3]
    # over-relaxation (Boyd et al. 2011, 3.4.3): the z-step and the duals see
    # relax * (the new state's side) + (1 - relax) * (the other block's previous side)
    c_rel = c if cfg.relax == 1.0 else cfg.relax * c + (1.0 - cfg.relax) * s.z
    z = jnp.clip(c_rel + s.U, lo, hi).at[0].set(c[0])
    r = dynamics.residual(x, f, problem.contact, problem.feet, problem.dt)
    gap = c - z  # the true residuals decide convergence, the relaxed ones update the duals
    if cfg.relax == 1.0:
        P, U = s.P + r, s.U + gap
    else:
        P, U = s.P + r.at[:, 3:9].set(a - M(f)), s.U + (c_rel - z)
    primal = jnp.sqrt(jnp.sum(r**2) + jnp.sum(gap**2))
    dual = jnp.sqrt(jnp.sum((rv[3:] * (M(f) - M(s.f))) ** 2) + jnp.sum((rv[0] * (z - s.z)) ** 2))
    scale = jnp.maximum(jnp.sqrt(jnp.sum((rv * P) ** 2)), 1.0)
    rel_p, rel_d = primal / cfg.tol_primal, dual / (cfg.tol_dual * scale)
    converged = (rel_p < 1.0) & (rel_d < 1.0)
    # Residual balancing: raise rho when the primal residual lags, lower it when the
    # dual one does (the scaled duals P, U rescale so the multipliers stay the same).
    k = jnp.where(rel_p > cfg.balance * rel_d, 2.0,
                  jnp.where(rel_d > cfg.balance * rel_p, 0.5, 1.0))
    k = jnp.where(converged | (cfg.balance <= 0), 1.0, k)
    factor = jnp.clip(s.rho_factor * k, 1e-3, 1e3)
    k = factor / s.rho_factor
    return s.replace(x=x, f=f, P=P / k, z=z, U=U / k, iters=s.iters + 1, primal=primal,
                     dual=dual, converged=converged, rho_factor=factor)


def cold_start(problem: CentroidalProblem) -> Solution:
    """Initial guess: the reference trajectory from x0 and gravity shared by the stance feet."""
    n = problem.dt.shape[0]
    x = problem.x_ref.at[0].set(problem.x0)
    f = gravity_forces(problem.contact[:-1])
    return _fresh(problem, x, f, jnp.zeros((n, 9)), jnp.zeros((n + 1, 3)))


def _fresh(problem, x, f, P, U, rho_factor=1.0) -> Solution:
    z = x[:, :3]
    inf = jnp.array(jnp.inf, x.dtype)
    return Solution(x=x, f=f, P=P, z=z, U=U, t=problem.t, iters=jnp.array(0, jnp.int32),
                    primal=inf, dual=inf, converged=jnp.array(False), cost=inf,
                    rho_factor=jnp.asarray(rho_factor, x.dtype))


def _interp_knots(t, t_knots, a):
    """Rows of a (N+1, d) given at t_knots, linearly interpolated at t (() or (n,)), held
    constant past the ends: (d,) or (n, d)."""
    return jax.vmap(lambda col: jnp.interp(t, t_knots, col), in_axes=1, out_axes=-1)(a)


def state_at(solution: Solution, t):
    """Planned [c, cd, h] at time(s) t: (9,) or (n, 9)."""
    return _interp_knots(t, solution.t, solution.x)


@full_precision
def warm_start(problem: CentroidalProblem, previous: Solution) -> Solution:
    """The previous solution shifted to the new problem's knot times (states and box
    duals interpolated, forces and dynamics duals held per interval, the last value
    repeated past the old horizon), x_0 replaced by the measurement, forces of feet
    that were not in contact before set to their share of gravity."""
    t_new, t_old = problem.t, previous.t
    x = _interp_knots(t_new, t_old, previous.x).at[0].set(problem.x0)
    U = _interp_knots(t_new, t_old, previous.U)
    idx = jnp.clip(jnp.searchsorted(t_old[:-1], t_new[:-1] + 1e-6, side="right") - 1,
                   0, t_old.shape[0] - 2)
    f_old, P = previous.f[idx], previous.P[idx]
    # Past the old horizon, extend by the dynamics rather than holding the last state.
    beyond = t_new[1:] > t_old[-1] + 1e-6
    # Keep an interval's old forces only where its contact set is unchanged; elsewhere
    # (a foot landed or lifted, or past the old horizon) start from gravity shared by
    # the stance feet, so the warm start's forces still carry the weight.
    stance = problem.contact[:-1] > 0
    same = jnp.all((jnp.abs(f_old).sum(-1) > 0) == stance, axis=-1) & ~beyond
    f = jnp.where(same[:, None, None], f_old, gravity_forces(problem.contact[:-1]))
    f = f * problem.contact[:-1, :, None]

    def extend(x_k, k_in):
        x_interp, f_k, n_k, p_k, dt_k, out = k_in
        x1 = jnp.where(out, dynamics.step(x_k, f_k, n_k, p_k, dt_k), x_interp)
        return x1, x1

    _, xs = jax.lax.scan(extend, x[0], (x[1:], f, problem.contact[:-1], problem.feet[:-1],
                                        problem.dt, beyond))
    x = jnp.concatenate([x[:1], xs], 0)
    return _fresh(problem, x, f, P * previous.rho_factor, U * previous.rho_factor)


@full_precision
def periodic_start(problem: CentroidalProblem, previous: Solution) -> Solution:
    """A solution of one gait period earlier as the start of this problem: states and
    box copy translated in xy by the initial CoM's displacement, forces, multipliers and
    penalty factor kept (a steady periodic gait poses the same problem again, moved
    forward: its converged solution is then a fixed point), x_0 the measurement, the
    knot times this problem's. Meaningful only where the contact flags of the two
    problems are equal (the caller checks, see solve_from); no rotation, so a turning
    gait's period-old solution is off by the yaw it turned (and loses to the shifted
    start in solve_from)."""
    d = jnp.zeros(3, problem.x0.dtype).at[:2].set(problem.x0[:2] - previous.x[0, :2])
    x = previous.x.at[:, :3].add(d).at[0].set(problem.x0)
    s = _fresh(problem, x, previous.f, previous.P, previous.U, previous.rho_factor)
    return s.replace(z=previous.z + d)


def _score(cfg, s: Solution):
    """max(primal / tol_primal, dual / (tol_dual * |multipliers|)) after an iteration:
    how far from the stopping rule (inf for NaN)."""
    scale = jnp.maximum(jnp.sqrt(jnp.sum((_rho_rows(cfg, s.rho_factor) * s.P) ** 2)), 1.0)
    r = jnp.maximum(s.primal / cfg.tol_primal, s.dual / (cfg.tol_dual * scale))
    return jnp.where(jnp.isnan(r), jnp.inf, r)


@full_precision
def solve_from(problem: CentroidalProblem, cfg: CentroidalConfig, starts, valid) -> Solution:
    """solve() from the best of several starts (e.g. warm_start and periodic_start):
    one ADMM iteration from each, then the iterations go on from the one whose
    residuals lie nearest the stopping rule (valid: one () bool per start; an invalid
    start is never taken, the first is always valid). The returned iters count every
    iteration spent, the other starts' trial iterations included."""
    if len(starts) != len(valid) or not starts:
        raise ValueError("solve_from needs one validity flag per start, and a start")
    if len(starts) == 1:
        return solve(problem, cfg, starts[0])
    lo, hi = box_bounds(problem, cfg)
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *starts)
    tried = jax.vmap(lambda s: _admm_iteration(problem, cfg, lo, hi, s))(stacked)
    ok = jnp.stack([jnp.array(True)] + [jnp.asarray(v, bool) for v in valid[1:]])
    best = jnp.argmin(jnp.where(ok, jax.vmap(lambda s: _score(cfg, s))(tried), jnp.inf))
    s = jax.tree.map(lambda a: a[best], tried)
    return solve(problem, cfg, s.replace(iters=jnp.array(len(starts), jnp.int32)))


# periodic_mismatch's default bounds: |CoM| [m], |CoM velocity| [m/s], |h| [m^2/s]. In
# closed loop in MJX a steady trot repeats its state to 0.4 mm, 4 mm/s, 4e-4 a period
# later (jump 1.9 mm, 11 mm/s, 1.4e-3, means of the largest component; the bound, 4 mm,
# 71 mm/s, 0.012, does not); from states perturbed as bench_centroidal does (5 mm,
# 0.05 m/s, 0.005 per component) the period-old start took 48 iterations where the
# shifted one took 29 (trot): the carried penalty factor and multipliers belong to
# another problem there. Bounds of 3 mm, 0.03 m/s, 0.003 shut the jump out as well (37.9
# iterations in closed loop against 8.0 without a bound), so these lie at about 1.2x
# the perturbation's standard deviation: most perturbed states fail them.
PERIODIC_TOL = (0.006, 0.06, 0.006)


def periodic_mismatch(problem: CentroidalProblem, old: Solution, tol=PERIODIC_TOL):
    """() bool: the measured state repeats old's initial state (xy aside) within tol, per
    block (CoM, CoM velocity, angular momentum / mass; largest component)."""
    d = jnp.abs(problem.x0 - old.x[0]).at[:2].set(0.0).reshape(3, 3).max(-1)
    return jnp.all(d <= jnp.asarray(tol, d.dtype))


def replan_periodic(problem: CentroidalProblem, cfg: CentroidalConfig, start: Solution,
                    old: Solution, old_contact, ok=True, tol=PERIODIC_TOL) -> Solution:
    """solve_from the better of `start` (warm_start of the previous replan, or the cold
    start) and periodic_start of `old`, the solution of one gait period earlier, whose
    problem had the contact flags old_contact (N+1, 4): taken only where they equal this
    problem's, the state repeats old's within tol (periodic_mismatch) and ok (() bool)."""
    same = (jnp.all(jnp.asarray(old_contact) == problem.contact) & jnp.asarray(ok, bool)
            & periodic_mismatch(problem, old, tol))
    return solve_from(problem, cfg, [start, periodic_start(problem, old)], [True, same])


def _step(cfg):
    return lambda o, s: _admm_iteration(o[0], cfg, o[1], o[2], s)


def _one(problem, cfg, s: Solution) -> Solution:
    s = pytree.batched_like(s, problem.x0)  # one batching pass of the loop under vmap
    lo, hi = box_bounds(problem, cfg)
    s = batching.iterate(_step(cfg), (problem, lo, hi), s, cfg.max_iters)
    return s.replace(cost=objective(problem, cfg, s.x, s.f))


def _batch(problem, cfg, s: Solution) -> Solution:
    """_one of a batch (leading axis of every leaf) without waiting for its slowest
    problem (batching.compacted; jump replans at batch 4096 on 2 CPU cores: 24.5
    iterations on average, 59 at most)."""
    lo, hi = jax.vmap(lambda p: box_bounds(p, cfg))(problem)
    s = batching.compacted(_step(cfg), (problem, lo, hi), s, cfg.max_iters,
                           cfg.lockstep_iters, cfg.straggler_chunk)
    return s.replace(cost=jax.vmap(lambda p, s: objective(p, cfg, s.x, s.f))(problem, s))


@functools.lru_cache(maxsize=64)
def _solver(cfg: CentroidalConfig):
    return batching.batched_solver(lambda problem, s: _one(problem, cfg, s),
                                   lambda problem, s: _batch(problem, cfg, s))


@full_precision
def solve(problem: CentroidalProblem, cfg: CentroidalConfig,
          init: Solution | None = None) -> Solution:
    """ADMM solution of one problem (vmap for a batch). init: a warm start
    (warm_start(problem, previous)) or None for the cold start. Under vmap the
    iterations per problem are the same as for one problem, and a batch of at least
    batching.COMPACT_MIN_BATCH does not wait for its slowest problem (see _batch;
    batching.plain settings: plain vmap at any size)."""
    s = cold_start(problem) if init is None else init
    if batching.plain(cfg.lockstep_iters, cfg.max_iters):
        return _one(problem, cfg, s)
    return _solver(cfg)(problem, s)


def replan(problem: CentroidalProblem, cfg: CentroidalConfig,
           previous: Solution | None = None) -> Solution:
    """solve(), warm-started from the previous replan's solution, cold when None."""
    return solve(problem, cfg, None if previous is None else warm_start(problem, previous))
