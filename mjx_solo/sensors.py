"""Proprioceptive measurements of Solo12 and their noise model.

Measurement vector (33,) in this order, all in the base (IMU) frame:
  acc (3)   IMU specific force [m/s²], averaged over the last 1 ms step (+g at rest)
  gyro (3)  IMU angular velocity [rad/s]
  q (12)    joint encoder positions [rad]
  v (12)    joint velocities [rad/s]
  up (3)    the IMU's attitude output: the world's up direction in the base frame, from a
            complementary filter of the (noisy) gyro and accelerometer above
            (attitude_update). It adds no sensor: every bit of it comes from the first six
            channels, as an IMU's onboard attitude filter (the VN-100 has one) or a few
            lines in the robot's driver would compute it. It holds what a short history
            of the raw channels cannot: the roll and pitch are the integral of the gyro
            since the start, corrected over seconds by the mean specific force, which
            over a gait cycle points up (the feet carry the weight).
The first 30 (N_RAW) are the paper's sensor space; noise and bias apply to them, the
filter runs on their noisy values.

The filter, per measurement (dt since the last one; none at the first):
    predict  u <- normalize(u - dt (gyro x u))          (a world-fixed vector, base frame)
    correct  u <- normalize(u + k (acc / |acc| - u)),   k = w / max(min(W, tau / dt_imu), eps)
with w = exp(-((|acc| - g) / (gate g))² / 2) the accelerometer's weight (near 0 in
flight and at impacts, where the specific force is not the weight) and W the sum of the
weights so far: until W reaches tau / dt_imu samples the correction is the weighted
running mean of the accelerometer's directions (carried along by the gyro), so the first
reading already gives the tilt; after it, forgetting with time constant tau.

Noise magnitudes (defaults of NoiseConfig) come from Solo12's sensors:
  * IMU: VectorNav VN-100 (Solo's IMU). Datasheet noise densities: accelerometer
    0.14 mg/√Hz, gyro 0.0035 °/s/√Hz. Sampled at 1 kHz (500 Hz bandwidth) the white
    noise std is density·√500: acc 0.14e-3·9.81·22.4 = 0.031 m/s², gyro
    0.0035·π/180·22.4 = 1.4e-3 rad/s. The datasheet gives in-run bias stability only
    (0.04 mg, 10 °/h); the per-episode (turn-on) bias after calibration is taken as
    2 mg = 0.02 m/s² and 0.1 °/s = 1.7e-3 rad/s, typical of calibrated MEMS IMUs.
  * Encoders: optical, 5000 lines x 4 (quadrature) per motor turn, gear 9:
    2π/180000 = 3.5e-5 rad per count; quantisation std = count/√12 = 1.0e-5 rad.
    Joint velocity by first difference at 1 kHz: √2·1.0e-5/1e-3 = 0.014 rad/s.
    Encoders are indexed at start-up, so no per-episode joint bias by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from mjx_solo import pytree
from mjx_solo.constants import GRAVITY

N_RAW = 30  # the paper's channels: accelerometer, gyro, encoders
N_MEAS = N_RAW + 3  # and the attitude filter's up vector
MEAS_SLICES = {"acc": slice(0, 3), "gyro": slice(3, 6), "q": slice(6, 18),
               "v": slice(18, 30), "up": slice(30, 33)}


@dataclass(frozen=True)
class NoiseConfig:
    """Std of white noise (per sample) and of the per-episode bias, per channel."""

    acc_std: float = 0.031
    gyro_std: float = 1.4e-3
    q_std: float = 1.0e-5
    v_std: float = 0.014
    acc_bias_std: float = 0.02
    gyro_bias_std: float = 1.7e-3
    q_bias_std: float = 0.0
    v_bias_std: float = 0.0
    enabled: bool = True
    # the attitude filter (module docstring): time constant of its accelerometer
    # correction [s] (0: the up channels read zeros, the paper's 30 channels alone),
    # the accelerometer weight's width as a fraction of g, and the IMU's sample period
    attitude_tau: float = 0.5
    attitude_gate: float = 0.5
    imu_dt: float = 1e-3

    def validate(self) -> None:
        for k, val in self.__dict__.items():
            if k != "enabled" and not (val >= 0):
                raise ValueError(f"NoiseConfig.{k} must be >= 0, got {val}")
        if not (self.attitude_gate > 0 and self.imu_dt > 0):
            raise ValueError(f"NoiseConfig.attitude_gate and imu_dt must be > 0, got "
                             f"{self.attitude_gate}, {self.imu_dt}")

    def white_std(self) -> jax.Array:
        """(30,) std of the white noise of the raw channels, zero when disabled."""
        s = _per_channel(self.acc_std, self.gyro_std, self.q_std, self.v_std)
        return s * float(self.enabled)

    def bias_std(self) -> jax.Array:
        s = _per_channel(self.acc_bias_std, self.gyro_bias_std, self.q_bias_std,
                         self.v_bias_std)
        return s * float(self.enabled)


def _per_channel(acc, gyro, q, v) -> jax.Array:
    return jnp.concatenate([jnp.full(3, acc), jnp.full(3, gyro), jnp.full(12, q),
                            jnp.full(12, v)]).astype(jnp.float32)


@pytree.dataclass
class SensorState:
    """Per-episode sensor bias (30,), the key for the white noise, and the attitude
    filter's state: up (3,), the sum of its accelerometer weights (), the time of the
    last measurement () (nan before the first)."""

    bias: jax.Array
    rng: jax.Array
    up: jax.Array
    weight: jax.Array
    t_last: jax.Array


def init_sensors(cfg: NoiseConfig, rng: jax.Array) -> SensorState:
    k_bias, k_noise = jax.random.split(rng)
    bias = jax.random.normal(k_bias, (N_RAW,)) * cfg.bias_std()
    return SensorState(bias=bias, rng=k_noise, up=jnp.array([0.0, 0.0, 1.0]),
                       weight=jnp.zeros(()), t_last=jnp.full((), jnp.nan))


def corrupt(cfg: NoiseConfig, sensors: SensorState, clean: jax.Array
            ) -> tuple[jax.Array, SensorState]:
    """Noisy raw channels (30,) = clean + bias + white noise; advances the key."""
    rng, k = jax.random.split(sensors.rng)
    noisy = clean + sensors.bias + jax.random.normal(k, clean.shape) * cfg.white_std()
    return noisy, sensors.replace(rng=rng)


def attitude_update(cfg: NoiseConfig, up, weight, acc, gyro, dt):
    """One step of the attitude filter (module docstring): (up (3,), weight ()) after the
    readings acc, gyro (3,) taken dt seconds after the last ones."""
    up = up - dt * jnp.cross(gyro, up)
    up = up / jnp.linalg.norm(up)
    na = jnp.linalg.norm(acc)
    w = jnp.exp(-0.5 * ((na - GRAVITY) / (cfg.attitude_gate * GRAVITY)) ** 2)
    weight = weight + w
    n_tau = max(cfg.attitude_tau, cfg.imu_dt) / cfg.imu_dt
    k = w / jnp.maximum(jnp.minimum(weight, n_tau), 1e-6)
    up = up + k * (acc / jnp.maximum(na, 1e-6) - up)
    return up / jnp.linalg.norm(up), weight


def measure(cfg: NoiseConfig, sensors: SensorState, clean: jax.Array, t
            ) -> tuple[jax.Array, SensorState]:
    """The measurement (33,) at time t [s] from the noise-free raw channels clean (30,):
    the noisy raw channels and the attitude filter's up vector after them."""
    noisy, sensors = corrupt(cfg, sensors, clean)
    t = jnp.asarray(t, jnp.float32)
    dt = jnp.where(jnp.isnan(sensors.t_last), 0.0, t - sensors.t_last)
    up, weight = attitude_update(cfg, sensors.up, sensors.weight, noisy[0:3], noisy[3:6], dt)
    out = jnp.concatenate([noisy, up * float(cfg.attitude_tau > 0)])
    return out, sensors.replace(up=up, weight=weight, t_last=t)
