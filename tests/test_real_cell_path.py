"""The real cell's path with the simulator as its backend, process to process:
`rpgrip sim` serves the devices; `rpgrip teach` records a demonstration while
this test plays the person (it sets nothing by hand: RP 0, and it moves the arm
over its own connection, as a person with the pendant); `rpgrip learn` takes
it; `rpgrip grasp` grasps with the model in a fresh cell; and the benchmark's
trial goes through the same `grasp_object`."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from rpgrip_process import rpgrip_endpoints

from rpgrip.host.arm_driver import SimArmDriver
from rpgrip.host.camera import SimCamera
from rpgrip.host.cell import default_cell
from rpgrip.host.motion import Arm
from rpgrip.host.spec import N_JOINTS
from rpgrip.planner.demonstration import Demonstration
from rpgrip.planner.execution import capture_object_cloud, object_obstacle
from rpgrip.planner.grasp_optimisation import NoFeasibleGraspError
from rpgrip.planner.model import GraspModel, plan_grasps
from rpgrip.sim.teaching import taught_grasps

CLI = [sys.executable, "-m", "rpgrip.host.cli"]
OBJECT = "ycb:018_plum"
ATTEMPTS = 3
ENVELOPE = taught_grasps([4])[0]  # three-finger enveloping at RP 0/0: nothing turned by hand


def _place_hand_as_a_person(ends: dict) -> np.ndarray:
    """What the person does with the pendant: look at the object (the camera),
    put the open hand over it as the envelope is taught, pre-grasp first."""
    with SimCamera(ends["camera_endpoint"]) as camera:
        shot = camera.capture()
    cloud = capture_object_cloud(shot.points)
    palm = ENVELOPE.palm_pose_on(cloud)
    with SimArmDriver(ends["arm_endpoint"]) as driver:
        arm = Arm(driver, obstacles=default_cell().obstacles())
        arm.set_hand(np.zeros(N_JOINTS))
        arm.set_target(object_obstacle(cloud))  # the way in goes round the object
        arm.approach(palm, 0.10)
    return palm


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, np.ndarray]:
    """`rpgrip teach` on `rpgrip sim`, then `rpgrip learn`: (demo, model, placed palm)."""
    tmp = tmp_path_factory.mktemp("teach")
    demo, model = tmp / "demo.npz", tmp / "model.npz"
    extra = ["--scene", "train", "--object", OBJECT, "--realtime-factor", "2"]
    with rpgrip_endpoints("sim", tmp / "e.json", extra=extra) as ends:
        proc = subprocess.Popen(
            [*CLI, "teach", "--endpoints", str(tmp / "e.json"), "--out", str(demo),
             "--effort", str(ENVELOPE.effort), "--object", "018_plum"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        assert proc.stdin is not None and proc.stdout is not None
        lines: list[str] = []
        palm = None
        # Answer each question when it is asked (the teach process says what to do).
        killer = threading.Timer(300.0, proc.kill)  # a hang fails the test, not CI
        killer.start()
        try:
            for line in proc.stdout:
                lines.append(line)
                if line.rstrip().endswith("[Enter]"):
                    if "place the open hand" in line:
                        palm = _place_hand_as_a_person(ends)
                    proc.stdin.write("\n")
                    proc.stdin.flush()
            proc.wait(timeout=60)
        finally:
            killer.cancel()
        out = "".join(lines)
        assert proc.returncode == 0, out
        assert palm is not None, out
        assert "demonstration written to" in out and "RP latches locked" in out, out
    learned = subprocess.run([*CLI, "learn", str(demo), "--out", str(model)],
                             capture_output=True, text=True, timeout=300)  # fmt: skip
    assert learned.returncode == 0, learned.stdout + learned.stderr
    return demo, model, palm


def test_teach_writes_a_demonstration_that_learns_and_plans(taught) -> None:
    demo_path, model_path, palm = taught
    demo = Demonstration.load(demo_path)
    assert demo.object_name == "018_plum" and len(demo.cloud) > 100
    # h_w is the arm's measured pose (FK), where the person put the hand.
    assert np.linalg.norm(demo.h_w[:3, 3] - palm[:3, 3]) < 0.01
    assert np.degrees(np.abs(demo.h_c[:2])).max() < 5.0  # RP 0/0 as set
    assert np.degrees(demo.h_c[2:]).max() > 10.0  # the fingers closed round the plum
    # It is what a recorded demonstration is (the scripted operator's, through the
    # same `teach`): the same fields, a model with contact models on the fingers
    # that closed round the plum, and grasps planned on its own cloud. (Whether
    # the planner finds the taught pose again is the planner's recall, issue 15:
    # on five teachings it came within 1 cm three times and 13 cm twice, and on
    # some it finds no grasp as deep as the taught one.)
    recorded = Demonstration(demo.cloud, demo.camera, demo.h_w, demo.h_c, demo.motor,
                             demo.object_name)  # fmt: skip
    assert demo.metadata().keys() == recorded.metadata().keys()
    assert set(demo.motor.travel_m) == {0, 1, 2}
    model = GraspModel.load(model_path)
    (grasp,) = model.grasps
    assert len({c.link for c in grasp.contacts.models}) >= 3
    table = np.array([[*demo.cloud[:, :2].mean(axis=0), 0.0]])  # the table top's plane
    try:
        candidates = plan_grasps(model, demo.cloud, camera=demo.camera, support=table,
                                 rng=np.random.default_rng(0))  # fmt: skip
    except NoFeasibleGraspError as exc:  # the planner's verdict, typed (issue 15's recall)
        assert "as deep as its demonstration did" in str(exc)
    else:
        assert candidates and all(c.grasp == 0 and np.isfinite(c.log_likelihood)
                                  for c in candidates)  # fmt: skip


def test_rpgrip_grasp_on_the_simulators_endpoints(taught, tmp_path: Path) -> None:
    """The taught envelope on its own object: the hand closes on it, lifts, and by
    its own tendons still holds it, and the exit status says so. Execution after
    the capture depends on timing, as on a cell (the plum can roll), so a person
    would try again: up to ATTEMPTS fresh cells, each attempt's report checked."""
    _, model, _ = taught
    held = []
    for k in range(ATTEMPTS):
        out = tmp_path / f"attempt{k}.json"
        extra = ["--scene", "grasp", "--object", OBJECT, "--seed", str(3 + k),
                 "--realtime-factor", "2"]  # fmt: skip
        with rpgrip_endpoints("sim", tmp_path / f"e{k}.json", extra=extra):
            run = subprocess.run(
                [*CLI, "grasp", "--endpoints", str(tmp_path / f"e{k}.json"), "--model",
                 str(model), "--json", str(out)],
                capture_output=True, text=True, timeout=400,
            )  # fmt: skip
        attempt = json.loads(out.read_text())
        assert run.returncode == (0 if attempt["holding"] else 1), run.stdout + run.stderr
        assert {"capture", "plan", "choose", "approach_grip"} <= set(attempt["seconds"]), attempt
        assert attempt["candidates"] > 0 and attempt["grasp"] == 0, attempt
        assert attempt["holding"] == (len(attempt["held_by"]) >= 2), attempt
        held.append(attempt["holding"])
        if attempt["holding"]:
            assert attempt["lifted"] and attempt["reason"] == "", attempt
            break
    assert any(held), held


def test_a_benchmark_trial_is_the_sdk_call_plus_ground_truth(taught, monkeypatch) -> None:
    """`rpgrip bench grasp`'s trial runs `grasp_object` on the simulator's
    endpoints, and what it reports of the attempt is the attempt's."""
    from rpgrip.planner import grasp_sequence
    from rpgrip.sim.grasp_experiment import TrialSpec, run_trial

    _, model, _ = taught
    calls: list[tuple[object, grasp_sequence.GraspAttempt]] = []
    real = grasp_sequence.grasp_object

    def spy(*args, **kwargs):
        attempt = real(*args, **kwargs)
        calls.append((kwargs.get("observer"), attempt))
        return attempt

    monkeypatch.setattr(grasp_sequence, "grasp_object", spy)
    spec = TrialSpec(OBJECT, "018_plum", pose=0, seed=3, model_set="estimated",
                     model_path=str(model), real_time_factor=2.0)  # fmt: skip
    res = run_trial(spec)
    ((observer, attempt),) = calls
    assert observer is not None  # the benchmark's ground truth rides on the observer
    assert (res.candidates, res.rank, res.grasp) == (attempt.candidates, attempt.rank,
                                                     attempt.grasp)  # fmt: skip
    assert res.rp_target_deg == attempt.rp_target_deg
    assert {k: v for k, v in res.seconds.items() if k in attempt.seconds} == attempt.seconds
    assert set(res.fingerprints) >= {"object_pose", "cloud", "candidates"}
    assert ("chosen" in res.fingerprints) == (attempt.rank is not None)
    # Only the judge's verdict is added: held, slipped, dropped, or pushed away.
    if attempt.lifted:
        assert res.reason in ("held", "slipped", "dropped", "collision"), res
    else:
        assert res.reason == attempt.reason and not res.success


def test_a_second_search_follows_a_first_that_finds_no_feasible_grasp(taught, monkeypatch) -> None:
    """The sequence tries `SEARCHES` in turn: after a search that gives no grasp
    the arm can take (here one whose feasibility filter refuses every pose), the
    next one plans again, and the attempt says how many ran. With that search
    alone, the attempt is a 'no feasible grasp' after one search."""
    from rpgrip.planner import grasp_sequence
    from rpgrip.sim.grasp_experiment import TrialSpec, run_trial

    _, model, _ = taught
    refuses_all = {"feasible": lambda h_w: False}
    spec = TrialSpec(OBJECT, "018_plum", pose=0, seed=3, model_set="estimated",
                     model_path=str(model), real_time_factor=2.0)  # fmt: skip
    monkeypatch.setattr(grasp_sequence, "SEARCHES", (refuses_all,))
    alone = run_trial(spec)
    assert (alone.reason, alone.searches, alone.candidates) == ("no feasible grasp", 1, 0), alone
    monkeypatch.setattr(grasp_sequence, "SEARCHES", (refuses_all, {}))
    res = run_trial(spec)
    assert res.searches == 2, res
    if res.reason != "no feasible grasp":  # the second search's own verdict may be that
        assert res.candidates > 0 and res.rank is not None and res.grasp == 0, res


def test_rpgrip_calibrate_camera_on_the_simulators_endpoints(tmp_path: Path) -> None:
    """`rpgrip calibrate-camera` shows the hand to the simulator's camera (its
    extrinsics carry the seed's error) and writes the correction that `rpgrip
    teach` and `rpgrip grasp` take."""
    from rpgrip.host.camera_calibration import CameraCorrection

    extra = ["--scene", "grasp", "--object", OBJECT, "--seed", "0", "--realtime-factor", "2"]
    with rpgrip_endpoints("sim", tmp_path / "e.json", extra=extra):
        run = subprocess.run(
            [*CLI, "calibrate-camera", "--endpoints", str(tmp_path / "e.json"),
             "--out", str(tmp_path / "camera.json")],
            capture_output=True, text=True, timeout=400,
        )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    fix = CameraCorrection.load(tmp_path / "camera.json")
    assert fix.shift > 0.003 and fix.rms < 0.002 and fix.poses >= 3, run.stdout
    assert "camera correction written to" in run.stdout
