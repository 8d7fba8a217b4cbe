"""The work cell as data: the shipped cell file, its round trip, and typed errors
that name the bad field; the simulator builds its world from the same file."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from rpgrip.host.camera import CameraUnavailable, RealSenseCamera, open_camera
from rpgrip.host.cell import Cell, CellError, default_cell, load_cell
from rpgrip.host.endpoints import Endpoints, EndpointsError
from rpgrip.sim.world import World


def _default() -> dict:
    return copy.deepcopy(default_cell().to_dict())


def test_the_default_cell_round_trips_exactly(tmp_path: Path) -> None:
    cell = default_cell()
    assert cell.elements == ("table", "fixture", "cage", "camera_stand")
    assert len(cell.obstacles()) == 2 + 6 + 2
    assert cell.arm.named("capture") != cell.arm.named("home")
    path = cell.save(tmp_path / "cell.json")
    again = Cell.load(path)
    assert again.to_dict() == cell.to_dict()
    assert [o.to_dict() for o in again.obstacles()] == [o.to_dict() for o in cell.obstacles()]
    assert load_cell(None) is default_cell() and load_cell(path).to_dict() == cell.to_dict()


@pytest.mark.parametrize(
    ("change", "field", "says"),
    [
        (lambda d: d["camera"]["intrinsics"].pop("width"), "camera.intrinsics.width", "missing"),
        (lambda d: d["support"].update(size=[1.2, 0.8]), "support.size", "list of 3"),
        (lambda d: d["fixture"].update(radius=-0.01), "fixture.radius", "positive"),
        (
            lambda d: d["camera"]["intrinsics"].update(fov_deg=200),
            "camera.intrinsics.fov_deg",
            "between 1 and 170",
        ),
        (lambda d: d["arm"]["named_poses"].pop("capture"), "arm.named_poses.capture", "missing"),
        (
            lambda d: d["arm"]["named_poses"].update(home=[0.0] * 6),
            "arm.named_poses.home",
            "list of 7",
        ),
        (
            lambda d: d["obstacles"]["cage"][0].update(shape="cone"),
            "obstacles.cage[0].shape",
            "one of box",
        ),
        (
            lambda d: d["workspace"].update(box_max=[0.1, 0.1, -1.0]),
            "workspace.box_max",
            "above box_min",
        ),
        (
            lambda d: d["camera"]["extrinsics"].update(
                eye=[0.0, 0.0, 0.03], target=[0.0, 0.0, 0.03]
            ),
            "camera.extrinsics",
            "coincide",
        ),
        (lambda d: d.update(tabel={}), "tabel", "is not a field here"),
        (lambda d: d["fixture"].update(heigth=0.2), "fixture.heigth", "did you mean 'height'"),
        (
            lambda d: d["arm"]["base_pose"].update(quaternoin=[0, 0, 0, 1]),
            "arm.base_pose.quaternoin",
            "is not a field here",
        ),
        (lambda d: d.update(version=9), "version", "reads version 1"),
        (lambda d: d["support"].update(top_z=float("nan")), "support.top_z", "finite number"),
    ],
)
def test_a_bad_field_is_named(tmp_path: Path, change, field: str, says: str) -> None:
    data = _default()
    change(data)
    path = tmp_path / "cell.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CellError) as err:
        Cell.load(path)
    assert err.value.field == field
    assert str(path) in str(err.value) and says in str(err.value)


def test_a_missing_or_unreadable_cell_file_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(CellError, match="no such cell file"):
        Cell.load(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CellError, match="not a readable JSON file"):
        Cell.load(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[]")
    with pytest.raises(CellError, match="must be a JSON object"):
        Cell.load(tmp_path / "list.json")


def test_the_simulator_builds_its_world_from_the_cell_file(tmp_path: Path) -> None:
    data = _default()
    data["fixture"]["position"] = [-0.25, 0.20]
    data["obstacles"]["shelf"] = [{"name": "shelf", "shape": "box", "size": [0.2, 0.1, 0.3],
                                   "pose": {"position": [0.3, -0.25, 0.15]}}]  # fmt: skip
    path = tmp_path / "cell.json"
    path.write_text(json.dumps(data))
    cell = Cell.load(path)
    with World(cell=cell) as world:
        for element in cell.elements:
            world.add_element(element)
        built = {o.name: o for o in world.obstacles()}
    assert np.allclose(built["fixture"].pose.position[:2], (-0.25, 0.20))
    assert built["shelf"].size == (0.2, 0.1, 0.3)
    assert set(built) == {o.name for o in cell.obstacles()}


def test_endpoints_name_the_backends(tmp_path: Path) -> None:
    ends = Endpoints("/dev/ttyUSB0", "/dev/ttyUSB1", arm_endpoint="unix:/run/arm.sock",
                     camera_kind="realsense", cell="cell.json")  # fmt: skip
    again = Endpoints.load(ends.save(tmp_path / "e.json"))
    assert again == ends and again.arm_kind == "socket"
    for bad, field in (({"camera_kind": "kinect"}, "camera_kind"),
                       ({"arm_kind": "ur5"}, "arm_kind"),
                       ({"camera_kind": "sim"}, "camera_endpoint")):  # fmt: skip
        with pytest.raises(EndpointsError) as err:
            Endpoints.from_dict({"sensor_port": "/a", "servo_port": "/b", **bad})
        assert err.value.field == field


def test_the_realsense_backend_with_nothing_attached_says_what_to_do() -> None:
    """No pyrealsense2 here (or no camera on the bus): a typed error, never a hang."""
    with pytest.raises(CameraUnavailable) as err:
        RealSenseCamera(default_cell())
    message = str(err.value)
    assert "pip install pyrealsense2" in message or "connect it to a USB 3 port" in message
    with pytest.raises(CameraUnavailable, match="needs a camera_endpoint"):
        open_camera("sim", None, default_cell())
    with pytest.raises(CameraUnavailable, match="no camera backend"):
        open_camera("kinect", None, default_cell())
