"""Checking the camera's extrinsics against the arm (host/camera_calibration.py):
the fit, the correction file, the corrected camera, and the whole check on the
simulated cell, whose camera reports clouds 11.5 mm off (seed 0)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rpgrip.host.arm_model import ArmModel
from rpgrip.host.camera import CloudCapture
from rpgrip.host.camera_calibration import (
    CameraCalibrationError,
    CameraCorrection,
    CorrectedCamera,
    RegistrationError,
    calibrate_camera,
    calibration_poses,
    hand_surface,
    register,
)
from rpgrip.host.cell import Pose, default_cell
from rpgrip.host.files import FileFormatError


def _rigid(rotvec_deg: tuple[float, float, float], shift: tuple[float, float, float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    t[:3, 3] = shift
    return t


def _apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


@pytest.fixture(scope="module")
def model() -> ArmModel:
    return ArmModel()


def test_the_fit_finds_the_error_the_hand_was_seen_with(model: ArmModel) -> None:
    """The hand's surface at two arm poses, seen through a known error (1 deg, 8 mm)
    with 1 mm of noise, part of it hidden, and stray points of another body: the
    fit takes the seen points back onto the model to a fraction of a millimetre."""
    rng = np.random.default_rng(0)
    error = _rigid((0.6, -0.5, 0.55), (0.005, 0.006, -0.003))
    cell = default_cell()
    models, seen = [], []
    for q in (np.array(cell.arm.named("home")), np.array(cell.arm.named("home")) + 0.3):
        surface = hand_surface(model, q, np.zeros(14))
        models.append(surface)
        visible = surface[rng.random(len(surface)) < 0.4]  # a camera sees a part
        noisy = visible + rng.normal(scale=0.001, size=visible.shape)
        stray = surface.mean(axis=0) + rng.uniform(-0.2, 0.2, size=(200, 3))
        seen.append(_apply(np.linalg.inv(error), np.concatenate([noisy, stray])))
    fit = register(seen, models)
    probe = np.array([[0.0, 0.0, 0.03], [0.1, 0.1, 0.2]])
    assert np.abs(_apply(fit.transform @ np.linalg.inv(error), probe) - probe).max() < 5e-4
    assert fit.rms < 0.0015  # the noise, the strays left out
    with pytest.raises(RegistrationError, match="within"):
        register([seen[0] + 1.0], [models[0]])  # nothing near the model


def test_a_correction_round_trips_and_bad_files_are_refused(tmp_path: Path) -> None:
    c = CameraCorrection(_rigid((0.5, 0.0, 0.2), (0.004, -0.002, 0.007)), 0.0011, 4000, 4, "now")
    back = CameraCorrection.load(c.save(tmp_path / "c.json"))
    assert np.allclose(back.world_M_reported, c.world_M_reported)
    assert (back.rms, back.points, back.poses) == (c.rms, c.points, c.poses)
    assert back.shift == pytest.approx(np.linalg.norm([0.004, -0.002, 0.007]))
    assert np.degrees(back.turn) == pytest.approx(np.linalg.norm([0.5, 0.0, 0.2]))
    bad = tmp_path / "bad.json"
    for broken in (
        "{not json",
        json.dumps({**c.to_dict(), "kind": "rpgrip-sensor-model"}),
        json.dumps({**c.to_dict(), "version": 99}),
        json.dumps({**c.to_dict(), "world_M_reported": (2 * np.eye(4)).tolist()}),
        json.dumps({**c.to_dict(), "world_M_reported": [[1, 0], [0, 1]]}),
    ):
        bad.write_text(broken)
        with pytest.raises(FileFormatError):
            CameraCorrection.load(bad)
    with pytest.raises(FileFormatError):
        CameraCorrection.load(tmp_path / "missing.json")


class _Camera:
    def __init__(self, points: np.ndarray) -> None:
        self.points, self.closed = points, False

    def capture(self) -> CloudCapture:
        return CloudCapture(self.points.copy(), 1.0, Pose((0.4, 0.2, 0.45)), 2.0)

    def close(self) -> None:
        self.closed = True


def test_the_corrected_camera_moves_points_and_extrinsics() -> None:
    fix = CameraCorrection(_rigid((0.0, 0.0, 90.0), (0.01, 0.0, 0.0)))
    inner = _Camera(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    cam = CorrectedCamera(inner, fix)
    shot = cam.capture()
    assert np.allclose(shot.points, [[0.01, 1.0, 0.0], [0.01, 0.0, 1.0]])
    assert np.allclose(shot.camera_position, [0.01 - 0.2, 0.4, 0.45])
    assert (shot.stamp, shot.received) == (1.0, 2.0)
    cam.close()
    assert inner.closed


def test_the_check_on_the_simulated_cell_takes_the_cloud_to_within_2_mm() -> None:
    """The whole procedure over the wire: the arm puts the open hand at the poses,
    the camera (seed 0's extrinsic error: 11.5 mm at the workspace) captures, and
    the correction brings the table and a probe to within 2 mm of the truth."""
    from rpgrip.planner.execution import CAPTURE_Q
    from rpgrip.sim.grasp_experiment import host_cell
    from rpgrip.sim.simulator import SimOptions, Simulator

    options = SimOptions(scene="grasp", objects=[], seed=0, device_seed=0, home_q=tuple(CAPTURE_Q))
    with Simulator(options) as sim, host_cell(sim, None, camera=True) as cell:
        assert cell.camera is not None and sim.world is not None and sim.world.camera
        cam = sim.world.camera
        truth = cam.true_pose.matrix @ np.linalg.inv(cam.calibrated_pose.matrix)
        fix = calibrate_camera(cell.arm, cell.gripper, cell.camera, cell.cell)
        assert fix.poses >= 3 and fix.rms < 0.002
        probe = np.array([[0.0, 0.0, 0.03], [0.1, -0.05, 0.1]])
        reported = _apply(np.linalg.inv(truth), probe)
        assert np.linalg.norm(reported - probe, axis=1).min() > 0.008  # what is corrected
        assert np.linalg.norm(fix.apply(reported) - probe, axis=1).max() < 0.002
        table = CorrectedCamera(cell.camera, fix).capture().points
        near = (np.abs(table[:, :2]) < 0.12).all(axis=1) & (np.abs(table[:, 2]) < 0.02)
        assert abs(float(np.median(table[near, 2]))) < 0.002


def test_the_poses_look_at_the_hand_from_above_and_face_the_camera() -> None:
    cell = default_cell()
    poses = calibration_poses(cell)
    down = [p for p in poses if p[2, 2] < -0.99]
    up = [p for p in poses if p[2, 2] > 0]
    assert len(down) == 2 and len(up) == 4
    to_camera = np.asarray(cell.camera.eye) - up[0][:3, 3]
    angle = [np.degrees(np.arccos(p[:3, 2] @ to_camera / np.linalg.norm(to_camera))) for p in up]
    assert np.allclose(angle, 15.0, atol=1e-6)
    for p in poses:
        assert np.allclose(p[:3, :3].T @ p[:3, :3], np.eye(3), atol=1e-9)


def test_a_check_whose_poses_the_arm_cannot_reach_is_refused() -> None:
    """An arm that reaches none of the poses (here: every plan fails) gives a
    typed refusal naming why, not a correction fitted to nothing."""
    from types import SimpleNamespace

    from rpgrip.host.motion import PlanningFailed

    class Unreachable:
        def set_hand(self, h_c: np.ndarray) -> None:
            pass

        def move_to(self, pose: np.ndarray) -> None:
            raise PlanningFailed("IK for grasp_frame: no solution", "ik")

    gripper = SimpleNamespace(open=lambda: None,
                              joint_state=lambda: SimpleNamespace(h_c=np.zeros(14)))  # fmt: skip
    cam = _Camera(np.zeros((10, 3)))
    with pytest.raises(CameraCalibrationError, match=r"reached 0 of the calibration poses.*IK"):
        calibrate_camera(Unreachable(), gripper, cam, default_cell())  # type: ignore[arg-type]
