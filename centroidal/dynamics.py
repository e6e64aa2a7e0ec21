"""Centroidal dynamics of eq. 1 (b-d) and the friction cone of eq. 1e.

Notation (shared by the centroidal OCP): N intervals, knots k = 0..N,
  x_k = [c (3) CoM position, cd (3) CoM velocity, h (3) angular momentum / mass]  (N+1, 9)
  f_k = contact forces / mass per foot (N, 4, 3), applied over interval k
  n_k = contact flags at knot k (N+1, 4), p_k = foot positions (N+1, 4, 3), dt (N,).
    c_{k+1}  = c_k + cd_k dt_k
    cd_{k+1} = cd_k + (sum_j n_k^j f_k^j + g) dt_k
    h_{k+1}  = h_k + sum_j n_k^j (p_k^j - c_k) x f_k^j dt_k
For fixed forces the dynamics are linear in x; for fixed x they are linear in f:
the biconvex structure the ADMM solver uses.
"""

from __future__ import annotations

import jax.numpy as jnp

GRAVITY = jnp.array([0.0, 0.0, -9.81])


def step(x_k, f_k, n_k, p_k, dt_k):
    """x_{k+1} (9,) from x_k (9,), forces (4, 3), flags (4,), feet (4, 3), dt ()."""
    c, cd, h = x_k[0:3], x_k[3:6], x_k[6:9]
    f = f_k * n_k[:, None]
    c1 = c + cd * dt_k
    cd1 = cd + (f.sum(0) + GRAVITY) * dt_k
    h1 = h + jnp.cross(p_k - c, f).sum(0) * dt_k
    return jnp.concatenate([c1, cd1, h1])


def residual(x, f, contact, feet, dt):
    """(N, 9) dynamics violation x_{k+1} - step(x_k, ...) of a whole trajectory."""
    import jax

    pred = jax.vmap(step)(x[:-1], f, contact[:-1], feet[:-1], dt)
    return x[1:] - pred


def project_cone(f, mu):
    """Exact Euclidean projection of forces (..., 3) onto ||f_xy|| <= mu f_z."""
    t = f[..., 2]
    s = jnp.linalg.norm(f[..., :2], axis=-1)
    inside = s <= mu * t
    t_b = jnp.maximum((mu * s + t) / (mu * mu + 1.0), 0.0)  # 0 in the polar cone
    scale = jnp.where(s > 0, mu * t_b / jnp.where(s > 0, s, 1.0), 0.0)
    proj = jnp.concatenate([f[..., :2] * scale[..., None], t_b[..., None]], -1)
    return jnp.where(inside[..., None], f, proj)


def cone_violation(f, mu):
    """(...,) max(0, ||f_xy|| - mu f_z, -f_z): zero inside the cone."""
    s = jnp.linalg.norm(f[..., :2], axis=-1)
    return jnp.maximum(jnp.maximum(s - mu * f[..., 2], -f[..., 2]), 0.0)
