"""Whole-body control (eq. 3): inverse-dynamics feedforward plus low-impedance joint PD.

Notation: q (19,), v (18,), a (18,) as in kinematics.py; forces f (4, 3) in newtons,
world frame, one per foot (FL, FR, HL, HR); tau (12,) joint torques.

    tau = [ID(q_d, v_d, a_d) - sum_j J_j(q_d)^T f_j]_actuated + kp (q_d - q) + kd (v_d - v)

ID is the rigid-body inverse dynamics of the model without contacts (mass matrix with
rotor armature, bias forces, joint damping: Kinematics.dynamics, equal to MuJoCo's
mj_inverse / mj_fullM to float64 round-off), so only the planned forces act. The plan
(Plan) is piecewise on the knot grid of the MPC: q, v at knots, a and f constant per
interval, read at any time t by linear interpolation between knots
(q(t) = q_k (+) s difference(q_k, q_{k+1}), v(t) = v_k + a_k (t - t_k), s the
fraction of the interval): the 1 ms interpolation of eq. 3.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco

from centroidal import kinematics as K
from mjx_solo import pytree
from mjx_solo.precision import full_precision


@pytree.dataclass
class Plan:
    """A whole-body plan over T intervals: what the controller reads between replans."""

    t: jnp.ndarray  # (T+1,) knot times [s]
    q: jnp.ndarray  # (T+1, 19)
    v: jnp.ndarray  # (T+1, 18)
    a: jnp.ndarray  # (T, 18) generalised accelerations per interval
    f: jnp.ndarray  # (T, 4, 3) contact forces per interval [N], world frame
    contact: jnp.ndarray  # (T, 4) planned stance flags per interval


def interval(plan: Plan, t):
    """() index of the plan's interval holding time t (the last one beyond its end)."""
    return jnp.clip(jnp.searchsorted(plan.t, t, side="right") - 1, 0, plan.a.shape[0] - 1)


def plan_at(plan: Plan, t):
    """Desired q (19,), v (18,), a (18,), f (4, 3), contact (4,) at time t (beyond the
    last knot the last interval is extrapolated)."""
    k = interval(plan, t)
    tau = t - plan.t[k]
    frac = tau / jnp.maximum(plan.t[k + 1] - plan.t[k], 1e-9)
    q = K.integrate(plan.q[k], K.difference(plan.q[k], plan.q[k + 1]), frac)
    v = plan.v[k] + plan.a[k] * tau
    return q, v, plan.a[k], plan.f[k], plan.contact[k]


def liftoff_legs(plan: Plan, t):
    """(4,) 1.0 for each foot that is in stance in the plan's interval at time t and in
    swing in the next one: the legs in their last stance interval before a lift-off."""
    k = interval(plan, t)
    return plan.contact[k] * (1 - plan.contact[jnp.minimum(k + 1, plan.a.shape[0] - 1)])


class WholeBodyController:
    """Feedforward + PD for one robot (vmap for a batch); static model data only (the
    dynamics come from kin, built from the same mj_model)."""

    def __init__(self, mj_model: mujoco.MjModel, kin: K.Kinematics, kp: float, kd: float,
                 torque_limit: float, acceleration: str = "consistent"):
        if kp < 0 or kd < 0 or torque_limit <= 0:
            raise ValueError(f"need kp, kd >= 0 and torque_limit > 0, got {kp}, {kd}, "
                             f"{torque_limit}")
        self.kin = kin
        self.kp, self.kd, self.torque_limit = kp, kd, torque_limit
        if acceleration not in ("plan", "consistent"):
            raise ValueError(f"acceleration must be 'plan' or 'consistent', got {acceleration!r}")
        self.acceleration = acceleration

    @full_precision
    def inverse_dynamics(self, q, v, a):
        """(18,) generalised forces M(q) a + bias(q, v) - passive(v) (no contacts)."""
        mass, bias, _, _ = self.kin.dynamics(q, v)
        return mass @ a + bias

    @full_precision
    def feedforward(self, q, v, a, f, contact=None):
        """(12,) joint torques realising (q, v, a) with the contact forces f (4, 3).

        acceleration="plan": eq. 3 as written, a from the kinematic plan.
        "consistent": a is first made consistent with f and the planned contacts
        (contact (4,), 1 = stance): the base rows of the equations of motion balance
        (M_b a + bias_b = [J^T f]_b), stance feet do not accelerate (J_i a = -Jdot_i v),
        swing-leg joints keep the plan's accelerations; 18 equations for a (18,). The
        kinematic plan (knots 0.05 s apart) otherwise starts moving a foot towards its
        lift-off point while it still carries load, which the feet turn into braking
        forces (measured: up to 2 N against planned +1 N)."""
        m, bias, jac, jdv = self.kin.dynamics(q, v)  # jac (4, 3, 18), jdv (4, 3)
        jtf = jnp.einsum("fij,fi->j", jac, f)
        if self.acceleration == "plan":
            return (m @ a + bias - jtf)[6:]
        contact = (jnp.abs(f).sum(-1) > 0).astype(q.dtype) if contact is None else contact
        sel = jnp.eye(18, dtype=q.dtype)[6:].reshape(4, 3, 18)  # leg joint rows
        st = contact[:, None, None]
        rows = jnp.concatenate([m[:6], (st * jac + (1 - st) * sel).reshape(12, 18)])
        leg_a = a[6:].reshape(4, 3)
        rhs = jnp.concatenate([jtf[:6] - bias[:6],
                               (st[..., 0] * -jdv + (1 - st[..., 0]) * leg_a).reshape(12)])
        a_c = jnp.linalg.solve(rows, rhs)
        return (m @ a_c + bias - jtf)[6:]

    @full_precision
    def torque_parts(self, q_des, v_des, a_des, f, q, v, contact=None, pd_off=None):
        """Eq. 3 at the measured q (19,), v (18,): (tau (12,) clipped to the torque
        limit, and its structured parts tau_ff (12,), q_d (12,), v_d (12,) joints).
        pd_off (4,), if given: legs (1.0) whose PD targets are their measured joint
        positions and velocities, so that they run on the feedforward alone (and the
        structured action still gives tau through eq. 3)."""
        tau_ff = self.feedforward(q_des, v_des, a_des, f, contact)
        if pd_off is not None:
            off = jnp.repeat(pd_off, 3) > 0
            q_des = q_des.at[7:].set(jnp.where(off, q[7:], q_des[7:]))
            v_des = v_des.at[6:].set(jnp.where(off, v[6:], v_des[6:]))
        tau = tau_ff + self.kp * (q_des[7:] - q[7:]) + self.kd * (v_des[6:] - v[6:])
        tau = jnp.clip(tau, -self.torque_limit, self.torque_limit)
        return tau, tau_ff, q_des[7:], v_des[6:]

    def torque(self, q_des, v_des, a_des, f, q, v, contact=None):
        """(12,) eq. 3 at the measured q (19,), v (18,), clipped to the torque limit."""
        return self.torque_parts(q_des, v_des, a_des, f, q, v, contact)[0]
