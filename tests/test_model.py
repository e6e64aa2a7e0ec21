"""The compiled model against an independent reading of the URDF."""

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from mjx_solo import constants as C
from mjx_solo import model as M


def _rpy_matrix(rpy):
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _axis_angle(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _origin(el):
    o = el.find("origin")
    xyz = np.zeros(3) if o is None else np.array([float(x) for x in o.get("xyz", "0 0 0").split()])
    rpy = np.zeros(3) if o is None else np.array([float(x) for x in o.get("rpy", "0 0 0").split()])
    return xyz, _rpy_matrix(rpy)


def urdf_forward_kinematics(path, base_pos, joint_q):
    """World pose of every link and the CoM, from the URDF alone (numpy, float64)."""
    root = ET.parse(path).getroot()
    links = {lk.get("name"): lk for lk in root.findall("link")}
    joints = root.findall("joint")
    child_of = {j.find("child").get("link"): j for j in joints}
    pose = {"base_link": (np.asarray(base_pos, float), np.eye(3))}

    def link_pose(name):
        if name not in pose:
            j = child_of[name]
            p_pos, p_rot = link_pose(j.find("parent").get("link"))
            xyz, rot = _origin(j)
            pos, rot = p_pos + p_rot @ xyz, p_rot @ rot
            if j.get("type") == "revolute":
                rot = rot @ _axis_angle([float(a) for a in j.find("axis").get("xyz").split()],
                                        joint_q[j.get("name")])
            pose[name] = (pos, rot)
        return pose[name]

    total, weighted = 0.0, np.zeros(3)
    for name, lk in links.items():
        inertial = lk.find("inertial")
        if inertial is None:
            continue
        m = float(inertial.find("mass").get("value"))
        xyz, _ = _origin(inertial)
        pos, rot = link_pose(name)
        total += m
        weighted += m * (pos + rot @ xyz)
    return {n: link_pose(n) for n in links}, weighted / total, total


@pytest.fixture(scope="module")
def mj_model():
    return M.load_model()


def test_feet_and_com_match_urdf(mj_model):
    q = M.q0(mj_model)
    data = mujoco.MjData(mj_model)
    data.qpos[:] = q
    mujoco.mj_kinematics(mj_model, data)
    mujoco.mj_comPos(mj_model, data)
    joint_q = dict(zip(C.JOINT_NAMES, q[7:]))
    poses, com, mass = urdf_forward_kinematics(M.urdf_path(), q[:3], joint_q)
    for foot in C.FOOT_BODIES:
        np.testing.assert_allclose(data.xpos[mj_model.body(foot).id], poses[foot][0], atol=1e-6)
    np.testing.assert_allclose(data.subtree_com[mj_model.body(C.BASE_BODY).id], com, atol=1e-6)
    assert abs(M.total_mass(mj_model) - mass) < 1e-9


def test_collision_set_and_actuators(mj_model):
    colliding = {mj_model.geom(i).name for i in range(mj_model.ngeom)
                 if mj_model.geom_contype[i] or mj_model.geom_conaffinity[i]}
    assert set(C.FOOT_GEOMS) <= colliding
    assert "base_box" in colliding and C.FLOOR_GEOM in colliding
    for i in range(mj_model.ngeom):  # meshes are visual only
        if mj_model.geom_type[i] == mujoco.mjtGeom.mjGEOM_MESH:
            assert mj_model.geom_contype[i] == 0 and mj_model.geom_conaffinity[i] == 0
    assert mj_model.nu == 12 and mj_model.opt.timestep == 0.001
    np.testing.assert_allclose(mj_model.actuator_ctrlrange, [[-2.7, 2.7]] * 12)
    assert mj_model.nmesh > 0  # visuals come from the installed STL files


def test_standing_contacts_only_feet(mj_model):
    data = mujoco.MjData(mj_model)
    data.qpos[:] = M.q0(mj_model, height=M.standing_height(mj_model) - 1e-4)
    mujoco.mj_forward(mj_model, data)
    names = {mj_model.geom(c.geom[1]).name for c in data.contact[: data.ncon]}
    assert names == set(C.FOOT_GEOMS)


def test_bad_config_and_names():
    with pytest.raises(ValueError, match="solver"):
        M.build_spec(M.ModelConfig(solver="pgs"))
    with pytest.raises(ValueError, match="timestep"):
        M.build_spec(M.ModelConfig(timestep=0.0))
    with pytest.raises(KeyError, match="no body named 'nose'"):
        M._id(M.load_model(), mujoco.mjtObj.mjOBJ_BODY, "nose")


def test_missing_robot_data(monkeypatch, tmp_path):
    monkeypatch.setenv(M.ROBOTS_DIR_ENV, str(tmp_path))
    with pytest.raises(FileNotFoundError, match="solo12.urdf"):
        M.robot_dir()
