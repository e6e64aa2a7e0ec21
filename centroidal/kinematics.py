"""Whole-body kinematics of Solo12 in JAX on the MJX model.

Notation: q (19,) = [base position (3, world), base quaternion (4, wxyz), joints (12)];
v (18,) = [base linear velocity (3, world), base angular velocity (3, base frame),
joints (12)], MuJoCo's free-joint convention. The tangent space of q is that of v:
    integrate(q, v, dt) = q (+) v dt   (position + v dt, quaternion * exp(w dt / 2)),
    difference(q0, q1) = the tangent d with integrate(q0, d, 1) = q1.
Forward kinematics is TreeFK (the model's tree written out in JAX, not mjx.kinematics:
its derivatives compile in seconds). Velocities, Jacobians and J_dot v are derivatives
of forward kinematics along the
curve eps -> integrate(q, v, eps), taken by jax.jvp / jax.jacfwd: exact (no finite
differences), in the same convention as MuJoCo's mj_jac* functions.

CoM and centroidal momentum (linear m v_c, angular about the CoM) are sums over the
robot's bodies; h = k / m (3,) is what the centroidal problem calls angular momentum.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_solo import model as M
from mjx_solo.env import quat_to_mat


def quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                      w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def quat_conj(q):
    """Inverse of a unit quaternion (4,) wxyz."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def quat_exp(w):
    """Unit quaternion of the rotation vector w (3,), smooth at w = 0."""
    theta2 = jnp.sum(w * w)
    theta = jnp.sqrt(jnp.where(theta2 > 0, theta2, 1.0))
    small = theta2 < 1e-12
    half_sinc = jnp.where(small, 0.5 - theta2 / 48.0, jnp.sin(0.5 * theta) / theta)
    cos = jnp.where(small, 1.0 - theta2 / 8.0, jnp.cos(0.5 * theta))
    return jnp.concatenate([cos[None], half_sinc * w])


def quat_log(quat):
    """Rotation vector (3,) of a unit quaternion (shortest rotation)."""
    quat = jnp.where(quat[0] < 0, -quat, quat)
    s = jnp.linalg.norm(quat[1:])
    angle = 2.0 * jnp.arctan2(s, quat[0])
    scale = jnp.where(s > 1e-9, angle / jnp.where(s > 1e-9, s, 1.0), 2.0 / quat[0])
    return scale * quat[1:]


def integrate(q, v, dt=1.0):
    """q (+) v dt (19,)."""
    quat = quat_mul(q[3:7], quat_exp(v[3:6] * dt))
    return jnp.concatenate([q[:3] + v[:3] * dt, quat / jnp.linalg.norm(quat),
                            q[7:] + v[6:] * dt])


def difference(q0, q1):
    """Tangent d (18,) with integrate(q0, d) = q1."""
    return jnp.concatenate([q1[:3] - q0[:3], quat_log(quat_mul(quat_conj(q0[3:7]), q1[3:7])),
                            q1[7:] - q0[7:]])


def _axis_rotation(axis, angle):
    """Rotation matrix about a unit axis (3,) (numpy constant) by angle ()."""
    a = np.asarray(axis, dtype=np.float64)
    skew = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + jnp.sin(angle) * skew + (1 - jnp.cos(angle)) * (skew @ skew)


class TreeFK:
    """Forward kinematics of a MuJoCo kinematic tree of free and hinge joints, written
    out body by body (a static Python loop over the model's constants): a far smaller
    graph than mjx.kinematics, so its derivatives compile in seconds on a CPU."""

    def __init__(self, mj_model):
        m = mj_model
        self.nbody = m.nbody
        self.parent = [int(p) for p in m.body_parentid]
        self.pos = np.array(m.body_pos, dtype=np.float64)
        self.rot = np.zeros((m.nbody, 3, 3))
        for b in range(m.nbody):
            mujoco.mju_quat2Mat(self.rot[b].reshape(-1), m.body_quat[b])
        self.joints = []  # per body: list of (type, qpos address, axis, anchor)
        for b in range(m.nbody):
            js = []
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                kind = int(m.jnt_type[j])
                if kind not in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_HINGE):
                    raise ValueError(f"TreeFK supports free and hinge joints, body {b} has "
                                     f"joint type {kind}")
                if kind == mujoco.mjtJoint.mjJNT_FREE and self.parent[b] != 0:
                    raise ValueError("TreeFK: a free joint must belong to a child of world")
                js.append((kind, int(m.jnt_qposadr[j]), np.array(m.jnt_axis[j], np.float64),
                           np.array(m.jnt_pos[j], np.float64)))
            self.joints.append(js)
        self.ipos = np.array(m.body_ipos, dtype=np.float64)
        self.irot = np.zeros((m.nbody, 3, 3))
        for b in range(m.nbody):
            mujoco.mju_quat2Mat(self.irot[b].reshape(-1), m.body_iquat[b])

    def __call__(self, q):
        """Body frames xpos (nbody, 3), xmat (nbody, 3, 3), and inertial frames xipos
        (nbody, 3), ximat (nbody, 3, 3), as mj_kinematics writes them."""
        pos, rot = [jnp.zeros(3, q.dtype)], [jnp.eye(3, dtype=q.dtype)]
        for b in range(1, self.nbody):
            p_par, r_par = pos[self.parent[b]], rot[self.parent[b]]
            p = p_par + r_par @ self.pos[b]
            r = r_par @ self.rot[b]
            for kind, adr, axis, anchor in self.joints[b]:
                if kind == mujoco.mjtJoint.mjJNT_FREE:
                    p, r = q[adr:adr + 3], quat_to_mat(q[adr + 3:adr + 7])
                else:
                    a_world = p + r @ anchor
                    r = r @ _axis_rotation(axis, q[adr])
                    p = a_world - r @ anchor
            pos.append(p)
            rot.append(r)
        xpos, xmat = jnp.stack(pos), jnp.stack(rot)
        xipos = xpos + jnp.einsum("bij,bj->bi", xmat, self.ipos)
        ximat = xmat @ self.irot
        return xpos, xmat, xipos, ximat


class Kinematics:
    """Forward kinematics quantities for one robot (vmap for a batch)."""

    def __init__(self, mj_model, foot_bodies, robot_bodies, mass: float):
        self.fk = TreeFK(mj_model)
        self.feet = np.asarray(foot_bodies)
        self.bodies = np.asarray(robot_bodies)
        self.mass = mass
        self.body_mass = np.array(mj_model.body_mass, dtype=np.float64)
        self.body_inertia = np.array(mj_model.body_inertia, dtype=np.float64)

    @classmethod
    def from_env(cls, env) -> "Kinematics":
        """For env's robot (constants in float64; results take the dtype of q)."""
        return cls(env.mj_model, env.ids.foot_bodies, M.robot_bodies(env.mj_model), env.mass)

    def _poses(self, q):
        xpos, _, xipos, ximat = self.fk(q)
        return xpos, xipos, ximat

    def feet_pos(self, q):
        """(4, 3) foot frame origins (world)."""
        return self._poses(q)[0][self.feet]

    def com(self, q):
        """(3,) centre of mass."""
        _, xipos, _ = self._poses(q)
        m = self.body_mass[self.bodies]
        return (m[:, None] * xipos[self.bodies]).sum(0) / m.sum()

    def _along(self, fn, q, v):
        """Value and derivative of fn(q) along eps -> integrate(q, v, eps) at eps = 0."""
        return jax.jvp(lambda e: fn(integrate(q, v, e)), (jnp.zeros((), q.dtype),),
                       (jnp.ones((), q.dtype),))

    def feet_vel(self, q, v):
        """(4, 3) foot velocities (world)."""
        return self._along(self.feet_pos, q, v)[1]

    def feet_jacobian(self, q):
        """(4, 3, 18) d feet_pos / d tangent: feet_vel = J @ v."""
        return jax.jacfwd(lambda d: self.feet_pos(integrate(q, d)))(jnp.zeros(18, q.dtype))

    def feet_jdot_v(self, q, v):
        """(4, 3) J_dot(q, v) v: foot acceleration at zero generalised acceleration."""
        def vel(e):
            return self._along(self.feet_pos, integrate(q, v, e), v)[1]

        return jax.jvp(vel, (jnp.zeros((), q.dtype),), (jnp.ones((), q.dtype),))[1]

    def centroidal(self, q, v):
        """CoM c (3,), CoM velocity (3,), angular momentum about the CoM / mass (3,)."""
        (xipos, ximat), (vel, dmat) = self._along(lambda x: self._poses(x)[1:], q, v)
        b = self.bodies
        m = self.body_mass[b]
        p, dp = xipos[b], vel[b]
        R, dR = ximat[b], dmat[b]
        c = (m[:, None] * p).sum(0) / m.sum()
        vc = (m[:, None] * dp).sum(0) / m.sum()
        w_hat = dR @ jnp.swapaxes(R, -1, -2)  # world angular velocity, skew
        w = jnp.stack([w_hat[:, 2, 1], w_hat[:, 0, 2], w_hat[:, 1, 0]], -1)
        inertia = self.body_inertia[b]  # principal, in the inertial frame
        i_w = jnp.einsum("bij,bj,bkj,bk->bi", R, inertia, R, w)  # R diag(I) R^T w
        k = (i_w + m[:, None] * jnp.cross(p - c, dp - vc)).sum(0)
        return c, vc, k / m.sum()

    def centroidal_state(self, q, v):
        """(9,) [c, c_dot, h] as the centroidal problem takes it."""
        return jnp.concatenate(self.centroidal(q, v))


__all__ = ["Kinematics", "TreeFK", "integrate", "difference", "quat_conj", "quat_exp",
           "quat_log", "quat_mul"]
