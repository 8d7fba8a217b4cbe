"""Eq. 2: the model and tracker transforms from tracked poses (synthetic truth)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rpgrip.host.calibration import CalibrationError, fit_from_tracker_poses
from rpgrip.host.finger_kinematics import finger_link_poses, fingertip_position
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import DEG, N_SENSORS


def random_pose(rng, rot_deg: float, trans_m: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rng.normal(0, rot_deg * DEG, 3)).as_matrix()
    t[:3, 3] = rng.normal(0, trans_m, 3)
    return t


def tracked(rng, truth: SensorModel, n: int, offsets, palm_offset, noise_m: float):
    counts = rng.uniform(250, 800, (n, N_SENSORS))
    motor = rng.uniform(0.5, 3.0, (n, 3))
    current = rng.uniform(0.0, 2.0, (n, 3))
    h = truth.estimate(counts, motor, current)
    cam_palm = np.stack([random_pose(rng, 30, 0.2) for _ in range(n)])
    cam_palm[:, :3, 3] += [0, 0, 0.6]
    palm_obs = cam_palm @ palm_offset
    links = {}
    for (finger, link), off in offsets.items():
        t = cam_palm @ finger_link_poses(finger, h)[:, link] @ off
        t[:, :3, 3] += rng.normal(0, noise_m, (n, 3))
        links[(finger, link)] = t
    return counts, motor, current, palm_obs, links


def test_tracker_fit_recovers_joint_angles():
    rng = np.random.default_rng(7)
    nominal = SensorModel.nominal()
    truth = SensorModel(
        gain=nominal.gain * rng.uniform(0.9, 1.1, N_SENSORS),
        offset=nominal.offset + rng.normal(0, 0.05, N_SENSORS),
        coupling=nominal.coupling + rng.normal(0, 0.05, nominal.coupling.shape),
    )
    # Trackers sit 1 cm off each link, mounted within ~1 degree / 1 mm of the drawing.
    drawn = {(f, k): np.eye(4) for f in range(3) for k in range(5)}
    for t in drawn.values():
        t[:3, 3] = [0.01, 0.0, 0.005]
    true_offsets = {k: v @ random_pose(rng, 1.0, 0.001) for k, v in drawn.items()}
    palm_offset = random_pose(rng, 1.0, 0.001)
    data = tracked(rng, truth, 120, true_offsets, palm_offset, noise_m=0.0005)
    fit = fit_from_tracker_poses(*data, nominal_link_M_tracker=drawn)
    assert fit.rms_position < 0.002
    counts = rng.uniform(250, 800, (200, N_SENSORS))
    motor = rng.uniform(0.5, 3.0, (200, 3))
    current = rng.uniform(0.0, 2.0, (200, 3))
    readings = (counts, motor, current)
    err = np.abs(fit.model.estimate(*readings) - truth.estimate(*readings))
    start = np.abs(nominal.estimate(*readings) - truth.estimate(*readings))
    assert np.median(err) < 1.5 * DEG
    assert np.median(err) < 0.3 * np.median(start)
    tips = [fingertip_position(f, fit.model.estimate(*readings)) for f in range(3)]
    true_tips = [fingertip_position(f, truth.estimate(*readings)) for f in range(3)]
    tip_err = np.linalg.norm(np.stack(tips) - np.stack(true_tips), axis=-1)
    assert np.median(tip_err) < 0.003  # fingertips within 3 mm


def test_tracker_fit_rejects_bad_input():
    rng = np.random.default_rng(8)
    model = SensorModel.nominal()
    offsets = {(0, 4): np.eye(4)}
    counts, motor, current, palm, links = tracked(rng, model, 20, offsets, np.eye(4), 0.0)
    links[(0, 4)][3, 0, 3] = np.nan
    with pytest.raises(CalibrationError, match="finite"):
        fit_from_tracker_poses(counts, motor, current, palm, links)
    with pytest.raises(CalibrationError, match="no tracked"):
        fit_from_tracker_poses(counts, motor, current, palm, {})
    with pytest.raises(CalibrationError, match="finger must be"):
        fit_from_tracker_poses(counts, motor, current, palm, {(5, 0): links[(0, 4)]})
