"""The dataset schema shared by collection, storage, training and evaluation.

A dataset holds K kept rollouts of T steps at 1 kHz. Every per-step field is an array
of shape (K, T, *trailing) in the dtype below; per-rollout fields are (K, *trailing).
D_sa (state -> action), D_so (state <- measurement) and D_oa (measurement -> action)
of the paper are views of the same arrays (see `views`).

Per step, at time t (before the torque of step t is applied):
    state      (43,)  section 3.3 state (mjx_solo.env.SoloEnv.state_vector)
    phase      ()     gait phase fmod(t, T) / T in [0, 1)
    meas       (33,)  noisy proprioceptive measurement [acc, gyro, q_joints, v_joints, up]
                      (mjx_solo.sensors: up is the IMU attitude filter's output)
    q, v       (19,), (18,)  ground-truth generalized position and velocity
    tau        (12,)  torque action, eq. 3, as applied (clipped to the limit)
    tau_ff     (12,)  structured action: feedforward torque ...
    q_des      (12,)  ... desired joint positions ...
    v_des      (12,)  ... desired joint velocities (eq. 3 with the gait's kp, kd)
    pd_target  (12,)  PD action: eq. 5 target q + (tau + kd_pd v) / kp_pd
Per rollout:
    rollout_id ()     index of the rollout in the collection run (kept or not)
    t0         ()     start time of the rollout along the nominal trajectory [s]
"""

from __future__ import annotations

import numpy as np

STEP_FIELDS: dict[str, tuple[int, ...]] = {
    "state": (43,),
    "phase": (),
    "meas": (33,),
    "q": (19,),
    "v": (18,),
    "tau": (12,),
    "tau_ff": (12,),
    "q_des": (12,),
    "v_des": (12,),
    "pd_target": (12,),
}
ROLLOUT_FIELDS: dict[str, tuple[int, ...]] = {"rollout_id": (), "t0": ()}
DTYPES: dict[str, np.dtype] = {k: np.dtype(np.float32) for k in STEP_FIELDS}
DTYPES.update(rollout_id=np.dtype(np.int64), t0=np.dtype(np.float32))

# network inputs and targets by name (the paper's D_sa, D_so, D_oa)
ACTION_FIELDS = {"torque": ("tau",), "structured": ("tau_ff", "q_des", "v_des"),
                 "pd": ("pd_target",)}


def check_arrays(arrays: dict, where: str = "dataset") -> tuple[int, int]:
    """Validate a dict of numpy arrays against the schema; returns (K, T).

    Raises ValueError naming the field and what is wrong (missing, shape, dtype,
    non-finite values)."""
    missing = [k for k in (*STEP_FIELDS, *ROLLOUT_FIELDS) if k not in arrays]
    if missing:
        raise ValueError(f"{where}: missing fields {missing}")
    k, t = arrays["state"].shape[:2] if arrays["state"].ndim >= 2 else (None, None)
    if k is None:
        raise ValueError(f"{where}: 'state' must be (K, T, 43), got {arrays['state'].shape}")
    for name, trail in STEP_FIELDS.items():
        _check(arrays[name], (k, t, *trail), DTYPES[name], name, where)
    for name, trail in ROLLOUT_FIELDS.items():
        _check(arrays[name], (k, *trail), DTYPES[name], name, where)
    return k, t


def _check(a, shape, dtype, name, where):
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{where}: field {name!r} is {type(a).__name__}, not an array")
    if a.shape != shape:
        hint = (" (30 channels: collected before the IMU attitude channels of 2026-12-23; "
                "collect it again)" if name == "meas" and a.shape[-1:] == (30,) else "")
        raise ValueError(f"{where}: field {name!r} has shape {a.shape}, expected {shape}{hint}")
    if a.dtype != dtype:
        raise ValueError(f"{where}: field {name!r} has dtype {a.dtype}, expected {dtype}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{where}: field {name!r} has non-finite values")


# the paper's three datasets as (input fields, target fields) over one store
VIEWS = {"D_sa": (("state", "phase"), ACTION_FIELDS),
         "D_so": (("meas", "phase"), ("state",)),
         "D_oa": (("meas", "phase"), ACTION_FIELDS)}
