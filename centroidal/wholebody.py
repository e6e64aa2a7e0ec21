"""The kinematic OCP of eq. 2: whole-body motion that realises the centroidal plan.

Notation: T = gait.n_kinematic_knots intervals on the centroidal knot grid (the first
T intervals of the centroidal plan); state x = [q (19), v (18)] (37,), tangent (36,);
control u = generalised acceleration a (18,). Dynamics (semi-implicit Euler on SE(3),
as Crocoddyl's Euler action models):
    v_{k+1} = v_k + a_k dt_k,   q_{k+1} = q_k (+) v_{k+1} dt_k.
(With explicit Euler, q_{k+1} = q_k (+) v_k dt_k, knot k+1's configuration does not
depend on a_k: a foot lifting off at knot k could not leave the ground before knot
k+2, 0.1 s late; in closed loop the swing feet dragged along the floor.)
Residuals (weights named in KinematicWeights, starting from the public trot values):
    CoM - c_plan, [CoM velocity, h] - plan (centroidal tracking),
    feet - planned feet (stance: footholds, swing: swing trajectories),
    posture: difference(q_nom, q) and v (base height, orientation, joints),
    control: a.
Solved by Gauss-Newton iLQR (ilqr.py) from the current measured state.

Kinematics by TreeFK (kinematics.py): one solve (trot from q0, 4 iterations) compiles
in 15.9 s and runs in 17.8 ms on a 2-core AMD EPYC (2026-12-17; through mjx.kinematics
it once took 70 s and 35 ms on another 2-core CPU).
Weights: the public trot vectors (state [0, 0, 10, 1000 x3, 1 x12 | 0 x3, 100 x3,
0.5 x12], control [0, 0, 1000, 500 x3, 1 x12]) times the public regularisation weights
5e-2 (state) and 1e-5 (control), which scale those vectors as a whole. An earlier
version used the vectors as absolute weights (20x the posture cost and 1e5x the
acceleration cost against foot tracking 1e4 and momentum 500). Then the plan could
not decelerate the base: base angular accelerations cost 500 per (rad/s^2)^2, so every
plan coasted at the measured roll rate over its 0.25 s horizon (e.g. +34 deg of roll
planned in 0.25 s from 2.8 deg) and the joint PD followed it; the closed-loop trot at
0.5 m/s rolled +-15-18 deg every half period (30 deg is a fall), ran at 0.434 m/s, and
survived 56% of 10 s episodes from perturbed starts (NVIDIA H200, 87 starts). With the
public scaling (CPU, 10 s from q0): roll +-5.9 deg, pitch -4.3 to -6.0 deg, 0.467 m/s,
base height 0.214-0.225 m, a steady limit cycle (acc_base_ang 500 -> 5 alone: +-10 deg).
Jump: the same scaled weights with foot weight 1e5. In place it jumps periodically for
10 s (base 0.20-0.29 m) and at 0.3 m/s runs at 0.288 m/s (CPU, 10 s from q0); on the
unscaled weights with the two changes below it fell at 9.86 s and 1.82 s. Its vertical
acceleration weight is the scaled public 0.01, the value the change below had reached.
History, measured on the unscaled weights:
Jump: base vertical acceleration weight 1000 -> 0.01 (default_weights). At 1000 the
push-off's vertical acceleration (about 20 m/s^2) costs 4e5 per knot against 500 for
missing the planned CoM velocity by 1 m/s: from standing at t = 0.5 s the centroidal
plan asked for a take-off CoM velocity of 1.16 m/s and the kinematic plan kept the
base at vz = 0.00 (1: 0.68, 0.01: 1.06 m/s). In closed loop the joint PD then pulled
the legs back to the unextended plan (0.26 rad error, half the feedforward torque
cancelled): the robot left the ground at 0.52 m/s instead of 1.16 and fell.
Jump: foot weight 1e4 -> 1e5. With semi-implicit Euler on 0.05 s knots, the knot
velocity of the push-off's last stance interval (1.1 m/s) times dt overstates the
base displacement (true mean about 0.75 m/s): at 1e4 the plan lifted its stance feet
about 3 cm by the lift-off knot and extended the joints at half the measured rate
(knee 4.0 against 8.6 rad/s), and the joint PD braked the push-off. Take-off in
closed loop: 0.79 m/s at 1e4, 0.89 at 1e5, 0.94 at 1e6 (planned 1.12).
Jump: knee_limit 0 -> 1e3 (2026-12-17, with the expert's push_off "feedforward", which
lets the legs extend almost fully at take-off: knees at -0.8 rad from -1.35). Without
it the plans in flight flipped knees through straight (FL -1.1 -> +1.5 rad, HR +1.35
-> -1.5 rad within 0.1 s, torques saturated) and every one of 8 sampled starts fell
after its first jump; with it 4 of 8 ran 10 s at 0.3 m/s, with 1e4 none did (CPU).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from centroidal import ilqr
from centroidal import kinematics as K
from mjx_solo import pytree

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class KinematicWeights:
    """Defaults: the public trot vectors x 5e-2 (state) and x 1e-5 (control)."""

    base_pos: Vec3 = (0.0, 0.0, 0.5)
    base_ori: Vec3 = (50.0, 50.0, 50.0)
    joints: float = 0.05
    base_lin_vel: Vec3 = (0.0, 0.0, 0.0)
    base_ang_vel: Vec3 = (5.0, 5.0, 5.0)
    joint_vel: float = 0.025
    acc_base_lin: Vec3 = (0.0, 0.0, 0.01)
    acc_base_ang: Vec3 = (0.005, 0.005, 0.005)
    acc_joints: float = 1e-5
    foot: float = 1e4
    com: float = 0.0
    momentum: float = 500.0
    terminal_scale: float = 10.0
    knee_limit: float = 0.0  # on each knee bent less than knee_margin (either way: flip)
    knee_margin: float = 0.3  # rad

    def posture(self) -> np.ndarray:
        return np.array(self.base_pos + self.base_ori + (self.joints,) * 12
                        + self.base_lin_vel + self.base_ang_vel + (self.joint_vel,) * 12)

    def control(self) -> np.ndarray:
        return np.array(self.acc_base_lin + self.acc_base_ang + (self.acc_joints,) * 12)


_JUMP = KinematicWeights(foot=1e5, knee_limit=1e3)
_GAIT_WEIGHTS = {"jump": _JUMP}


def default_weights(gait: str) -> KinematicWeights:
    """The gait's kinematic weights (the scaled public trot values; jump: foot 1e5)."""
    return _GAIT_WEIGHTS.get(gait, KinematicWeights())


@pytree.dataclass
class KinematicRefs:
    """References over the kinematic horizon (T+1 knots, the last is terminal)."""

    com: jnp.ndarray  # (T+1, 3)
    com_vel: jnp.ndarray  # (T+1, 3)
    h: jnp.ndarray  # (T+1, 3) angular momentum / mass
    feet: jnp.ndarray  # (T+1, 4, 3)
    q_nom: jnp.ndarray  # (T+1, 19) posture reference
    dt: jnp.ndarray  # (T,)


def _integrate(x, dx):
    return jnp.concatenate([K.integrate(x[:19], dx[:18]), x[19:] + dx[18:]])


def _difference(x, y):
    return jnp.concatenate([K.difference(x[:19], y[:19]), y[19:] - x[19:]])


KNEES = np.array([9, 12, 15, 18])  # knee rows of q: FL, FR, HL, HR
KNEE_SIGN = np.array([1.0, 1.0, -1.0, -1.0])  # front knees bend negative, hind positive


def knee_violation(q, margin):
    """(4,) how far each knee is from being bent by at least margin on its own side
    [rad]; 0 when it is."""
    return jnp.maximum(jnp.asarray(KNEE_SIGN, q.dtype) * q[KNEES] + margin, 0.0)


def make_problem(kin: K.Kinematics, w: KinematicWeights) -> ilqr.ILQRProblem:
    sw_post = jnp.sqrt(jnp.asarray(w.posture()))
    sw_u = jnp.sqrt(jnp.asarray(w.control()))

    def dynamics(x, a, k, p: KinematicRefs):
        dt = p.dt[k]
        v1 = x[19:] + a * dt
        return jnp.concatenate([K.integrate(x[:19], v1 * dt), v1])

    def state_res(x, k, p: KinematicRefs):
        q, v = x[:19], x[19:]
        c, vc, h = kin.centroidal(q, v)
        feet = kin.feet_pos(q)
        post = jnp.concatenate([K.difference(p.q_nom[k], q), v])
        knee = [jnp.sqrt(w.knee_limit) * knee_violation(q, w.knee_margin)] if w.knee_limit else []
        return jnp.concatenate([
            jnp.sqrt(w.com) * (c - p.com[k]),
            jnp.sqrt(w.momentum) * jnp.concatenate([vc - p.com_vel[k], h - p.h[k]]),
            jnp.sqrt(w.foot) * (feet - p.feet[k]).reshape(-1),
            sw_post * post, *knee])

    def residual(x, a, k, p):  # k = T is the terminal knot (a = 0 there)
        last = k == p.dt.shape[0]
        scale = jnp.where(last, jnp.sqrt(w.terminal_scale), 1.0)
        return jnp.concatenate([scale * state_res(x, k, p), jnp.where(last, 0.0, 1.0) * sw_u * a])

    return ilqr.ILQRProblem(dynamics=dynamics, residual=residual, terminal_residual=None,
                            integrate=_integrate, difference=_difference)


def refs_from_plan(centroidal_x, feet, dt, q_nom, n: int) -> KinematicRefs:
    """The first n intervals of a centroidal solution x (N+1, 9) and its plan's feet
    (N+1, 4, 3), dt (N,); q_nom (19,) or (N+1, 19) the posture reference."""
    q_nom = jnp.broadcast_to(q_nom, (centroidal_x.shape[0], 19))
    return KinematicRefs(com=centroidal_x[: n + 1, :3], com_vel=centroidal_x[: n + 1, 3:6],
                         h=centroidal_x[: n + 1, 6:9], feet=feet[: n + 1], q_nom=q_nom[: n + 1],
                         dt=dt[:n])
