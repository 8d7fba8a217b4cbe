"""The simulator's scenes: which of the cell's fixed bodies and objects each holds.

The cell itself (table, fixture, cage, camera stand, camera, arm base, named arm
poses, workspace) is data: `rpgrip.host.cell` (the default `host/data/cell.json`),
which the host side loads too. The names below are the default cell's values,
for the simulator's code that needs one of them.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from rpgrip.host.cell import Cell, Obstacle, Pose, Quat, Vec3, default_cell
from rpgrip.host.errors import RpgripError

_CELL = default_cell()
TABLE_TOP_Z = _CELL.support.top_z
TABLE_SIZE: Vec3 = _CELL.support.size
ARM_BASE_POSE = _CELL.arm.base_pose
WORKSPACE_CENTRE: tuple[float, float] = _CELL.workspace.centre
WORKSPACE_HALF_SIZE: tuple[float, float] = _CELL.workspace.half_size  # objects go in here
FIXTURE_POSITION: tuple[float, float] = _CELL.fixture.position
FIXTURE_RADIUS = _CELL.fixture.radius
FIXTURE_HEIGHT = _CELL.fixture.height
CAMERA_EYE: Vec3 = _CELL.camera.eye
CAMERA_TARGET: Vec3 = _CELL.camera.target
SNAPSHOT_EYE: Vec3 = (0.05, -0.62, 0.48)  # for RGB snapshots: between the cage posts

# Colours (rgba) for the GUI and snapshots.
COLOURS: dict[str, tuple[float, float, float, float]] = {
    "table": (0.62, 0.50, 0.38, 1.0),
    "fixture": (0.85, 0.35, 0.20, 1.0),
    "cage": (0.70, 0.72, 0.75, 1.0),
    "camera_stand": (0.25, 0.25, 0.28, 1.0),
}


# --- Named scenes ---------------------------------------------------------------------


@dataclass(frozen=True)
class Scene:
    """What a scene holds: fixed elements, and how many objects from which set."""

    name: str
    elements: tuple[str, ...]
    n_objects: int = 0
    object_set: str = "test"  # sim/data/objects_<set>.txt
    placement: str = "drop"  # "drop": random orientation, settled; "upright": random yaw
    region_margin: float = 0.0  # m added around the workspace where objects are placed
    description: str = ""
    camera: bool = False  # whether the scene has the depth camera


SCENES: dict[str, Scene] = {
    s.name: s
    for s in (
        Scene("empty", (), description="nothing: no table, gravity only"),
        Scene("table", ("table",), description="the table"),
        Scene("table_fixture", ("table", "fixture"), description="table and fixture"),
        Scene("table_cage", ("table", "cage"), description="table inside the cage"),
        Scene(
            "workcell",
            ("table", "fixture", "cage", "camera_stand"),
            camera=True,
            description="table, fixture, cage, camera stand and camera; no object",
        ),
        Scene(
            "grasp",
            ("table", "fixture", "cage", "camera_stand"),
            n_objects=1,
            camera=True,
            description="the workcell and one test object in a random stable pose",
        ),
        Scene(
            "train",
            ("table", "fixture", "cage", "camera_stand"),
            n_objects=1,
            object_set="train",
            placement="upright",
            camera=True,
            description="the workcell and one training object, upright at a random yaw",
        ),
        Scene(
            "clutter",
            ("table", "fixture", "cage", "camera_stand"),
            n_objects=3,
            region_margin=0.07,
            camera=True,
            description="the workcell and three test objects",
        ),
    )
}


class UnknownScene(RpgripError, KeyError):
    """A scene name that is not defined; the message lists the scenes there are."""

    def __init__(self, name: str) -> None:
        close = difflib.get_close_matches(name, SCENES, n=3, cutoff=0.4)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        listing = ", ".join(f"{n} ({s.description})" for n, s in SCENES.items())
        super().__init__(f"no scene {name!r}{hint}; the scenes are: {listing}")
        self.name = name
        self.candidates = close

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def get_scene(name: str) -> Scene:
    try:
        return SCENES[name]
    except KeyError:
        raise UnknownScene(name) from None


def scene_obstacles(elements: tuple[str, ...], cell: Cell | None = None) -> list[Obstacle]:
    """The fixed bodies of `elements` in `cell` (default: the default cell)."""
    return (cell or _CELL).obstacles(elements)


__all__ = [
    "ARM_BASE_POSE",
    "CAMERA_EYE",
    "CAMERA_TARGET",
    "COLOURS",
    "FIXTURE_HEIGHT",
    "FIXTURE_POSITION",
    "FIXTURE_RADIUS",
    "SCENES",
    "SNAPSHOT_EYE",
    "TABLE_SIZE",
    "TABLE_TOP_Z",
    "WORKSPACE_CENTRE",
    "WORKSPACE_HALF_SIZE",
    "Obstacle",
    "Pose",
    "Quat",
    "Scene",
    "UnknownScene",
    "Vec3",
    "get_scene",
    "scene_obstacles",
]
