"""Build the Solo12 MuJoCo model from the URDF and meshes that example-robot-data ships.

The URDF gives kinematics, masses and inertias. Collisions are only:
  * one sphere (radius FOOT_RADIUS) per foot, centred on the foot frame;
  * a box on the base and a capsule on each upper leg, so that a body hitting the
    floor is detected (they take part in contacts; failure detection flags them);
all against the floor plane. The URDF's meshes are kept for visuals only.

Choices that are not in the URDF (documented here, measured in experiments/):
  * 12 torque motors, gear 1, limited to +-TORQUE_LIMIT (2.7 N·m).
  * armature 3.6e-4 kg·m²: rotor inertia ~4.5e-6 kg·m² (Solo's T-Motor MN4004
    rotor with pulley) reflected through the 9:1 belt transmission (x 81).
  * joint damping 0.005 N·m·s/rad: back-EMF and belt losses are small on Solo; this
    is an order below the lowest PD damping gain used (0.05), so control dominates.
  * no dry friction loss (frictionloss adds 12 constraint rows per robot to the MJX
    solve; Solo's transmission friction is ~0.01-0.02 N·m and is left to noise).
  * timestep 1 ms, Euler integration, Newton solver, pyramidal cone, friction 1.0:
    solver iterations chosen by experiments/bench_sim.py (see README).
  * contacts stiffer than MuJoCo's default: solref time constant 5 ms (default 20 ms;
    MuJoCo asks for >= 2 timesteps) and impratio 10. With the defaults a robot held
    by PD crept: each foot slid 2.6 cm outward and the base sank 9 mm in 5 s (soft
    friction); with these, 0.6 cm and 2 mm, and no visible penetration.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import re
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from mjx_solo import constants as C

ROBOTS_DIR_ENV = "SENSORLOCO_ROBOT_DATA"  # override: folder holding solo_description/
_ERD_SHARE = "cmeel.prefix/share/example-robot-data/robots"


@dataclass(frozen=True)
class ModelConfig:
    """Static options of the simulated robot (hashable: used as a cache key)."""

    timestep: float = 0.001
    solver: str = "newton"  # newton | cg
    iterations: int = 4
    ls_iterations: int = 8
    friction: float = 1.0
    contact_timeconst: float = 0.005  # s, solref[0] of every contact
    impratio: float = 10.0
    armature: float = 3.6e-4
    damping: float = 0.005
    torque_limit: float = C.TORQUE_LIMIT
    foot_radius: float = C.FOOT_RADIUS
    visual_meshes: bool = True  # False drops the STL visuals (smaller model)

    def validate(self) -> None:
        if not self.timestep > 0:
            raise ValueError(f"timestep must be positive, got {self.timestep}")
        if self.solver not in ("newton", "cg"):
            raise ValueError(f"solver must be 'newton' or 'cg', got {self.solver!r}")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError("iterations and ls_iterations must be >= 1")
        if not self.contact_timeconst >= 2 * self.timestep:
            raise ValueError("contact_timeconst must be >= 2 timesteps "
                             f"({2 * self.timestep}), got {self.contact_timeconst}")
        if not self.friction > 0:
            raise ValueError(f"friction must be positive, got {self.friction}")
        if not self.torque_limit > 0 or not self.foot_radius > 0:
            raise ValueError("torque_limit and foot_radius must be positive")
        if self.armature < 0 or self.damping < 0:
            raise ValueError("armature and damping must be >= 0")


def robot_dir() -> Path:
    """The installed solo_description folder (URDF + meshes) of example-robot-data."""
    override = os.environ.get(ROBOTS_DIR_ENV)
    if override:
        path = Path(override) / "solo_description"
    else:
        try:
            dist = importlib.metadata.distribution("example-robot-data")
        except importlib.metadata.PackageNotFoundError as e:
            raise FileNotFoundError(
                "example-robot-data is not installed: run `make demo` or "
                "`pip install example-robot-data`, or set "
                f"{ROBOTS_DIR_ENV} to a folder holding solo_description/"
            ) from e
        path = Path(dist.locate_file(_ERD_SHARE)) / "solo_description"
    if not (path / "robots" / "solo12.urdf").is_file():
        raise FileNotFoundError(f"no robots/solo12.urdf under {path}")
    return path


def urdf_path() -> Path:
    return robot_dir() / "robots" / "solo12.urdf"


def _urdf_for_mujoco(text: str, robots: Path, keep_visual: bool) -> str:
    """Rewrite package:// mesh paths and add MuJoCo's compiler extension."""
    text = text.replace(
        "package://example-robot-data/robots/", str(robots.resolve()) + "/"
    )
    ext = (
        '<mujoco><compiler discardvisual="{}" fusestatic="false" '
        'balanceinertia="true" strippath="false"/></mujoco>'
    ).format("false" if keep_visual else "true")
    return re.sub(r"(<robot[^>]*>)", r"\1" + ext, text, count=1)


def _add_floor_and_scene(spec: mujoco.MjSpec, friction: float, timeconst: float) -> None:
    spec.add_texture(
        name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256, height=256,
        rgb1=[0.25, 0.3, 0.35], rgb2=[0.15, 0.2, 0.25],
    )
    spec.add_material(name="grid", texrepeat=[8, 8], reflectance=0.0).textures[
        mujoco.mjtTextureRole.mjTEXROLE_RGB
    ] = "grid"
    floor = spec.worldbody.add_geom(
        name=C.FLOOR_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
        material="grid", friction=[friction, 0.005, 0.0001],
    )
    floor.contype, floor.conaffinity = 1, 1
    floor.solref = [timeconst, 1.0]
    spec.worldbody.add_light(pos=[0, 0, 3], dir=[0, 0, -1], castshadow=False)
    spec.visual.global_.offwidth, spec.visual.global_.offheight = 640, 480


def _add_collision_primitives(spec: mujoco.MjSpec, cfg: ModelConfig) -> None:
    def contact_geom(body, name, **kw):
        g = body.add_geom(name=name, **kw)
        g.contype, g.conaffinity, g.group = 1, 0, 3
        g.friction = [cfg.friction, 0.005, 0.0001]
        g.solref = [cfg.contact_timeconst, 1.0]
        return g

    base = spec.body(C.BASE_BODY)
    contact_geom(base, "base_box", type=mujoco.mjtGeom.mjGEOM_BOX,
                 size=[0.18, 0.06, 0.03], rgba=[0.2, 0.6, 0.9, 0.3])
    for leg, upper in zip(C.LEGS, C.UPPER_LEG_BODIES):
        y = 0.0194 if leg.endswith("L") else -0.0194
        contact_geom(spec.body(upper), f"{leg}_upper_capsule",
                     type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                     fromto=[0, y, -0.02, 0, y, -0.14], size=[0.016, 0, 0],
                     rgba=[0.2, 0.6, 0.9, 0.3])
    for leg, foot, geom, site in zip(C.LEGS, C.FOOT_BODIES, C.FOOT_GEOMS, C.FOOT_SITES):
        body = spec.body(foot)
        g = contact_geom(body, geom, type=mujoco.mjtGeom.mjGEOM_SPHERE,
                         size=[cfg.foot_radius, 0, 0], rgba=[0.9, 0.3, 0.2, 1])
        g.condim, g.priority = 3, 1
        body.add_site(name=site, size=[0.005, 0, 0])


def _add_actuators_and_sensors(spec: mujoco.MjSpec, cfg: ModelConfig) -> None:
    for name in C.JOINT_NAMES:
        j = spec.joint(name)
        j.armature, j.frictionloss = cfg.armature, 0.0
        j.damping = [cfg.damping, 0.0, 0.0]
        j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        spec.add_actuator(
            name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
            ctrlrange=[-cfg.torque_limit, cfg.torque_limit], gear=[1, 0, 0, 0, 0, 0],
        )
    base = spec.body(C.BASE_BODY)
    base.add_site(name=C.IMU_SITE, pos=[0, 0, 0], size=[0.01, 0, 0])
    S, O = mujoco.mjtSensor, mujoco.mjtObj
    add = spec.add_sensor
    add(name=C.SENSOR_ACC, type=S.mjSENS_ACCELEROMETER, objtype=O.mjOBJ_SITE,
        objname=C.IMU_SITE)
    add(name=C.SENSOR_GYRO, type=S.mjSENS_GYRO, objtype=O.mjOBJ_SITE, objname=C.IMU_SITE)
    for jn, sp in zip(C.JOINT_NAMES, C.SENSOR_JPOS):
        add(name=sp, type=S.mjSENS_JOINTPOS, objtype=O.mjOBJ_JOINT, objname=jn)
    for jn, sv in zip(C.JOINT_NAMES, C.SENSOR_JVEL):
        add(name=sv, type=S.mjSENS_JOINTVEL, objtype=O.mjOBJ_JOINT, objname=jn)
    add(name=C.SENSOR_BASE_POS, type=S.mjSENS_FRAMEPOS, objtype=O.mjOBJ_SITE,
        objname=C.IMU_SITE)
    add(name=C.SENSOR_BASE_QUAT, type=S.mjSENS_FRAMEQUAT, objtype=O.mjOBJ_SITE,
        objname=C.IMU_SITE)
    add(name=C.SENSOR_BASE_LINVEL, type=S.mjSENS_VELOCIMETER, objtype=O.mjOBJ_SITE,
        objname=C.IMU_SITE)
    add(name=C.SENSOR_BASE_ANGVEL, type=S.mjSENS_GYRO, objtype=O.mjOBJ_SITE,
        objname=C.IMU_SITE)


def build_spec(cfg: ModelConfig = ModelConfig()) -> mujoco.MjSpec:
    """The model as an editable MjSpec (domain randomisation starts from here)."""
    cfg.validate()
    robots = robot_dir().parent
    text = _urdf_for_mujoco(urdf_path().read_text(), robots, cfg.visual_meshes)
    spec = mujoco.MjSpec.from_string(text)
    spec.modelname = "solo12"
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    # URDF collision meshes become visual-only; the first (visual) copy is kept.
    for g in list(spec.geoms):
        if g.type == mujoco.mjtGeom.mjGEOM_MESH:
            g.contype, g.conaffinity, g.group = 0, 0, 2
    seen = set()
    for g in list(spec.geoms):
        if g.type != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        key = (g.parent.name, g.meshname)
        if key in seen:
            spec.delete(g)
        else:
            seen.add(key)
    spec.body(C.BASE_BODY).add_freejoint(name="root")
    opt = spec.option
    opt.timestep = cfg.timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON,
                  "cg": mujoco.mjtSolver.mjSOL_CG}[cfg.solver]
    opt.iterations, opt.ls_iterations = cfg.iterations, cfg.ls_iterations
    opt.impratio = cfg.impratio
    _add_floor_and_scene(spec, cfg.friction, cfg.contact_timeconst)
    _add_collision_primitives(spec, cfg)
    _add_actuators_and_sensors(spec, cfg)
    return spec


@functools.lru_cache(maxsize=8)
def load_model(cfg: ModelConfig = ModelConfig()) -> mujoco.MjModel:
    """Compiled MuJoCo model for cfg (cached; treat it as read-only)."""
    model = build_spec(cfg).compile()
    return model


def q0(model: mujoco.MjModel | None = None, height: float | None = None) -> np.ndarray:
    """Nominal configuration (19,): feet touching the floor unless height is given."""
    q = np.zeros(C.NQ)
    q[3] = 1.0
    q[7:] = C.Q0_JOINTS
    q[2] = standing_height(model) if height is None else height
    return q


@functools.lru_cache(maxsize=1)
def _standing_height_default() -> float:
    return _standing_height(load_model())


def standing_height(model: mujoco.MjModel | None = None) -> float:
    """Base height at q0 for which the lowest foot sphere point is at z = 0."""
    if model is None:
        return _standing_height_default()
    return _standing_height(model)


def _standing_height(model: mujoco.MjModel) -> float:
    data = mujoco.MjData(model)
    q = np.zeros(C.NQ)
    q[3], q[7:] = 1.0, C.Q0_JOINTS
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    gid = [model.geom(n).id for n in C.FOOT_GEOMS]
    lowest = min(data.geom_xpos[g, 2] - model.geom_size[g, 0] for g in gid)
    return float(-lowest)


def robot_bodies(model: mujoco.MjModel) -> list[int]:
    """Ids of the robot's bodies: the kinematic tree rooted at the base (no world, floor)."""
    root = model.body(C.BASE_BODY).id
    return [b for b in range(model.nbody) if model.body_rootid[b] == root]


def total_mass(model: mujoco.MjModel) -> float:
    return float(model.body_subtreemass[model.body(C.BASE_BODY).id])


@dataclass(frozen=True)
class RobotIds:
    """Integer ids and addresses of the compiled model, resolved once by name."""

    base_body: int
    foot_bodies: tuple[int, ...]
    foot_geoms: tuple[int, ...]
    foot_sites: tuple[int, ...]
    body_contact_geoms: tuple[int, ...]  # non-foot collision primitives
    floor_geom: int
    imu_site: int
    acc_adr: int
    gyro_adr: int
    jpos_adr: tuple[int, ...]
    jvel_adr: tuple[int, ...]


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise KeyError(f"the model has no {kind.name[6:].lower()} named {name!r}")
    return i


def resolve_ids(model: mujoco.MjModel) -> RobotIds:
    O = mujoco.mjtObj
    geoms = [model.geom(i) for i in range(model.ngeom)]
    foot = [_id(model, O.mjOBJ_GEOM, n) for n in C.FOOT_GEOMS]
    floor = _id(model, O.mjOBJ_GEOM, C.FLOOR_GEOM)
    body_geoms = tuple(g.id for g in geoms
                       if g.contype[0] and g.id not in foot and g.id != floor)
    sadr = lambda n: int(model.sensor_adr[_id(model, O.mjOBJ_SENSOR, n)])  # noqa: E731
    return RobotIds(
        base_body=_id(model, O.mjOBJ_BODY, C.BASE_BODY),
        foot_bodies=tuple(_id(model, O.mjOBJ_BODY, n) for n in C.FOOT_BODIES),
        foot_geoms=tuple(foot),
        foot_sites=tuple(_id(model, O.mjOBJ_SITE, n) for n in C.FOOT_SITES),
        body_contact_geoms=body_geoms,
        floor_geom=floor,
        imu_site=_id(model, O.mjOBJ_SITE, C.IMU_SITE),
        acc_adr=sadr(C.SENSOR_ACC),
        gyro_adr=sadr(C.SENSOR_GYRO),
        jpos_adr=tuple(sadr(n) for n in C.SENSOR_JPOS),
        jvel_adr=tuple(sadr(n) for n in C.SENSOR_JVEL),
    )
