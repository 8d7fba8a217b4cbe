"""The end-to-end pipeline, short: one demonstration recorded in the simulator,
its optimised model learned, one trial on a novel object, the report written.
Everything runs as it does in `rpgrip bench grasp`: worker processes, the
simulator's device endpoints, the host SDK over ptys, ground-truth judging."""

from __future__ import annotations

import json

from rpgrip.sim.grasp_experiment import (
    ExperimentConfig,
    cached_demonstrations,
    format_table,
    hand_ceiling,
    run_experiment,
)
from rpgrip.sim.objects import parse_object_line

OUTCOMES = {"held", "slipped", "dropped", "collision", "no feasible grasp", "approach failed",
            "RP not locked", "lift failed", "reconfiguration failed",
            "grip not settled"}  # fmt: skip
GRIPPED = {"held", "slipped", "dropped", "collision", "lift failed"}  # after the grip


def test_one_demonstration_one_object_one_trial(tmp_path):
    # The plum envelope (grasp 4) on the cube: through the nominal sensor model the
    # balanced marker pinch's (grasp 1) demonstration may touch none of its seen points.
    obj = parse_object_line("ycb:077_rubiks_cube")
    config = ExperimentConfig(
        objects=[obj], poses=1, seed=0, models=("optimised",), workers=1,
        work_dir=tmp_path, grasps=(4,), snapshots=1,
        sensor_model="nominal",  # the calibration session has its own test
    )  # fmt: skip
    report = run_experiment(config, log=lambda _m: None)

    # The camera was checked against the arm (seed 0's extrinsic error: 11.5 mm at
    # the workspace), and the plum's scan followed to where the hand holds it.
    fix = report["camera_correction"]
    assert 8.0 < fix["shift_mm"] < 15.0 and fix["rms_mm"] < 2.0, fix
    (demo,) = report["demonstrations"]
    assert demo["held"], demo  # the taught grasp itself lifts and holds its object
    assert demo["cloud_points"] > 100
    assert demo["not_followed"] == "" and demo["cloud_error_mm"] < 3.0, demo
    assert demo["verdict"] == {"0": "stalled", "1": "stalled", "2": "stalled"}

    (trial,) = report["trials"]
    assert trial["reason"] in OUTCOMES, trial  # the pipeline ran; no crash, no device error
    # One demonstration read through the nominal sensor model may leave no
    # candidate that meets its enclosure rule (none ranked at all), or only
    # candidates the arm cannot reach collision-free: both are no feasible grasp.
    if trial["candidates"] == 0:
        assert trial["reason"] == "no feasible grasp", trial
    elif trial["reason"] == "no feasible grasp":
        assert "is reachable collision-free" in trial["message"], trial
    assert trial["seconds"]["plan"] > 0 and trial["seconds"]["total"] > trial["seconds"]["plan"]
    if trial["reason"] != "no feasible grasp":
        assert trial["grasp_name"] == "grasp4"
    # The first snapshot is taken at the grip: a trial that ended before it (the
    # approach, the reconfiguration, a grip that did not settle or latch) has none.
    assert bool(trial["snapshots"]) == (trial["reason"] in GRIPPED), trial

    s = report["summary"]["optimised"]
    assert s["trials"] == 1 and s["successes"] == int(trial["success"])
    on_disk = json.loads((tmp_path / "report.json").read_text())
    assert on_disk["summary"] == report["summary"]
    assert (tmp_path / "success.png").stat().st_size > 5_000
    assert (tmp_path / "kinaesthetic" / "kinaesthetic.png").is_file()
    assert "optimised" in format_table(report["summary"], report["grasp_names"])

    # The instrument: what the seed must repeat is fingerprinted, the pace is
    # reported, and the hand's ceiling and the demonstrations are reused.
    assert set(trial["fingerprints"]) >= {"object_pose", "cloud"}
    if trial["reason"] != "no feasible grasp":  # the physics runs once a grasp is chosen
        assert trial["achieved_rtf"] > 0
    (placed,) = report["ceiling"]
    assert [t["grasps"] for t in placed["types"]] == [[4]]
    assert placed["types"][0]["reason"] in OUTCOMES, placed
    assert report["hand_ceiling"]["object_poses"] == 1
    assert report["object_poses"][0]["ceiling_held_by"] == placed["held_by"]
    again, how = hand_ceiling(config, log=lambda _m: None)
    assert again == report["ceiling"] and (how["cached"], how["run"]) == (1, 0)
    records, reused = cached_demonstrations(config, log=lambda _m: None)
    assert reused and records == report["demonstrations"]
