"""Contact plans: contact flags, footholds and swing-foot trajectories over a horizon.

Notation: N = gait.n_knots intervals, knots k = 0..N at times t_k; the first interval
is shortened so that t_1 lands on the 0.05 s grid (it is at most 0.05 s + GRID_TOL).
n_feet = 4 (FL, FR, HL, HR).

Footholds (Raibert-style with velocity feedback), for a stance that starts at t_td:
    p = hip(t_td) + 0.5 * v_des * T * stance + k_v * (v - v_des)
where hip(t_td) is the hip's ground projection at the predicted base pose (the base
follows the command: body-frame velocity and yaw rate), the hip widened by 0.04 m
outward. A stance already under way at the plan's start keeps the measured foot
position. Deviation from the public notes: the velocity feedback enters with a plus
sign (stepping further in the direction of excess velocity decelerates the robot,
as in Raibert's rule).
Swing feet move from their lift-off point to the next foothold with a quintic
time-scaling in x, y and a z bump 16 s²(1-s)² (apex = step_height at mid-swing; the
flatter 64 s³(1-s)³ left the foot 2 mm up 20 ms into the swing, and hind feet dragged).

Everything is a pure function of arrays with fixed shapes, vmappable over robots.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from centroidal.gaits import KNOT_DT, Gait
from mjx_solo import constants as C
from mjx_solo import pytree
from mjx_solo.precision import full_precision

HIP_XY = np.array([[0.1946, 0.1015], [0.1946, -0.1015], [-0.1946, 0.1015],
                   [-0.1946, -0.1015]])  # HAA joint (0.0875) + HFE offset (0.014), base frame
HIP_WIDEN = 0.04
K_VEL = 0.05
GRID_TOL = 1e-4  # s, see knot_times


@pytree.dataclass
class ContactPlan:
    t: jnp.ndarray  # (N+1,) knot times [s]
    dt: jnp.ndarray  # (N,) interval durations; dt[0] <= KNOT_DT + GRID_TOL
    contact: jnp.ndarray  # (N+1, 4) 1 in stance
    phase: jnp.ndarray  # (N+1,) gait phase in [0, 1)
    feet: jnp.ndarray  # (N+1, 4, 3) foothold (stance) or swing position (foot frame)
    base_xy: jnp.ndarray  # (N+1, 2) predicted base position under the command
    base_yaw: jnp.ndarray  # (N+1,)


def knot_times(t0, n_knots: int):
    """(N+1,) knot times: t0, then the 0.05 s grid points after t0. A t0 within
    GRID_TOL of a grid point counts as on it (a clock summed in float32 drifts off the
    grid; without this, a replan at 0.2999999 s would get a first interval of 1e-7 s)."""
    first = (jnp.floor(t0 / KNOT_DT + GRID_TOL / KNOT_DT) + 1.0) * KNOT_DT
    return jnp.concatenate([jnp.reshape(t0, (1,)),
                            first + KNOT_DT * jnp.arange(n_knots)])


def predict_base(base_xy, yaw, command, dt):
    """Base xy and yaw after dt under command (vx, vy in the body frame, yaw rate)."""
    a = 0.5 * command[2] * dt
    mid = yaw + a
    scale = dt * jnp.sinc(a / jnp.pi)  # integral of the rotating velocity, exactly
    c, s = jnp.cos(mid), jnp.sin(mid)
    v_world = jnp.stack([c * command[0] - s * command[1], s * command[0] + c * command[1]])
    return base_xy + scale[..., None] * jnp.moveaxis(v_world, 0, -1), yaw + 2 * a


def _rot(yaw, v):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def raibert_foothold(gait: Gait, t_td, t0, base_xy, yaw, command, v_meas_xy):
    """(..., 4, 2) footholds for stances starting at t_td (..., 4), one per foot."""
    xy, yw = predict_base(base_xy, yaw, command, jnp.maximum(t_td - t0, 0.0))  # (...,4,2)
    hip = jnp.asarray(HIP_XY) + jnp.array([0.0, 1.0]) * np.sign(HIP_XY[:, 1:]) * HIP_WIDEN
    v_des_world = _rot(yw, jnp.broadcast_to(command[:2], yw.shape + (2,)))
    shift = 0.5 * v_des_world * gait.period * gait.stance + K_VEL * (v_meas_xy - v_des_world)
    return xy + _rot(yw, hip) + shift


@full_precision
def contact_plan(gait: Gait, t0, base_xy, yaw, v_meas_xy, feet_now, command) -> ContactPlan:
    """Plan from time t0 with the measured base xy (2,), yaw (), horizontal base
    velocity (2,) in the world frame, foot positions feet_now (4, 3) and the command
    (3,) = (vx, vy [m/s] in the body frame, yaw rate [rad/s])."""
    n = gait.n_knots
    T, st = gait.period, gait.stance * gait.period
    t = knot_times(jnp.asarray(t0, jnp.float32), n)  # (N+1,)
    offs = jnp.asarray(gait.offsets) * T
    phi = jnp.mod(t[:, None] + offs, T)  # (N+1, 4)
    # Until its first lift-off (gait.stand_first) a foot stands where it is.
    first = jnp.asarray(gait.first_liftoff(), jnp.float32)
    standing = t[:, None] <= first + 1e-6
    stance = (phi <= st + 1e-6) | standing
    # Start of the stance containing t (stance) or of the next one (swing).
    t_td = jnp.where(stance, t[:, None] - phi, t[:, None] + T - phi)
    t_td = jnp.where(standing, t0 - 1.0, t_td)  # the standing position: feet_now
    t_lo = jnp.where(stance, t_td + st, t[:, None] - (phi - st))  # end of stance / swing start
    ground = C.FOOT_RADIUS

    def foothold(t_start):  # (N+1, 4) -> (N+1, 4, 2); stances under way keep feet_now
        pred = raibert_foothold(gait, t_start, t0, base_xy, yaw, command, v_meas_xy)
        return jnp.where((t_start <= t0 + 1e-6)[..., None], feet_now[None, :, :2], pred)

    hold = foothold(t_td)  # foothold of the current (stance) or next (swing) contact
    # the stance before the current swing (the standing position before the first one)
    prev = foothold(jnp.where(t_lo <= first + 1e-6, t0 - 1.0, t_lo - st))
    s = jnp.clip((t[:, None] - t_lo) / jnp.maximum(T - st, 1e-6), 0.0, 1.0)
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    swing_xy = prev + blend[..., None] * (hold - prev)
    bump = 16 * s**2 * (1 - s) ** 2 * gait.step_height
    xy = jnp.where(stance[..., None], hold, swing_xy)
    z = ground + jnp.where(stance, 0.0, bump)
    base, yw = predict_base(jnp.broadcast_to(base_xy, (n + 1, 2)),
                            jnp.broadcast_to(yaw, (n + 1,)), command, t - t0)
    return ContactPlan(t=t, dt=jnp.diff(t), contact=stance.astype(jnp.float32),
                       phase=jnp.mod(t, T) / T,
                       feet=jnp.concatenate([xy, z[..., None]], -1), base_xy=base,
                       base_yaw=yw)
