"""`rpgrip learn` and `rpgrip plan` as subprocesses, on the synthetic test object."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from planner_objects import CAMERA, ellipsoid_cloud, pose_error

from rpgrip.host.motor_command import MotorCommand
from rpgrip.planner.demonstration import Demonstration
from rpgrip.planner.enclosure import DEFAULT_CLEARANCE
from rpgrip.planner.model import GraspModel
from rpgrip.planner.pointcloud import save_cloud

MOTOR = MotorCommand(travel_m={1: 0.012, 2: 0.010, 3: 0.010}, current_a={1: 0.6, 2: 0.4, 3: 0.4})
RPGRIP = [sys.executable, "-m", "rpgrip.host.cli"]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RPGRIP, *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    Demonstration(ellipsoid_cloud(), CAMERA, np.eye(4), np.zeros(14), MOTOR, "ellipsoid").save(
        d / "demo.npz"
    )
    r = _run("learn", str(d / "demo.npz"), "--out", str(d / "model.npz"), "--seed", "1")
    assert r.returncode == 0, r.stderr
    assert "1 grasps" in r.stdout
    return d / "model.npz"


def test_learn_then_plan(model_file: Path, tmp_path: Path) -> None:
    m = GraspModel.load(model_file)
    assert m.demonstrations[0] == {"file": "demo.npz", "object": "ellipsoid"} and not m.optimised
    save_cloud(tmp_path / "cloud.ply", ellipsoid_cloud(seed=2))
    out = tmp_path / "grasps.json"
    cam = [str(v) for v in CAMERA]
    r = _run("plan", "--model", str(model_file), "--cloud", str(tmp_path / "cloud.ply"),
             "--camera", *cam, "--top", "3", "--seed", "4", "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    cands = res["candidates"]
    assert 1 <= len(cands) <= 3 and res["report"]["features_seconds"] > 0
    dp, ang = pose_error(np.asarray(cands[0]["h_w"]), np.eye(4))
    assert dp < 0.010 and ang < 20.0, (dp, ang)
    assert cands[0]["motor"]["travel_m"]["1"] == 0.012


def test_plan_on_a_support_keeps_the_open_hand_above_it(model_file: Path, tmp_path: Path) -> None:
    """--support-height: every grasp written clears the table with its open hand;
    a table above the object leaves no grasp, a typed error and no file."""
    save_cloud(tmp_path / "cloud.ply", ellipsoid_cloud(seed=2))
    cam = [str(v) for v in CAMERA]
    out = tmp_path / "grasps.json"
    base = ["plan", "--model", str(model_file), "--cloud", str(tmp_path / "cloud.ply"),
            "--camera", *cam, "--top", "3", "--seed", "4", "--out", str(out)]  # fmt: skip
    r = _run(*base, "--support-height", "-0.2")
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["support_height"] == -0.2 and res["candidates"]
    assert all(c["clearance"] >= DEFAULT_CLEARANCE for c in res["candidates"]), res["candidates"]
    out.unlink()
    top = float(ellipsoid_cloud(seed=2)[:, 2].max())
    r = _run(*base, "--support-height", f"{top + 0.1:.3f}")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "NoFeasibleGraspError" in r.stderr and "support" in r.stderr, r.stderr
    assert not out.exists()


def _ply(path: Path, rows: list[str]) -> Path:
    head = ["ply", "format ascii 1.0", f"element vertex {len(rows)}",
            "property float x", "property float y", "property float z", "end_header"]  # fmt: skip
    path.write_text("\n".join(head + rows) + "\n")
    return path


@pytest.mark.parametrize(
    ("rows", "message"),
    [(["nan 0 0"] * 30 + ["0 0 1"] * 30, "NaN"), ([], "empty")],
)
def test_plan_bad_cloud_exits_2(
    model_file: Path, tmp_path: Path, rows: list[str], message: str
) -> None:
    cloud = _ply(tmp_path / "bad.ply", rows)
    r = _run("plan", "--model", str(model_file), "--cloud", str(cloud), "--out",
             str(tmp_path / "g.json"))  # fmt: skip
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rpgrip: ") and message in lines[0], lines
    assert not (tmp_path / "g.json").exists()


def test_learn_bad_demo_and_missing_model_exit_2(tmp_path: Path) -> None:
    (tmp_path / "x.npz").write_bytes(b"junk")
    r = _run("learn", str(tmp_path / "x.npz"), "--out", str(tmp_path / "m.npz"))
    assert r.returncode == 2 and "DemonstrationFileError" in r.stderr
    save_cloud(tmp_path / "c.ply", ellipsoid_cloud(2000))
    r = _run("plan", "--model", str(tmp_path / "none.npz"), "--cloud", str(tmp_path / "c.ply"),
             "--out", str(tmp_path / "g.json"))  # fmt: skip
    assert r.returncode == 2 and "ModelFileError" in r.stderr and "no such" in r.stderr
