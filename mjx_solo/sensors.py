"""Proprioceptive measurements of Solo12 and their noise model.

Measurement vector (30,) in this order, all in the base (IMU) frame:
  acc (3)   IMU specific force [m/s²], averaged over the last 1 ms step (+g at rest)
  gyro (3)  IMU angular velocity [rad/s]
  q (12)    joint encoder positions [rad]
  v (12)    joint velocities [rad/s]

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

N_MEAS = 30
MEAS_SLICES = {"acc": slice(0, 3), "gyro": slice(3, 6), "q": slice(6, 18),
               "v": slice(18, 30)}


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

    def validate(self) -> None:
        for k, val in self.__dict__.items():
            if k != "enabled" and not (val >= 0):
                raise ValueError(f"NoiseConfig.{k} must be >= 0, got {val}")

    def white_std(self) -> jax.Array:
        """(30,) std of the white noise, zero when disabled."""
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
    """Per-episode sensor bias (30,) and the key for the white noise."""

    bias: jax.Array
    rng: jax.Array


def init_sensors(cfg: NoiseConfig, rng: jax.Array) -> SensorState:
    k_bias, k_noise = jax.random.split(rng)
    bias = jax.random.normal(k_bias, (N_MEAS,)) * cfg.bias_std()
    return SensorState(bias=bias, rng=k_noise)


def corrupt(cfg: NoiseConfig, sensors: SensorState, clean: jax.Array
            ) -> tuple[jax.Array, SensorState]:
    """Noisy measurement (30,) = clean + bias + white noise; advances the key."""
    rng, k = jax.random.split(sensors.rng)
    noisy = clean + sensors.bias + jax.random.normal(k, clean.shape) * cfg.white_std()
    return noisy, sensors.replace(rng=rng)
