"""The generated URDFs: pybullet and Pinocchio load them, and their frames are the
spec's (host/finger_kinematics, the numpy model calibration uses)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet as p
import pytest

from rpgrip.host.finger_kinematics import finger_link_poses, fingertip_position
from rpgrip.host.spec import (
    DEFAULT_ARM_MOUNT,
    DEFAULT_SPEC,
    GRASP_FRAME,
    N_FINGERS,
    N_FLEXION,
    PALM_LINK,
    URDF_JOINT_NAMES,
    finger_link_name,
    fingertip_frame,
    flexion_index,
    rp_index,
)
from rpgrip.host.urdf import link_inertials, write_arm_gripper_urdf, write_gripper_urdf

SPEC = DEFAULT_SPEC


@pytest.fixture(scope="module")
def urdfs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    return write_gripper_urdf(folder / "gripper.urdf"), write_arm_gripper_urdf(folder / "arm.urdf")


@pytest.fixture
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def random_h_c(rng: np.random.Generator, n: int) -> np.ndarray:
    h = np.zeros((n, 14))
    for m in (1, 2):
        h[:, rp_index(m)] = rng.uniform(SPEC.rp.lower, SPEC.rp.upper, n)
    for m in range(N_FINGERS):
        for k in range(1, N_FLEXION + 1):
            lo, hi = SPEC.flexion_lower[k - 1], SPEC.flexion_upper[k - 1]
            h[:, flexion_index(m, k)] = rng.uniform(lo, hi, n)
    return h


def by_name(client: int, body: int) -> tuple[dict[str, int], dict[str, int]]:
    joints, links = {}, {}
    for j in range(p.getNumJoints(body, physicsClientId=client)):
        info = p.getJointInfo(body, j, physicsClientId=client)
        joints[info[1].decode()] = j
        links[info[12].decode()] = j
    return joints, links


def link_frame(client: int, body: int, link: int) -> np.ndarray:
    """worldMlink from pybullet: index 4/5 is the link frame ([0] is the COM)."""
    state = p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
    out = np.eye(4)
    out[:3, :3] = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
    out[:3, 3] = state[4]
    return out


def test_link_frames_agree_with_finger_kinematics(urdfs, client):
    """Every finger link frame in pybullet is palmMlink of the numpy model, for random
    h_c and a palm that is neither at the origin nor upright."""
    pos, orn = [0.3, -0.2, 0.5], p.getQuaternionFromEuler([0.4, -0.7, 1.9])
    body = p.loadURDF(str(urdfs[0]), pos, orn, useFixedBase=True, physicsClientId=client)
    joints, links = by_name(client, body)
    assert set(URDF_JOINT_NAMES) <= set(joints)
    rng = np.random.default_rng(7)
    worst_pos = worst_rot = 0.0
    for h in random_h_c(rng, 40):
        for idx, name in enumerate(URDF_JOINT_NAMES):
            p.resetJointState(body, joints[name], h[idx], physicsClientId=client)
        world_palm = link_frame(client, body, links[GRASP_FRAME])  # the palm frame, fixed
        palm_inv = np.linalg.inv(world_palm)
        for m in range(N_FINGERS):
            expected = finger_link_poses(m, h)
            for k in range(N_FLEXION + 1):
                got = palm_inv @ link_frame(client, body, links[finger_link_name(m, k)])
                worst_pos = max(worst_pos, np.abs(got[:3, 3] - expected[k, :3, 3]).max())
                worst_rot = max(worst_rot, np.abs(got[:3, :3] - expected[k, :3, :3]).max())
            tip = palm_inv @ link_frame(client, body, links[fingertip_frame(m)])
            worst_pos = max(worst_pos, np.abs(tip[:3, 3] - fingertip_position(m, h)).max())
    assert worst_pos < 1e-6
    assert worst_rot < 1e-6
    # The palm frame is where loadURDF put the URDF root (pybullet reports the COM).
    assert np.allclose(world_palm[:3, 3], pos, atol=1e-9)


def test_masses_limits_and_inertias_come_from_the_spec(urdfs, client):
    body = p.loadURDF(str(urdfs[0]), physicsClientId=client)  # free base keeps its mass
    joints, links = by_name(client, body)
    total = p.getDynamicsInfo(body, -1, physicsClientId=client)[0]
    total += sum(p.getDynamicsInfo(body, j, physicsClientId=client)[0] for j in links.values())
    assert total == pytest.approx(SPEC.mass, abs=1e-3)
    assert p.getDynamicsInfo(body, -1, physicsClientId=client)[0] == pytest.approx(SPEC.palm_mass)
    for m in range(N_FINGERS):
        for k in range(1, N_FLEXION + 1):
            info = p.getJointInfo(body, joints[f"f{m}_j{k}"], physicsClientId=client)
            assert info[2] == p.JOINT_REVOLUTE
            assert info[8:10] == pytest.approx(
                (SPEC.flexion_lower[k - 1], SPEC.flexion_upper[k - 1])
            )
            assert info[13] == pytest.approx((0, 1, 0))  # flexion about +y
    for name, sign in (("rp1", 1), ("rp2", -1)):  # mirror images about the palm normal
        info = p.getJointInfo(body, joints[name], physicsClientId=client)
        assert info[8:10] == pytest.approx((SPEC.rp.lower, SPEC.rp.upper))
        assert info[13] == pytest.approx((0, 0, sign))
    assert p.getJointInfo(body, joints["f0_mount"], physicsClientId=client)[2] == p.JOINT_FIXED
    for name, inertial in link_inertials(SPEC).items():
        assert min(inertial.diag) >= SPEC.body.min_inertia * (1 - 1e-12), name
    assert sum(i.mass for i in link_inertials(SPEC).values()) == pytest.approx(SPEC.mass)


def test_arm_urdf_puts_the_palm_on_the_flange(urdfs, client):
    body = p.loadURDF(str(urdfs[1]), useFixedBase=True, physicsClientId=client)
    joints, links = by_name(client, body)
    arm_joints = [j for n, j in joints.items() if n.startswith("lbr_iiwa_joint_")]
    assert len(arm_joints) == 7
    assert links[PALM_LINK] > max(arm_joints)  # the gripper hangs off the arm
    rng = np.random.default_rng(3)
    for _ in range(5):
        for j in arm_joints:
            p.resetJointState(body, j, rng.uniform(-1.5, 1.5), physicsClientId=client)
        h = random_h_c(rng, 1)[0]
        for idx, name in enumerate(URDF_JOINT_NAMES):
            p.resetJointState(body, joints[name], h[idx], physicsClientId=client)
        flange = link_frame(client, body, links[DEFAULT_ARM_MOUNT.flange_link])
        palm = link_frame(client, body, links[PALM_LINK])
        offset = np.eye(4)
        offset[2, 3] = DEFAULT_ARM_MOUNT.flange_offset + SPEC.body.palm_thickness
        assert np.allclose(palm, flange @ offset, atol=1e-6)
        tip = np.linalg.inv(palm) @ link_frame(client, body, links[fingertip_frame(2)])
        assert np.allclose(tip[:3, 3], fingertip_position(2, h), atol=1e-6)
    # Meshes by absolute path into pybullet_data, not copied.
    text = urdfs[1].read_text()
    assert 'filename="/' in text and "pybullet_data/kuka_iiwa/meshes/link_7.stl" in text


def pin_configuration(model: pin.Model, values: dict[str, float]) -> np.ndarray:
    q = pin.neutral(model)
    for name, value in values.items():
        q[model.joints[model.getJointId(name)].idx_q] = value
    return q


def test_pinocchio_loads_both_and_agrees(urdfs):
    gripper = pin.buildModelFromUrdf(str(urdfs[0]))
    assert gripper.nq == 14
    assert {gripper.names[i] for i in range(1, gripper.njoints)} == set(URDF_JOINT_NAMES)
    geom = pin.buildGeomFromUrdf(gripper, str(urdfs[0]), pin.GeometryType.COLLISION)
    assert geom.ngeoms == 1 + N_FINGERS * (N_FLEXION + 1)  # palm disc + a box per link
    rp1 = gripper.getJointId("rp1")
    assert gripper.lowerPositionLimit[gripper.joints[rp1].idx_q] == pytest.approx(0.0)
    assert gripper.upperPositionLimit[gripper.joints[rp1].idx_q] == pytest.approx(np.pi / 2)
    data = gripper.createData()
    rng = np.random.default_rng(11)
    for h in random_h_c(rng, 10):
        q = pin_configuration(gripper, dict(zip(URDF_JOINT_NAMES, h, strict=True)))
        pin.framesForwardKinematics(gripper, data, q)
        palm = data.oMf[gripper.getFrameId(PALM_LINK)]
        assert np.allclose(palm.homogeneous, np.eye(4))
        for m in range(N_FINGERS):
            tip = data.oMf[gripper.getFrameId(fingertip_frame(m))].translation
            assert np.allclose(tip, fingertip_position(m, h), atol=1e-9)
    assert sum(i.mass for i in gripper.inertias) == pytest.approx(SPEC.mass, abs=1e-3)

    arm = pin.buildModelFromUrdf(str(urdfs[1]))
    assert arm.nq == 7 + 14
    arm_geom = pin.buildGeomFromUrdf(arm, str(urdfs[1]), pin.GeometryType.COLLISION)
    assert arm_geom.ngeoms == geom.ngeoms + 8  # the iiwa's 8 link meshes
    assert arm.existFrame(GRASP_FRAME) and arm.existFrame(fingertip_frame(0))


def test_pinocchio_and_pybullet_agree_on_the_arm(urdfs, client):
    """The host's arm model (Pinocchio) and the simulator (pybullet) read the same
    file: the grasp frame and the fingertips agree for random arm and hand joints."""
    model = pin.buildModelFromUrdf(str(urdfs[1]))
    data = model.createData()
    body = p.loadURDF(str(urdfs[1]), useFixedBase=True, physicsClientId=client)
    joints, links = by_name(client, body)
    rng = np.random.default_rng(5)
    for _ in range(5):
        values = {f"lbr_iiwa_joint_{i}": rng.uniform(-1.5, 1.5) for i in range(1, 8)}
        values.update(zip(URDF_JOINT_NAMES, random_h_c(rng, 1)[0], strict=True))
        for name, value in values.items():
            p.resetJointState(body, joints[name], value, physicsClientId=client)
        pin.framesForwardKinematics(model, data, pin_configuration(model, values))
        for frame in (GRASP_FRAME, fingertip_frame(0), fingertip_frame(1), fingertip_frame(2)):
            expected = data.oMf[model.getFrameId(frame)].homogeneous
            assert np.allclose(link_frame(client, body, links[frame]), expected, atol=1e-6)


def test_rp_joints_at_60_degrees_face_the_thumb():
    """Both RP joints at 60 deg turn fingers 1 and 2 to the side opposite the
    thumb: the parallel-gripper configuration, mirror symmetric about the x axis."""
    import numpy as np

    from rpgrip.host.finger_kinematics import finger_link_poses

    h = np.zeros(14)
    h[0] = h[1] = np.radians(60)
    x1 = finger_link_poses(1, h)[0, :3, 0]  # finger base +x: where the pad faces
    x2 = finger_link_poses(2, h)[0, :3, 0]
    assert x1 == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)  # facing the thumb (+x)
    assert x2 == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)
