"""Contact-consistent perturbations of the robot state (the paper's eq. 6-7).

Notation: q (19,), v (18,) as in centroidal.kinematics; the perturbation lives in the
tangent space, d = [dq (18,), dv (18,)] (36,), applied as q (+) dq and v + dv.
For the feet in contact (mask c (4,)), with J (12, 18) their stacked position
Jacobians,
    A_c = [[J_c, 0], [j_c, J_c]]   (24, 36),  j_c = d(J v)/dq (tangent),
so that A_c d is the first-order change of the stance feet's positions and velocities.
Rows of the feet in swing are zero. The sampled Gaussian d ~ N(0, diag(sigma^2)) is
projected onto the null space of A_c,
    d_c = (I - A_c^+ A_c) d,
so stance feet neither move nor start sliding to first order.

Default scales per gait are the public ones (shared parameter notes); data collection
multiplies them by a scale factor (see learning.collect).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from centroidal import kinematics as K
from mjx_solo import constants as C
from mjx_solo.precision import full_precision
from mjx_solo.validate import check_array


@dataclass(frozen=True)
class PerturbScales:
    """Standard deviations of the unconstrained Gaussian perturbation."""

    base_pos: float  # m, each of x, y, z
    base_ori: float  # rad, each component of the rotation vector (base frame)
    joints: float  # rad
    velocity: float  # m/s and rad/s, every component of v

    def validate(self) -> None:
        for k, val in self.__dict__.items():
            if not (val >= 0 and np.isfinite(val)):
                raise ValueError(f"PerturbScales.{k} must be finite and >= 0, got {val}")

    def scaled(self, factor: float) -> PerturbScales:
        if not (factor >= 0 and np.isfinite(factor)):
            raise ValueError(f"perturbation scale factor must be finite and >= 0, got {factor}")
        return replace(self, **{k: v * factor for k, v in self.__dict__.items()})

    def sigma(self) -> np.ndarray:
        """(36,) per-component std of d = [dq, dv]."""
        return np.concatenate([np.full(3, self.base_pos), np.full(3, self.base_ori),
                               np.full(12, self.joints), np.full(18, self.velocity)])


# Public values (trot / jump / bound); other gaits take trot's.
PUBLIC_SCALES = {
    "trot": PerturbScales(base_pos=0.1, base_ori=0.7, joints=0.2, velocity=0.2),
    "jump": PerturbScales(base_pos=0.0, base_ori=0.2, joints=0.1, velocity=0.2),
    "bound": PerturbScales(base_pos=0.05, base_ori=0.2, joints=0.1, velocity=0.2),
}


def public_scales(gait: str) -> PerturbScales:
    return PUBLIC_SCALES.get(gait, PUBLIC_SCALES["trot"])


@full_precision
def constraint_matrix(kin: K.Kinematics, q, v, contact):
    """(24, 36) A_c of eq. 7 for contact (4,) in {0, 1} (rows of swing feet zero)."""
    def jv(d):  # (12,) stance foot velocities J(q (+) d) v
        return (kin.feet_jacobian(K.integrate(q, d)) @ v).reshape(12)

    zero = jnp.zeros(18, q.dtype)
    J = kin.feet_jacobian(q).reshape(12, 18)
    j = jax.jacfwd(jv)(zero)  # (12, 18) d(J v)/dq
    mask = jnp.repeat(jnp.asarray(contact, q.dtype), 3)[:, None]  # (12, 1)
    top = jnp.concatenate([J, jnp.zeros_like(J)], 1)
    bottom = jnp.concatenate([j, J], 1)
    return jnp.concatenate([mask * top, mask * bottom], 0)


@full_precision
def project(A, d, passes: int = 2):
    """(36,) (I - A^+ A) d; a second pass removes the float32 round-off of the first."""
    pinv = jnp.linalg.pinv(A, rtol=1e-5)
    for _ in range(passes):
        d = d - pinv @ (A @ d)
    return d


@full_precision
def perturb(kin: K.Kinematics, key, q, v, contact, scales: PerturbScales):
    """Contact-consistent perturbed state of one robot.

    q (19,), v (18,), contact (4,) -> (q (+) dq_c (19,), v + dv_c (18,), d_c (36,))."""
    q = check_array("q", q, (C.NQ,))
    v = check_array("v", v, (C.NV,))
    contact = check_array("contact", contact, (4,))
    scales.validate()
    sigma = jnp.asarray(scales.sigma(), q.dtype)
    d = sigma * jax.random.normal(key, (36,), q.dtype)
    A = constraint_matrix(kin, q, v, contact)
    d_c = project(A, d)
    return K.integrate(q, d_c[:18]), v + d_c[18:], d_c


def foot_clearance(kin: K.Kinematics, q):
    """() lowest foot sphere bottom above the floor [m] (negative: in the floor)."""
    return (kin.feet_pos(q)[:, 2] - C.FOOT_RADIUS).min()


def valid_start(kin: K.Kinematics, q, q_perturbed, tol: float = 2e-3):
    """() bool: no foot of q_perturbed is more than tol deeper in the floor than it
    was at q (stance feet rest a few mm in MJX's soft floor, so an absolute clearance
    test would reject unperturbed states)."""
    before = kin.feet_pos(q)[:, 2] - C.FOOT_RADIUS
    after = kin.feet_pos(q_perturbed)[:, 2] - C.FOOT_RADIUS
    return (after >= jnp.minimum(before, 0.0) - tol).all()


def perturbed_start(kin: K.Kinematics, key, q, v, contact, scales: PerturbScales,
                    factor=1.0, contact_tol: float = 5e-3):
    """A start for a rollout: (q (+) factor dq_c (19,), v + factor dv_c (18,), valid ()).

    The feet held fixed are the planned stance feet (contact (4,)) and any foot within
    contact_tol of the floor; factor (traced) scales the projected perturbation;
    valid is valid_start of the result."""
    near = (kin.feet_pos(q)[:, 2] - C.FOOT_RADIUS) < contact_tol
    contact = jnp.maximum(jnp.asarray(contact, q.dtype), near.astype(q.dtype))
    _, _, d_c = perturb(kin, key, q, v, contact, scales)
    q1 = K.integrate(q, factor * d_c[:18])
    return q1, v + factor * d_c[18:], valid_start(kin, q, q1)


__all__ = ["PUBLIC_SCALES", "PerturbScales", "constraint_matrix", "foot_clearance", "valid_start",
           "perturb", "perturbed_start", "project",
           "public_scales"]
