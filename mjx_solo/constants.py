"""Names and fixed numbers of the Solo12 model, resolved once.

Notation used across the package:
  nq = 19 (base position 3, base quaternion wxyz 4, 12 joints)
  nv = 18 (base linear velocity 3 in the world frame, base angular velocity 3 in
           the base frame, as MuJoCo's free joint; 12 joint velocities)
  nu = 12 joint torques, n_feet = 4 in the order FL, FR, HL, HR.
"""

from __future__ import annotations

import numpy as np

LEGS = ("FL", "FR", "HL", "HR")
JOINT_KINDS = ("HAA", "HFE", "KFE")
JOINT_NAMES = tuple(f"{leg}_{kind}" for leg in LEGS for kind in JOINT_KINDS)
FOOT_BODIES = tuple(f"{leg}_FOOT" for leg in LEGS)
FOOT_GEOMS = tuple(f"{leg}_foot_sphere" for leg in LEGS)
FOOT_SITES = tuple(f"{leg}_foot_site" for leg in LEGS)
UPPER_LEG_BODIES = tuple(f"{leg}_UPPER_LEG" for leg in LEGS)
BASE_BODY = "base_link"
IMU_SITE = "imu"
FLOOR_GEOM = "floor"

NQ, NV, NU, N_FEET = 19, 18, 12, 4
N_JOINTS = 12

TORQUE_LIMIT = 2.7  # N·m: motor constant 0.025 N·m/A x gear 9 x 12 A
FOOT_RADIUS = 0.016  # m: the foot STL is a disc of this radius centred on the foot frame
GRAVITY = 9.81

# Nominal configuration q0 (HAA 0, HFE +-0.8, KFE -+1.6); base height chosen so the
# foot spheres just touch the floor (0.2397 m, see model.standing_height()).
Q0_JOINTS = np.array(
    [0.0, 0.8, -1.6, 0.0, 0.8, -1.6, 0.0, -0.8, 1.6, 0.0, -0.8, 1.6]
)

# Sensor names in the compiled model (see model.py).
SENSOR_ACC = "imu_acc"
SENSOR_GYRO = "imu_gyro"
SENSOR_JPOS = tuple(f"{j}_pos" for j in JOINT_NAMES)
SENSOR_JVEL = tuple(f"{j}_vel" for j in JOINT_NAMES)
SENSOR_BASE_POS = "base_pos"
SENSOR_BASE_QUAT = "base_quat"
SENSOR_BASE_LINVEL = "base_linvel"
SENSOR_BASE_ANGVEL = "base_angvel"
