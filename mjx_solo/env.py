"""A pure-functional batched Solo12 environment on MJX.

    env = SoloEnv()                       # static: models, ids, configs
    s = env.reset(rng)                    # EnvState pytree (one robot)
    s = env.step(s, tau)                  # tau (12,) joint torques, one 1 kHz step
    env.measure(s) -> (33,), env.state_vector(s) -> (43,), env.failure(s) -> bool

Every method is pure in its array arguments, so jax.vmap / jax.jit / lax.scan apply
directly; the SoloEnv object itself is static configuration (a closure constant).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_solo import constants as C
from mjx_solo import model as M
from mjx_solo import pytree
from mjx_solo import sensors as S
from mjx_solo.precision import full_precision
from mjx_solo.validate import check_array

# reset's forward pass, compiled once per shapes: called eagerly (a reset outside jit)
# it was dispatched op by op, 49 s the first time and 5 s every time after on a 2-core
# CPU (measured); under an outer jit or vmap it is traced into the caller as before.
_forward = jax.jit(mjx.forward)

N_STATE = 43  # see state_vector
# Layout version of state_vector: 1 had the full base quaternion, 2 (2026-12-17) the
# quaternion without its yaw. Datasets and trained networks record it.
STATE_VERSION = 2


@dataclass(frozen=True)
class FailureConfig:
    min_height: float = 0.15  # m, base height below which the robot has fallen
    max_height: float = 1.0
    max_tilt_deg: float = 30.0  # angle between base z axis and world z
    body_contact: bool = True  # any non-foot primitive touching the floor fails


@dataclass(frozen=True)
class EnvConfig:
    model: M.ModelConfig = field(default_factory=M.ModelConfig)
    noise: S.NoiseConfig = field(default_factory=S.NoiseConfig)
    failure: FailureConfig = field(default_factory=FailureConfig)
    reset_joint_noise: float = 0.05  # rad, uniform half-width for sampled resets
    reset_height_noise: float = 0.01  # m, upward only (never starts in the floor)


@pytree.dataclass
class Push:
    """External wrench on the base CoM, world frame, active on [t_start, t_end)."""

    wrench: jax.Array  # (6,) force [N], torque [N·m]
    t_start: jax.Array  # ()
    t_end: jax.Array  # ()

    @staticmethod
    def none() -> Push:
        return Push(jnp.zeros(6), jnp.array(jnp.inf), jnp.array(jnp.inf))


@pytree.dataclass
class EnvState:
    data: mjx.Data
    sensors: S.SensorState
    push: Push
    t: jax.Array  # () time since reset [s]


def pd_torque(q_des, v_des, q, v, kp, kd):
    """Joint PD torque kp (q_des - q) + kd (v_des - v); all (..., 12), gains broadcast."""
    return kp * (q_des - q) + kd * (v_des - v)


def quat_yaw(q: jax.Array) -> jax.Array:
    """() heading angle (rotation about world z) of a (4,) wxyz unit quaternion."""
    w, x, y, z = q
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_without_yaw(q: jax.Array) -> jax.Array:
    """(4,) wxyz unit quaternion q with its heading removed: R_z(yaw)^T R (roll and
    pitch only, yaw as in quat_yaw), sign chosen with w >= 0."""
    half = 0.5 * quat_yaw(q)
    c, s = jnp.cos(half), jnp.sin(half)
    w, x, y, z = q
    r = jnp.stack([c * w + s * z, c * x + s * y, c * y - s * x, c * z - s * w])
    return jnp.where(r[0] < 0, -r, r)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """(4,) wxyz unit quaternion -> (3, 3) rotation matrix."""
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@full_precision
def base_velocity_from_qv(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """(6,) base linear and angular velocity in the base frame from qpos (19,), qvel (18,)."""
    return jnp.concatenate([quat_to_mat(qpos[3:7]).T @ qvel[0:3], qvel[3:6]])


@full_precision
def state_from_qv(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """(35,) the components of SoloEnv.state_vector that qpos (19,) and qvel (18,) give
    alone, all but the feet: [0] height, [1:5] orientation without yaw, [5:11] base
    linear (base frame) and angular velocity, [11:23] joint positions, [23:35] joint
    velocities."""
    return jnp.concatenate([qpos[2:3], quat_without_yaw(qpos[3:7]),
                            base_velocity_from_qv(qpos, qvel), qpos[7:], qvel[6:]])


class SoloEnv:
    """Static part of the environment: MuJoCo/MJX models, ids and configuration."""

    def __init__(self, config: EnvConfig = EnvConfig()):
        config.model.validate()
        config.noise.validate()
        if not config.failure.min_height < config.failure.max_height:
            raise ValueError("FailureConfig needs min_height < max_height")
        self.config = config
        self.mj_model = M.load_model(config.model)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.ids = M.resolve_ids(self.mj_model)
        self.q0 = M.q0(self.mj_model)
        self.dt = float(self.mj_model.opt.timestep)
        self.mass = M.total_mass(self.mj_model)
        self.torque_limit = config.model.torque_limit
        self._foot_bodies = jnp.array(self.ids.foot_bodies)
        self._foot_geoms = jnp.array(self.ids.foot_geoms)
        self._body_geoms = jnp.array(self.ids.body_contact_geoms)
        self._data0 = mjx.make_data(self.mj_model)

    # ------------------------------------------------------------------ reset
    @full_precision
    def reset(self, rng: jax.Array, q: jax.Array | None = None,
              v: jax.Array | None = None, push: Push | None = None,
              tau: jax.Array | None = None) -> EnvState:
        """State at q (19,), v (18,); if q is None a pose near q0 is sampled. tau (12,):
        the joint torques acting just before the start (clipped to the limit), which the
        first measurement's accelerometer feels (its reading is the acceleration of the
        state's forward pass). None: zero torques, a robot gone limp: in stance that reads
        nearly free fall (|acc| ~0.1-1 m/s² on trot starts, against ~9 one step later)."""
        k_q, k_h, k_s = jax.random.split(rng, 3)
        if q is None:
            cfg = self.config
            dq = jax.random.uniform(k_q, (12,), minval=-1, maxval=1) * cfg.reset_joint_noise
            q = jnp.asarray(self.q0).at[7:].add(dq)
            q = q.at[2].add(jax.random.uniform(k_h) * cfg.reset_height_noise)
        else:
            q = check_array("q", q, (C.NQ,))
            q = q.at[3:7].set(q[3:7] / jnp.linalg.norm(q[3:7]))
        v = jnp.zeros(C.NV) if v is None else check_array("v", v, (C.NV,))
        ctrl = jnp.zeros(C.NU) if tau is None else jnp.clip(
            check_array("tau", tau, (C.NU,)), -self.torque_limit, self.torque_limit)
        data = self._data0.replace(qpos=q.astype(jnp.float32), qvel=v.astype(jnp.float32),
                                   ctrl=ctrl.astype(jnp.float32))
        data = _forward(self.mjx_model, data)
        return EnvState(data=data, sensors=S.init_sensors(self.config.noise, k_s),
                        push=Push.none() if push is None else push,
                        t=jnp.zeros(()))

    # ------------------------------------------------------------------- step
    @full_precision
    def step(self, state: EnvState, tau: jax.Array) -> EnvState:
        """One 1 ms physics step with joint torques tau (12,), clipped to the limit."""
        tau = check_array("tau", tau, (C.NU,))
        tau = jnp.clip(tau, -self.torque_limit, self.torque_limit)
        p = state.push
        active = (state.t >= p.t_start) & (state.t < p.t_end)
        xfrc = jnp.zeros_like(state.data.xfrc_applied)
        xfrc = xfrc.at[self.ids.base_body].set(jnp.where(active, p.wrench, 0.0))
        data = state.data.replace(ctrl=tau, xfrc_applied=xfrc)
        data = mjx.step(self.mjx_model, data)
        # t = (steps + 1) dt, re-quantised every step: a float32 sum of 0.001 drifts by
        # milliseconds over 10 s, enough to move replans off the 0.05 s knot grid.
        return state.replace(data=data, t=(jnp.round(state.t / self.dt) + 1.0) * self.dt)

    def with_push(self, state: EnvState, wrench, t_start, duration) -> EnvState:
        """Schedule a push: wrench (6,) on the base for duration seconds from t_start."""
        wrench = check_array("wrench", wrench, (6,))
        t0 = jnp.asarray(t_start, jnp.float32)
        return state.replace(push=Push(wrench, t0, t0 + duration))

    # ----------------------------------------------------------- observations
    def clean_measurement(self, state: EnvState) -> jax.Array:
        """(30,) noise-free raw channels [acc, gyro, q_joints, v_joints] (sensors.py)."""
        d = state.data
        acc = d.sensordata[self.ids.acc_adr:self.ids.acc_adr + 3]
        return jnp.concatenate([acc, d.qvel[3:6], d.qpos[7:], d.qvel[6:]])

    def measure(self, state: EnvState) -> tuple[jax.Array, EnvState]:
        """Noisy (33,) measurement (sensors.py: the raw channels and the attitude filter's
        up vector) and the state with its noise key and filter advanced."""
        noisy, sensors = S.measure(self.config.noise, state.sensors,
                                   self.clean_measurement(state), state.t)
        return noisy, state.replace(sensors=sensors)

    def foot_positions(self, state: EnvState) -> jax.Array:
        """(4, 3) world positions of the foot frames (sphere centres)."""
        return state.data.xpos[self._foot_bodies]

    def base_velocity_local(self, state: EnvState) -> jax.Array:
        """(6,) base linear and angular velocity in the base frame."""
        return base_velocity_from_qv(state.data.qpos, state.data.qvel)

    @full_precision
    def state_vector(self, state: EnvState) -> jax.Array:
        """(43,) state of the paper's section 3.3 (the phase comes from the caller).

        [0]      base height
        [1:5]    base orientation without its heading, quaternion wxyz (quat_without_yaw:
                 roll and pitch). Like the horizontal position, the yaw is not observable
                 from the IMU and encoders (it drifts, paper section 4.2) and not needed on
                 flat ground, where commands and the feet below are in the heading frame.
                 With the full quaternion the estimator's yaw error (0.008 in qz, 1.6 std
                 of the training data) was the largest term of its test loss (jump, CPU).
        [5:11]   base linear and angular velocity, base frame
        [11:23]  joint positions, [23:35] joint velocities
        [35:43]  feet minus base, horizontal (x, y) per foot, in the heading frame
                 (world frame rotated by the base yaw)
        """
        d = state.data
        yaw = quat_yaw(d.qpos[3:7])
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        rel = self.foot_positions(state)[:, :2] - d.qpos[None, 0:2]
        rel_h = jnp.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)
        return jnp.concatenate([state_from_qv(d.qpos, d.qvel), rel_h.reshape(-1)])

    # ---------------------------------------------------------------- contact
    def _contact_active(self, state: EnvState, geom_ids: jax.Array) -> jax.Array:
        con = state.data._impl.contact
        hit = (con.geom[:, :, None] == geom_ids[None, None, :]).any(1)  # (ncon, n)
        return (hit & (con.dist[:, None] < 0)).any(0)

    def foot_contacts(self, state: EnvState) -> jax.Array:
        """(4,) bool: foot sphere penetrating the floor."""
        return self._contact_active(state, self._foot_geoms)

    def body_contact(self, state: EnvState) -> jax.Array:
        """() bool: a non-foot primitive (base box, upper-leg capsule) touches the floor."""
        return self._contact_active(state, self._body_geoms).any()

    def upright(self, state: EnvState) -> jax.Array:
        """() cosine of the angle between the base z axis and world z."""
        return quat_to_mat(state.data.qpos[3:7])[2, 2]

    def failure(self, state: EnvState) -> jax.Array:
        """() bool: fallen (height, tilt, body contact) or non-finite state."""
        f = self.config.failure
        d = state.data
        z = d.qpos[2]
        up = self.upright(state)
        bad = (z < f.min_height) | (z > f.max_height)
        bad |= up < np.cos(np.deg2rad(f.max_tilt_deg))
        if f.body_contact:
            bad |= self.body_contact(state)
        finite = jnp.isfinite(d.qpos).all() & jnp.isfinite(d.qvel).all()
        return bad | ~finite
