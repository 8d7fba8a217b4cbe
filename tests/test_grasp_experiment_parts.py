"""The end-to-end experiment's parts that need no simulator run: cloud capture,
taught palm poses, teaching again what did not hold, the Table 2 summary."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rpgrip.host.spec import DEFAULT_SPEC, N_JOINTS, N_RP
from rpgrip.planner.enclosure import EnclosureCheck
from rpgrip.planner.errors import EmptyCloudError
from rpgrip.planner.execution import (
    WORKSPACE_BOX,
    capture_object_cloud,
    lifted_pose,
    open_hand,
    pregrasp_pose,
)
from rpgrip.sim import jobs
from rpgrip.sim.grasp_experiment import (
    ExperimentConfig,
    format_table,
    learn_models,
    record_training,
    summarise,
)
from rpgrip.sim.teaching import TIP_CLEARANCE, TRAINING_GRASPS, TaughtGrasp, taught_grasps


def test_capture_keeps_only_the_workspace_and_drops_missing_depth():
    rng = np.random.default_rng(0)
    obj = rng.uniform([-0.03, -0.03, 0.01], [0.03, 0.03, 0.06], size=(500, 3))
    table = np.c_[rng.uniform(-0.3, 0.3, (400, 2)), np.zeros(400)]
    robot = rng.uniform([-0.4, -0.1, 0.4], [-0.2, 0.1, 0.6], size=(300, 3))
    nan = np.full((50, 3), np.nan)
    out = capture_object_cloud(np.vstack([obj, table, robot, nan]))
    assert out.shape == obj.shape
    assert np.isfinite(out).all()
    lo, hi = np.asarray(WORKSPACE_BOX[0]), np.asarray(WORKSPACE_BOX[1])
    assert ((out >= lo) & (out <= hi)).all()


def test_capture_of_an_empty_workspace_is_a_typed_error():
    table = np.c_[np.random.default_rng(1).uniform(-0.3, 0.3, (400, 2)), np.zeros(400)]
    with pytest.raises(EmptyCloudError, match="no object in view"):
        capture_object_cloud(table)


def test_poses_along_the_palm_normal_and_up():
    h_w = np.eye(4)
    h_w[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # palm down
    h_w[:3, 3] = (0.1, 0.0, 0.2)
    assert np.allclose(pregrasp_pose(h_w, 0.1)[:3, 3], (0.1, 0.0, 0.3))
    assert np.allclose(lifted_pose(h_w, 0.12)[:3, 3], (0.1, 0.0, 0.32))
    h_c = np.arange(14, dtype=float)
    assert np.array_equal(open_hand(h_c), np.r_[0.0, 1.0, np.zeros(12)])


def test_taught_palm_pose_follows_the_object_and_clears_the_table():
    taught = TaughtGrasp(1, "obj", "test", (60.0, 60.0), 0.02, offset_x=0.01, yaw_deg=90.0)
    obj = np.eye(4)
    obj[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    obj[:3, 3] = (0.05, -0.02, 0.03)
    palm = taught.palm_pose(obj, object_top=0.06)
    finger = sum(DEFAULT_SPEC.link_lengths)
    assert np.allclose(palm[:3, 2], (0, 0, -1))  # palm normal down
    thumb_yaw = np.degrees(np.arctan2(palm[1, 0], palm[0, 0]))
    assert thumb_yaw == pytest.approx(120.0)  # object yaw 30 + taught yaw 90
    offset = palm[:2, 3] - obj[:2, 3]
    assert np.allclose(offset, 0.01 * np.array([np.cos(np.radians(30)), np.sin(np.radians(30))]))
    assert palm[2, 3] == pytest.approx(0.06 - 0.02 + finger)
    low = taught.palm_pose(obj, object_top=0.01)  # tips would go into the table
    assert low[2, 3] == pytest.approx(TIP_CLEARANCE + finger)


def test_every_taught_grasp_meets_the_planners_clearance_rule():
    """On an object too low for its tip depth, each taught grasp still keeps the
    open hand above the table by the planner's margin: a grasp the operator taught
    must not be one the planner may never return."""
    cloud = np.random.default_rng(0).uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.01], (200, 3))
    check = EnclosureCheck(cloud, plane=(np.zeros(3), np.array([0.0, 0.0, 1.0])))
    for taught in TRAINING_GRASPS:
        palm = taught.palm_pose(np.eye(4), object_top=0.005)
        h_c = np.zeros(N_JOINTS)
        h_c[:N_RP] = np.radians(taught.rp_deg)
        assert check.clearance(palm, h_c) >= check.min_clearance + 0.0009, taught.name


def test_training_grasps_are_eight_on_six_objects_with_varied_rp():
    assert [g.number for g in TRAINING_GRASPS] == list(range(1, 9))
    from rpgrip.sim.objects import object_set

    train = {o.label for o in object_set("train")}
    assert {g.object for g in TRAINING_GRASPS} == train and len(train) == 6
    assert len({g.rp_deg for g in TRAINING_GRASPS}) >= 3
    with pytest.raises(KeyError):
        taught_grasps([9])


def test_a_grasp_that_did_not_hold_is_taught_again_and_left_out_if_it_never_holds(
    tmp_path, monkeypatch
):
    """Scripted teaching outcomes in place of the simulator: grasp 1 holds at once,
    grasp 2 on its third teaching, grasp 3 never (its second teaching crashes);
    each new teaching has a new seed."""
    seeds: list[int] = []

    def teach(kind, payload, timeout):
        assert kind == "record"
        seeds.append(payload["seed"])
        if payload["seed"] == 103:
            return {"crashed": "exit 1: boom"}
        n = payload["seed"] % 100
        held = n == 1 or (n == 2 and payload["seed"] >= 200)
        return {"grasp": f"grasp{n}", "path": payload["out"], "held": held,
                "reason": "held" if held else "dropped"}  # fmt: skip

    monkeypatch.setattr(jobs, "run_job", teach)
    config = ExperimentConfig(objects=[], grasps=(1, 2, 3), workers=1, work_dir=tmp_path,
                              sensor_model="nominal", camera_correction="none")  # fmt: skip
    records = record_training(config, log=lambda _m: None)
    assert sorted(seeds) == [1, 2, 3, 102, 103, 103, 202, 203]  # a crash is run twice
    assert [r["held"] for r in records] == [True, True, False]
    assert [r["teachings"] for r in records] == [1, 3, 3]
    assert records[1]["earlier_teachings"] == ["dropped", "dropped"]
    assert records[2]["earlier_teachings"] == ["crashed: exit 1: boom", "dropped"]
    assert "earlier_teachings" not in records[0]
    logged: list[str] = []
    with pytest.raises(RuntimeError, match="no demonstration held"):
        learn_models(config, records[2:], log=logged.append)
    assert "grasp3 left out" in logged[0] and "taught 3 times" in logged[0]


def _result(model: str, grasp: int | None, success: bool, reason: str) -> dict:
    name = None if grasp is None else f"g{grasp + 1}"
    return {"object": "o", "model_set": model, "grasp_name": name, "success": success,
            "reason": reason, "seconds": {"plan": 1.0}, "reconfigured": False}  # fmt: skip


def test_summary_counts_per_training_grasp_and_reasons():
    results = [
        _result("estimated", 0, True, "held"),
        _result("estimated", 0, False, "slipped"),
        _result("estimated", None, False, "no feasible grasp"),
        _result("optimised", 1, True, "held"),
        _result("optimised", 0, True, "held"),
        _result("optimised", 1, False, "dropped"),
    ]
    results[2]["searches"] = 2  # a second search that found none feasible either
    results[4]["searches"] = 2  # one that found the grasp that held
    s = summarise(results, ["estimated", "optimised"], ["g1", "g2"])
    assert s["estimated"]["searched_again"] == {"trials": 1, "successes": 0,
                                                "no_feasible_grasp": 1}  # fmt: skip
    assert s["optimised"]["searched_again"] == {"trials": 1, "successes": 1,
                                                "no_feasible_grasp": 0}  # fmt: skip
    assert s["estimated"]["successes"] == 1 and s["estimated"]["trials"] == 3
    assert s["estimated"]["per_grasp"]["g1"] == {"trials": 2, "successes": 1, "rate": 0.5}
    assert s["estimated"]["per_grasp"]["g2"]["rate"] is None
    assert s["estimated"]["failures"] == {"slipped": 1, "no feasible grasp": 1}
    assert s["optimised"]["rate"] == pytest.approx(2 / 3)
    table = format_table(s, ["g1", "g2"])
    assert "estimated" in table and "2/3" in table and "no feasible grasp 1" in table
    assert "optimised: a second search after none feasible in 1 trials: 1 held" in table
    head, *rows = table.splitlines()[:3]
    for row in rows:  # the overall rate sits under its heading, however wide it is
        assert row[head.index("all") :].startswith(f"{s[row.split()[0]]['successes']}/")


def test_a_cached_demonstration_is_reused_only_while_its_file_is_the_one_indexed(tmp_path):
    from rpgrip.sim.grasp_experiment import _file_digest, _recorded_intact

    demo = tmp_path / "grasp1.npz"
    demo.write_bytes(b"the demonstration as recorded")
    record = {"grasp": "grasp1", "path": str(demo), "sha256": _file_digest(demo)}
    assert _recorded_intact(record)
    demo.write_bytes(b"a later run's teaching of it")  # a run that broke off wrote over it
    assert not _recorded_intact(record)
    demo.unlink()
    assert not _recorded_intact(record)
    assert not _recorded_intact({"grasp": "grasp1", "path": str(demo)})  # an index of old


def test_two_runs_compare_only_what_both_reached():
    from rpgrip.sim.grasp_experiment import compare_reports

    def trial(obj, reason, chosen):
        fp = {"object_pose": "p", "cloud": "c", "candidates": "k"} | (
            {"chosen": chosen} if chosen else {}
        )
        return {"object": obj, "pose": 0, "model_set": "optimised", "success": reason == "held",
                "reason": reason, "fingerprints": fp}  # fmt: skip

    a = {"trials": [trial("a", "held", "x"), trial("b", "no feasible grasp", None),
                    trial("c", "dropped", "y"), trial("d", "dropped", "z")]}  # fmt: skip
    b = {"trials": [trial("a", "held", "x"), trial("b", "no feasible grasp", None),
                    trial("c", "collision", "y"), trial("d", "held", "w")]}  # fmt: skip
    c = compare_reports(a, b)
    assert c["identical"]["chosen"] == 2 and c["compared"]["chosen"] == 3  # b chose none, twice
    assert c["identical"]["cloud"] == 4 == c["compared"]["cloud"]
    assert (c["outcomes_agree"], c["reasons_agree"]) == (3, 2)
    assert [d["object"] for d in c["differ"]] == ["c", "d"]
    assert c["differ"][1]["differ"] == ["chosen"]
