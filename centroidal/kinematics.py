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
from mjx_solo.precision import full_precision


def quat_mul(a, b):
    """Hamilton product of (4,) wxyz quaternions, in vector form (w1 w2 - v1.v2,
    w1 v2 + w2 v1 + v1 x v2): a few array operations rather than 28 scalar ones, which
    keeps the traced graphs of the solvers' derivatives small. Elementwise products and
    sums only (no dot): the same round-off whatever the batch shape."""
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return jnp.concatenate([(w1 * w2 - jnp.sum(v1 * v2))[None],
                            w1 * v2 + w2 * v1 + jnp.cross(v1, v2)])


def quat_to_mat(q):
    """(4,) wxyz unit quaternion -> (3, 3) rotation matrix, in vector form:
    R = (w^2 - |v|^2) I + 2 v v^T + 2 w [v]x (elementwise products and sums only).
    A twin of mjx_solo.env.quat_to_mat (scalar form), which the environment keeps
    unchanged: switching it was not run through the whole suite."""
    w, v = q[0], q[1:]
    eye = jnp.eye(3, dtype=q.dtype)
    vx = jnp.cross(v, eye).T  # [v]x: its column i is v x e_i
    return (w * w - jnp.sum(v * v)) * eye + 2.0 * v[:, None] * v[None, :] + 2.0 * w * vx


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


def _mv(R, p):
    """R (..., 3, 3) @ p (..., 3) as an elementwise product and sum (no dot: the same
    round-off whatever the batch shape, so sharded and unsharded programs agree)."""
    return (R * p[..., None, :]).sum(-1)


def _mm(A, B):
    """A (..., 3, 3) @ B (..., 3, 3), elementwise like _mv."""
    return (A[..., :, :, None] * B[..., None, :, :]).sum(-2)


def _vee(W):
    """(..., 3) vector of (..., 3, 3) skew-symmetric matrices."""
    return jnp.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1)


def _skew(a):
    a = np.asarray(a, dtype=np.float64)
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


class TreeFK:
    """Forward kinematics of a MuJoCo kinematic tree of free and hinge joints, written
    out one tree depth at a time: all bodies of a depth (Solo12's four legs) are posed
    together by (n, 3, 3) products from their parents'. A far smaller graph than
    mjx.kinematics (or a loop over bodies), so its derivatives trace and compile fast.
    Each body has at most one joint: a free joint (a child of the world) or a hinge."""

    def __init__(self, mj_model):
        m = mj_model
        self.nbody = m.nbody
        self.parent = np.array(m.body_parentid, dtype=np.int64)
        pos = np.array(m.body_pos, dtype=np.float64)
        rot = np.zeros((m.nbody, 3, 3))
        for b in range(m.nbody):
            mujoco.mju_quat2Mat(rot[b].reshape(-1), m.body_quat[b])
        depth = np.zeros(m.nbody, dtype=np.int64)
        for b in range(1, m.nbody):
            depth[b] = depth[self.parent[b]] + 1
        self.free = []  # (body, qpos address) of free joints
        adr = np.full(m.nbody, -1, dtype=np.int64)  # hinge qpos address per body
        axis, anchor = np.zeros((m.nbody, 3)), np.zeros((m.nbody, 3))
        for b in range(1, m.nbody):
            if m.body_jntnum[b] > 1:
                raise ValueError(f"TreeFK supports one joint per body, body {b} has "
                                 f"{m.body_jntnum[b]}")
            if m.body_jntnum[b] == 0:
                continue
            j = int(m.body_jntadr[b])
            kind = int(m.jnt_type[j])
            if kind == mujoco.mjtJoint.mjJNT_FREE:
                if self.parent[b] != 0:
                    raise ValueError("TreeFK: a free joint must belong to a child of world")
                self.free.append((b, int(m.jnt_qposadr[j])))
            elif kind == mujoco.mjtJoint.mjJNT_HINGE:
                adr[b] = int(m.jnt_qposadr[j])
                axis[b], anchor[b] = m.jnt_axis[j], m.jnt_pos[j]
            else:
                raise ValueError(f"TreeFK supports free and hinge joints, body {b} has "
                                 f"joint type {kind}")
        free_bodies = {b for b, _ in self.free}
        # per depth: bodies, parents, fixed offsets, hinge data (jointless: angle 0)
        self.levels = []
        for d in range(1, int(depth.max()) + 1 if m.nbody > 1 else 1):
            bodies = np.array([b for b in range(1, m.nbody)
                               if depth[b] == d and b not in free_bodies], dtype=np.int64)
            if len(bodies) == 0:
                continue
            K = np.stack([_skew(axis[b]) for b in bodies])
            self.levels.append(dict(bodies=bodies, parent=self.parent[bodies],
                                    pos=pos[bodies], rot=rot[bodies], K=K, K2=K @ K,
                                    hinge=adr[bodies] >= 0, adr=np.maximum(adr[bodies], 0),
                                    anchor=anchor[bodies]))
        self.ipos = np.array(m.body_ipos, dtype=np.float64)
        self.irot = np.zeros((m.nbody, 3, 3))
        for b in range(m.nbody):
            mujoco.mju_quat2Mat(self.irot[b].reshape(-1), m.body_iquat[b])
        # a body posed later than its parent: the depth order guarantees it
        order = np.concatenate([[0], [b for b, _ in self.free]]
                               + [lv["bodies"] for lv in self.levels]).astype(np.int64)
        self.inverse_order = np.argsort(order)
        for lv in self.levels:  # where each parent sits in the order
            lv["parent_slot"] = self.inverse_order[lv["parent"]]

    @full_precision
    def __call__(self, q):
        """Body frames xpos (nbody, 3), xmat (nbody, 3, 3), and inertial frames xipos
        (nbody, 3), ximat (nbody, 3, 3), as mj_kinematics writes them."""
        dt = q.dtype
        pos = [jnp.zeros((1, 3), dt)]  # in pose order: world, free bodies, then by depth
        rot = [jnp.eye(3, dtype=dt)[None]]
        for b, adr in self.free:
            pos.append(q[None, adr:adr + 3])
            rot.append(quat_to_mat(q[adr + 3:adr + 7])[None])
        for lv in self.levels:
            p_all, r_all = jnp.concatenate(pos), jnp.concatenate(rot)
            p_par, r_par = p_all[lv["parent_slot"]], r_all[lv["parent_slot"]]
            p = p_par + _mv(r_par, jnp.asarray(lv["pos"], dt))
            r = _mm(r_par, jnp.asarray(lv["rot"], dt))
            theta = jnp.where(lv["hinge"], q[lv["adr"]], 0.0)[:, None, None]
            rj = (jnp.eye(3, dtype=dt) + jnp.sin(theta) * lv["K"].astype(dt)
                  + (1 - jnp.cos(theta)) * lv["K2"].astype(dt))
            anchor = jnp.asarray(lv["anchor"], dt)
            a_world = p + _mv(r, anchor)
            r = _mm(r, rj)
            pos.append(a_world - _mv(r, anchor))
            rot.append(r)
        xpos = jnp.concatenate(pos)[self.inverse_order]
        xmat = jnp.concatenate(rot)[self.inverse_order]
        xipos = xpos + _mv(xmat, jnp.asarray(self.ipos, dt))
        ximat = _mm(xmat, jnp.asarray(self.irot, dt))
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
        self.armature = np.array(mj_model.dof_armature, dtype=np.float64)
        self.damping = np.array(mj_model.dof_damping, dtype=np.float64)
        self.gravity = np.array(mj_model.opt.gravity, dtype=np.float64)

    @classmethod
    def from_env(cls, env) -> "Kinematics":
        """For env's robot (constants in float64; results take the dtype of q)."""
        return cls(env.mj_model, env.ids.foot_bodies, M.robot_bodies(env.mj_model), env.mass)

    def _poses(self, q):
        xpos, _, xipos, ximat = self.fk(q)
        return xpos, xipos, ximat

    @full_precision
    def feet_pos(self, q):
        """(4, 3) foot frame origins (world)."""
        return self._poses(q)[0][self.feet]

    @full_precision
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

    @full_precision
    def feet_jacobian(self, q):
        """(4, 3, 18) d feet_pos / d tangent: feet_vel = J @ v."""
        return jax.jacfwd(lambda d: self.feet_pos(integrate(q, d)))(jnp.zeros(18, q.dtype))

    @full_precision
    def feet_jdot_v(self, q, v):
        """(4, 3) J_dot(q, v) v: foot acceleration at zero generalised acceleration."""
        def vel(e):
            return self._along(self.feet_pos, integrate(q, v, e), v)[1]

        return jax.jvp(vel, (jnp.zeros((), q.dtype),), (jnp.ones((), q.dtype),))[1]

    @full_precision
    def dynamics(self, q, v):
        """Rigid-body dynamics at (q, v) for a model without contacts, from TreeFK:
        M (18, 18) with the rotor armature (mj_fullM), bias (18,) = C(q, v) v + g(q) +
        damping v (so M a + bias is mj_inverse's qfrc_inverse), and the feet's Jacobian
        (4, 3, 18) and J_dot v (4, 3). Newton-Euler per body projected through the body
        Jacobians: M = sum_b m J_p^T J_p + J_w^T I_w J_w, bias = sum_b J_p^T m (a0 - g)
        + J_w^T (I_w alpha0 + w x I_w w), with (a0, alpha0) the body accelerations at
        zero generalised acceleration (second derivatives of TreeFK along q (+) v e).
        A much smaller graph than mjx.inverse + mjx.full_m, and no sparse indexing."""
        dt = q.dtype
        b = self.bodies

        def poses(x):
            xpos, _, xipos, ximat = self.fk(x)
            return xpos[self.feet], xipos[b], ximat[b]

        zero, one = jnp.zeros((), dt), jnp.ones((), dt)

        def along(e):
            return jax.jvp(lambda s: poses(integrate(q, v, s)), (e,), (one,))

        ((_, p, R), (_, dp, dR)), (_, (jdv, ddp, ddR)) = jax.jvp(along, (zero,), (one,))
        jf, jp, jr = jax.jacfwd(lambda d: poses(integrate(q, d)))(jnp.zeros(18, dt))
        Rt = jnp.swapaxes(R, -1, -2)
        w = _vee(_mm(dR, Rt))  # (nb, 3) world angular velocities
        alpha = _vee(_mm(ddR, Rt) + _mm(dR, jnp.swapaxes(dR, -1, -2)))  # d/dt (R_dot R^T)
        jw = jnp.swapaxes(_vee(_mm(jnp.moveaxis(jr, -1, 1), Rt[:, None])), 1, 2)  # (nb, 3, 18)
        m = jnp.asarray(self.body_mass[b], dt)
        iw = _mm(R * jnp.asarray(self.body_inertia[b], dt)[:, None, :], Rt)  # R diag(I) R^T
        mass = (jnp.einsum("b,bki,bkj->ij", m, jp, jp) + jnp.einsum("bki,bkl,blj->ij", jw, iw, jw)
                + jnp.diag(jnp.asarray(self.armature, dt)))
        force = m[:, None] * (ddp - jnp.asarray(self.gravity, dt))
        torque = _mv(iw, alpha) + jnp.cross(w, _mv(iw, w))
        bias = (jnp.einsum("bki,bk->i", jp, force) + jnp.einsum("bki,bk->i", jw, torque)
                + jnp.asarray(self.damping, dt) * v)
        return mass, bias, jf, jdv

    @full_precision
    def centroidal(self, q, v):
        """CoM c (3,), CoM velocity (3,), angular momentum about the CoM / mass (3,)."""
        (xipos, ximat), (vel, dmat) = self._along(lambda x: self._poses(x)[1:], q, v)
        b = self.bodies
        m = self.body_mass[b]
        p, dp = xipos[b], vel[b]
        R, dR = ximat[b], dmat[b]
        c = (m[:, None] * p).sum(0) / m.sum()
        vc = (m[:, None] * dp).sum(0) / m.sum()
        w = _vee(dR @ jnp.swapaxes(R, -1, -2))  # world angular velocities
        inertia = self.body_inertia[b]  # principal, in the inertial frame
        i_w = jnp.einsum("bij,bj,bkj,bk->bi", R, inertia, R, w)  # R diag(I) R^T w
        k = (i_w + m[:, None] * jnp.cross(p - c, dp - vc)).sum(0)
        return c, vc, k / m.sum()

    def centroidal_state(self, q, v):
        """(9,) [c, c_dot, h] as the centroidal problem takes it."""
        return jnp.concatenate(self.centroidal(q, v))


__all__ = ["Kinematics", "TreeFK", "integrate", "difference", "quat_conj", "quat_exp",
           "quat_log", "quat_mul"]
