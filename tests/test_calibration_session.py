"""A short calibration session in the simulator, over the real wire: record, fit
eq. 2 from the trackers, and judge the model by ground truth on held-out grips."""

from __future__ import annotations

import numpy as np
import pytest

from rpgrip.host.calibration import fit_recording
from rpgrip.host.sensor_model import SensorModel
from rpgrip.sim.calibration_session import (
    CALIBRATION_OBJECTS,
    HELD_OUT_OBJECTS,
    CalibrationGrip,
    CalibrationSessionError,
    joint_errors,
    load_recording,
    record_calibration,
    spread_rows,
)

CAL = {o.label: o for o in CALIBRATION_OBJECTS}
HELD = {o.label: o for o in HELD_OUT_OBJECTS}
GRIPS = [
    CalibrationGrip("free_e0.3", None, (0.0, 0.0), 0.3),
    CalibrationGrip("free_e0.8", None, (60.0, 60.0), 0.8, travel=0.5),
    CalibrationGrip("bar_pinch", CAL["bar_30"], (60.0, 60.0), 0.5, tip_depth=0.015,
                    offset_x=-0.0095, kind="pinch"),
    CalibrationGrip("tube_env", CAL["tube_40"], (0.0, 0.0), 0.8, tip_depth=0.08, kind="envelope"),
    CalibrationGrip("can_env", CAL["can_55"], (0.0, 0.0), 0.3, tip_depth=0.08, kind="envelope"),
    CalibrationGrip("block_pinch", CAL["block_35x50"], (30.0, 30.0), 0.8, tip_depth=0.015,
                    kind="pinch"),
    # held out: other objects, other efforts
    CalibrationGrip("held_rod_pinch", HELD["rod_30"], (60.0, 60.0), 0.65, tip_depth=0.015,
                    offset_x=-0.0095, kind="pinch"),
    CalibrationGrip("held_bar_env", HELD["bar_45"], (0.0, 0.0), 0.4, tip_depth=0.08,
                    kind="envelope"),
]  # fmt: skip
N_CAL = 6
PAPER_TERMS = ("motor_rad", "h1", "h2", "one")  # eq. 1 as the paper writes it


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("cal") / "session.npz"
    record_calibration(path, seed=3, grips=GRIPS, stall_samples=4, sample_period=0.04)
    return load_recording(path)


def test_recording_has_what_rpgrip_calibrate_reads(recording):
    n = len(recording["counts"])
    assert recording["counts"].shape == (n, 8) and recording["motor"].shape == (n, 3)
    assert recording["palm_tracker"].shape == (n, 4, 4)
    assert {f"tracker_f{f}_l{k}" for f in range(3) for k in range(5)} <= set(recording)
    assert "reference" not in recording  # the fit must use the trackers, not the truth
    # every grip sampled, at the stall too
    for g in range(len(GRIPS)):
        assert np.sum((recording["grip"] == g) & recording["stalled"]) == 4
        assert np.sum(recording["grip"] == g) > 4


def test_calibrated_model_beats_nominal_on_held_out_grips(recording, tmp_path):
    cal_rows = np.flatnonzero(recording["grip"] < N_CAL)
    held_rows = np.flatnonzero(recording["grip"] >= N_CAL)
    fit = fit_recording(recording, spread_rows(cal_rows, 120))
    model = SensorModel.load(fit.model.save(tmp_path / "model.json"))
    paper = fit_recording(recording, spread_rows(cal_rows, 120), terms=PAPER_TERMS).model
    nominal = joint_errors(SensorModel.nominal(), recording, held_rows)
    calibrated = joint_errors(model, recording, held_rows)
    unsensed_nom = nominal["unsensed j3/j4"]
    unsensed_cal = calibrated["unsensed j3/j4"]
    unsensed_paper = joint_errors(paper, recording, held_rows)["unsensed j3/j4"]
    # On grips it never saw, the calibrated model beats the drawings' (the
    # spring shares, the mounting), and eq. 1's linear form without joint 2's
    # cam and the tendon's stretch (measured: p95 4.7 against 8.2 deg).
    assert unsensed_cal["p95"] < 0.5 * unsensed_nom["p95"]
    assert unsensed_cal["max"] < unsensed_nom["max"]
    assert unsensed_cal["p95"] < unsensed_paper["p95"]
    assert unsensed_cal["median"] < unsensed_paper["median"]
    # The sensed joints stay about as good as the datasheet's gains give.
    assert calibrated["sensed j1/j2"]["median"] < nominal["sensed j1/j2"]["median"] + 1.5
    assert calibrated["rp"]["max"] < 2.0


def test_errors_need_ground_truth(recording):
    data = {k: v for k, v in recording.items() if k != "sim_true_h_c"}
    with pytest.raises(CalibrationSessionError, match="ground truth"):
        joint_errors(SensorModel.nominal(), data)
