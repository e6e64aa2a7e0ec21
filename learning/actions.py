"""The paper's three action spaces (section 3.2, eq. 3-5) as data and pure functions.

Notation (per robot; every function also broadcasts over leading batch axes):
    nj = 12          actuated joints, order FL, FR, HL, HR x (HAA, HFE, KFE)
    q, v  (nj,)      measured joint positions and velocities (q_joints = q[7:] and
                     v_joints = v[6:] of the generalized coordinates)
    tau   (nj,)      joint torque applied to the robot
    torque     (12,) network output is the torque itself (eq. 3 as applied)
    structured (36,) network output [tau_ff, q_des, v_des]; the torque is eq. 3
                     tau = tau_ff + kp (q_des - q) + kd (v_des - v) with the gait's
                     tracking gains (expert_parameters.md, e.g. trot 3.0 / 0.05)
    pd         (12,) network output is the PD target q^d_{t+1} of eq. 4
                     tau = kp (q^d - q) - kd v, kp = 2.0, kd = 0.1 (PDGains);
                     the training target comes from eq. 5 q^d = q + (tau + kd v) / kp.

The dataset fields that make up each space are schema.ACTION_FIELDS[space].
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from learning import schema
from mjx_solo.constants import N_JOINTS, TORQUE_LIMIT

SPACES: tuple[str, ...] = ("torque", "structured", "pd")
ACTION_DIMS: dict[str, int] = {"torque": N_JOINTS, "structured": 3 * N_JOINTS, "pd": N_JOINTS}


@dataclass(frozen=True)
class PDGains:
    """Joint gains: kp [N·m/rad], kd [N·m·s/rad]. The defaults are the PD policy's
    (expert_parameters.md, follow-up code of the paper's authors)."""

    kp: float = 2.0
    kd: float = 0.1


def check_space(space: str) -> str:
    """Returns `space` or raises ValueError listing the valid action spaces."""
    if space not in SPACES:
        raise ValueError(f"unknown action space {space!r}; valid ones are {list(SPACES)}")
    return space


def action_dim(space: str) -> int:
    """Width of the network output for an action space (12, 36 or 12)."""
    return ACTION_DIMS[check_space(space)]


def pd_torque(target, q, v, gains: PDGains = PDGains()):
    """Eq. 4: tau = kp (target - q) - kd v. target, q, v: (..., nj) -> (..., nj)."""
    return gains.kp * (target - q) - gains.kd * v


def pd_target(tau, q, v, gains: PDGains = PDGains()):
    """Eq. 5, the inverse of eq. 4: target = q + (tau + kd v) / kp.

    tau, q, v: (..., nj) -> (..., nj). Raises ValueError if kp <= 0 (no inverse)."""
    if not gains.kp > 0:
        raise ValueError(f"pd_target needs kp > 0 to invert eq. 4, got kp={gains.kp}")
    return q + (tau + gains.kd * v) / gains.kp


def structured_torque(tau_ff, q_des, v_des, q, v, kp: float, kd: float):
    """Eq. 3: tau = tau_ff + kp (q_des - q) + kd (v_des - v); all (..., nj) -> (..., nj)."""
    return tau_ff + kp * (q_des - q) + kd * (v_des - v)


def split_structured(action):
    """(..., 36) -> tau_ff, q_des, v_des, each (..., 12), in schema.ACTION_FIELDS order."""
    if action.shape[-1] != 3 * N_JOINTS:
        raise ValueError(f"structured action must be (..., 36), got {action.shape}")
    return (action[..., :N_JOINTS], action[..., N_JOINTS:2 * N_JOINTS],
            action[..., 2 * N_JOINTS:])


def action_to_torque(space: str, action, q_joints, v_joints, *,
                     torque_limit: float = TORQUE_LIMIT, pd_gains: PDGains = PDGains(),
                     tracking_gains: PDGains | None = None):
    """Joint torque from a network output, clipped to +-torque_limit.

    space: "torque" | "structured" | "pd"; action: (..., action_dim(space));
    q_joints, v_joints: (..., 12) measured (or estimated) joint positions and velocities.
    pd_gains are eq. 4's; tracking_gains (the gait's eq. 3 kp, kd) are required for
    "structured". Returns (..., 12)."""
    check_space(space)
    if action.shape[-1] != ACTION_DIMS[space]:
        raise ValueError(f"{space} action must be (..., {ACTION_DIMS[space]}), "
                         f"got {action.shape}")
    if q_joints.shape[-1] != N_JOINTS or v_joints.shape[-1] != N_JOINTS:
        raise ValueError(f"q_joints, v_joints must be (..., 12), got {q_joints.shape}, "
                         f"{v_joints.shape}")
    if not torque_limit > 0:
        raise ValueError(f"torque_limit must be positive, got {torque_limit}")
    if space == "torque":
        tau = action
    elif space == "pd":
        tau = pd_torque(action, q_joints, v_joints, pd_gains)
    else:
        if tracking_gains is None:
            raise ValueError("the structured action space needs tracking_gains (the gait's "
                             "eq. 3 kp, kd)")
        tau = structured_torque(*split_structured(action), q_joints, v_joints,
                                tracking_gains.kp, tracking_gains.kd)
    return jnp.clip(tau, -torque_limit, torque_limit)


def targets(arrays: dict, space: str) -> np.ndarray:
    """Training targets of an action space: the schema fields ACTION_FIELDS[space] of a
    dataset, concatenated on the last axis. arrays: schema dict (K, T, ...) ->
    (K, T, action_dim(space)) float32."""
    fields = schema.ACTION_FIELDS[check_space(space)]
    missing = [f for f in fields if f not in arrays]
    if missing:
        raise ValueError(f"dataset lacks the {space} action fields {missing}")
    parts = [np.asarray(arrays[f]) for f in fields]
    for f, p in zip(fields, parts):
        if p.ndim != 3 or p.shape[-1] != schema.STEP_FIELDS[f][0]:
            raise ValueError(f"field {f!r} must be (K, T, {schema.STEP_FIELDS[f][0]}), "
                             f"got {p.shape}")
    return np.concatenate(parts, axis=-1).astype(np.float32)
