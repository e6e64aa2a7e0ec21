"""brax `Env` adapter around SoloEnv, so brax wrappers and trainers can drive it.

Actions (12,) in [-1, 1]:
  * action_mode="pd": joint targets q0 + action_scale * a, tracked by a PD at kp/kd
    (the usual RL action space; brax PPO works with it);
  * action_mode="torque": a * torque_limit.
Observation: the noisy measurement (33,) (obs_mode="measurement") or the state
vector (43,) (obs_mode="state"), followed by the velocity command (3,).
Reward: forward/lateral velocity and yaw-rate tracking, an upright term, minus a
torque penalty; done when SoloEnv.failure is true. Each control step runs
`substeps` physics steps of 1 ms (the action is held).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from mjx_solo import sensors as S
from mjx_solo.env import EnvConfig, SoloEnv, pd_torque


@dataclass(frozen=True)
class BraxConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    action_mode: str = "pd"  # pd | torque
    obs_mode: str = "measurement"  # measurement | state
    substeps: int = 10  # physics steps per control step (10 ms control)
    action_scale: float = 0.3  # rad, for pd
    kp: float = 3.0
    kd: float = 0.1
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)  # vx, vy [m/s], yaw rate
    torque_weight: float = 1e-3


class SoloBraxEnv(Env):
    def __init__(self, config: BraxConfig = BraxConfig()):
        if config.action_mode not in ("pd", "torque"):
            raise ValueError(f"action_mode must be 'pd' or 'torque', got {config.action_mode!r}")
        if config.obs_mode not in ("measurement", "state"):
            raise ValueError(f"obs_mode must be 'measurement' or 'state', got {config.obs_mode!r}")
        if config.substeps < 1:
            raise ValueError("substeps must be >= 1")
        self.cfg = config
        self.solo = SoloEnv(config.env)
        self._command = jnp.asarray(config.command, jnp.float32)

    @property
    def observation_size(self) -> int:
        return (S.N_MEAS if self.cfg.obs_mode == "measurement" else 43) + 3

    @property
    def action_size(self) -> int:
        return 12

    @property
    def backend(self) -> str:
        return "mjx"

    def _obs(self, s):
        if self.cfg.obs_mode == "measurement":
            obs, s = self.solo.measure(s)
        else:
            obs = self.solo.state_vector(s)
        return jnp.concatenate([obs, self._command]), s

    def _torque(self, s, action):
        a = jnp.clip(action, -1.0, 1.0)
        if self.cfg.action_mode == "torque":
            return a * self.solo.torque_limit
        q_des = jnp.asarray(self.solo.q0[7:]) + self.cfg.action_scale * a
        d = s.data
        return pd_torque(q_des, 0.0, d.qpos[7:], d.qvel[6:], self.cfg.kp, self.cfg.kd)

    def reset(self, rng: jax.Array) -> State:
        s = self.solo.reset(rng)
        obs, s = self._obs(s)
        zero = jnp.zeros(())
        metrics = {"velocity_error": zero, "torque_sq": zero}
        return State(pipeline_state=s, obs=obs, reward=zero, done=zero,
                     metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        def physics(s, _):
            tau = self._torque(s, action)
            return self.solo.step(s, tau), jnp.sum(tau ** 2)

        s, tau_sq = jax.lax.scan(physics, state.pipeline_state, None,
                                 length=self.cfg.substeps)
        v = self.solo.base_velocity_local(s)
        err = jnp.sum((v[0:2] - self._command[0:2]) ** 2) + (v[5] - self._command[2]) ** 2
        up = self.solo.upright(s)
        reward = jnp.exp(-err / 0.1) + 0.5 * up - self.cfg.torque_weight * tau_sq.mean()
        done = self.solo.failure(s).astype(jnp.float32)
        obs, s = self._obs(s)
        metrics = {"velocity_error": jnp.sqrt(err), "torque_sq": tau_sq.mean()}
        return state.replace(pipeline_state=s, obs=obs, reward=reward, done=done,
                             metrics=metrics)
