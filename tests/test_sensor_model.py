"""Sensor model (eq. 1) and its calibration recover known parameters."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rpgrip.host.calibration import CalibrationError, fit_from_joint_angles
from rpgrip.host.files import FileFormatError, write_json_atomic
from rpgrip.host.sensor_model import COUPLING_TERMS, UNSENSED, SensorModel
from rpgrip.host.spec import N_SENSORS


def true_model(rng: np.random.Generator) -> SensorModel:
    return SensorModel(
        gain=rng.uniform(0.001, 0.003, N_SENSORS),
        offset=rng.uniform(-0.3, 0.1, N_SENSORS),
        coupling=rng.uniform(-0.5, 0.5, (len(UNSENSED), len(COUPLING_TERMS))),
    )


def synthetic(model: SensorModel, n: int, rng: np.random.Generator, noise: float = 0.0):
    counts = rng.uniform(50, 1000, (n, N_SENSORS))
    motor = rng.uniform(0.0, 3.0, (n, 3))
    current = rng.uniform(0.0, 2.0, (n, 3))
    reference = model.estimate(counts, motor, current) + rng.normal(0, noise, (n, 14))
    return counts, motor, current, reference


def test_fit_recovers_exact_parameters():
    rng = np.random.default_rng(1)
    truth = true_model(rng)
    fitted = fit_from_joint_angles(*synthetic(truth, 200, rng))
    np.testing.assert_allclose(fitted.gain, truth.gain, rtol=1e-9)
    np.testing.assert_allclose(fitted.offset, truth.offset, atol=1e-9)
    np.testing.assert_allclose(fitted.coupling, truth.coupling, atol=1e-8)


def test_fit_with_noise_predicts_within_noise():
    rng = np.random.default_rng(2)
    truth = true_model(rng)
    fitted = fit_from_joint_angles(*synthetic(truth, 500, rng, noise=0.01))
    counts, motor, current, _ = synthetic(truth, 100, rng)
    err = np.abs(fitted.estimate(counts, motor, current) - truth.estimate(counts, motor, current))
    assert err.max() < 0.01  # the fit averages the 0.01 rad noise down


def test_estimate_is_batched():
    rng = np.random.default_rng(3)
    model = true_model(rng)
    counts, motor, current, _ = synthetic(model, 10, rng)
    batch = model.estimate(counts, motor, current)
    one = np.stack(
        [model.estimate(c, m, i) for c, m, i in zip(counts, motor, current, strict=True)]
    )
    np.testing.assert_allclose(batch, one)
    assert batch.shape == (10, 14)


def test_degenerate_data_is_refused():
    rng = np.random.default_rng(4)
    counts, motor, current, reference = synthetic(true_model(rng), 50, rng)
    counts[:, 3] = 512.0  # one joint never moved
    with pytest.raises(CalibrationError, match="A3"):
        fit_from_joint_angles(counts, motor, current, reference)
    with pytest.raises(CalibrationError, match="too few"):
        fit_from_joint_angles(counts[:3], motor[:3], current[:3], reference[:3])
    reference[0, 0] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        fit_from_joint_angles(counts, motor, current, reference)


def test_file_round_trip_and_bad_files(tmp_path):
    model = true_model(np.random.default_rng(5))
    path = model.save(tmp_path / "cal.json")
    loaded = SensorModel.load(path, gripper="rpgrip-3f-2rp")
    np.testing.assert_array_equal(loaded.gain, model.gain)
    with pytest.raises(FileFormatError, match="calibrated for"):
        SensorModel.load(path, gripper="other-gripper")
    data = json.loads(path.read_text())
    data["gain"] = data["gain"][:3]
    (tmp_path / "short.json").write_text(json.dumps(data))
    with pytest.raises(FileFormatError, match="shape"):
        SensorModel.load(tmp_path / "short.json")
    (tmp_path / "corrupt.json").write_text(path.read_text()[:40])
    with pytest.raises(FileFormatError, match="not a readable JSON"):
        SensorModel.load(tmp_path / "corrupt.json")
    data["version"] = 99
    (tmp_path / "future.json").write_text(json.dumps(data))
    with pytest.raises(FileFormatError, match="version 99"):
        SensorModel.load(tmp_path / "future.json")
    with pytest.raises(FileFormatError, match="no such file"):
        SensorModel.load(tmp_path / "missing.json")


def test_failed_save_keeps_the_old_file(tmp_path):
    model = true_model(np.random.default_rng(6))
    path = model.save(tmp_path / "cal.json")
    before = path.read_text()
    with pytest.raises(ValueError):  # NaN is refused mid-write
        write_json_atomic(path, {"kind": "x", "v": float("nan")})
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]


def test_calibrate_command_fits_a_recording(tmp_path):
    from rpgrip.host.cli import main

    rng = np.random.default_rng(9)
    truth = true_model(rng)
    counts, motor, current, reference = synthetic(truth, 100, rng)
    np.savez(tmp_path / "rec.npz", counts=counts, motor=motor, current=current,
             reference=reference)  # fmt: skip
    assert main(["calibrate", str(tmp_path / "rec.npz"), "--out", str(tmp_path / "cal.json")]) == 0
    model = SensorModel.load(tmp_path / "cal.json")
    np.testing.assert_allclose(model.gain, truth.gain, rtol=1e-8)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert main(["calibrate", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()


def test_nominal_model_takes_the_tendon_stretch_off_the_distal_joints():
    """The same motor angle under more current has stretched the tendon more:
    joints 3 and 4 took up less of it (the nominal model's physics)."""
    model = SensorModel.nominal()
    counts = np.full(N_SENSORS, 512.0)
    motor = np.full(3, 2.0)
    slack = model.estimate(counts, motor, np.zeros(3))
    pulling = model.estimate(counts, motor, np.full(3, 1.0))
    distal = [idx for idx, *_ in UNSENSED]
    assert np.all(pulling[distal] < slack[distal])
    sensed = [i for i in range(14) if i not in distal]
    np.testing.assert_array_equal(pulling[sensed], slack[sensed])
