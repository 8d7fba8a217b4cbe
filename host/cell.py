"""The work cell as data: the typed cell file the host loads and the simulator builds.

    cell = Cell.load("my_cell.json")      # CellError names the bad field
    cell = default_cell()                 # the cell that ships (host/data/cell.json)
    arm = Arm(driver, obstacles=cell.obstacles())

World frame (metres, right-handed, z up): the origin is at the centre of the
table top (`support.top_z`); the arm base (`arm.base_pose`) stands on it; the
objects' workspace (`workspace`) is where the camera's cloud is cropped and
where the simulator places objects. What the file holds:

- `support`: the table (top height, size; a box centred under the origin);
- `fixture`: the round post the RP joints are pushed against (x, y, radius, height);
- `obstacles`: every other fixed body in named groups (`cage`, `camera_stand`),
  each an `Obstacle` (name, shape, size, pose);
- `camera`: the depth camera's intrinsics (pinhole, square pixels, vertical
  field of view, depth range) and extrinsics (its eye and the point it looks
  at; or a `pose`), as calibrated;
- `arm`: the base pose and named joint positions (`capture`: out of the
  camera's view; `home`: over the workspace);
- `workspace`: the crop box of the cloud (`box_min`, `box_max`) and the region
  objects are placed in (`centre`, `half_size`).

Units: metres and radians (`fov_deg` in degrees); quaternions are (x, y, z, w).
A key the file format does not have is an error, named with its dotted path.
Shapes: "box" (x, y, z) full extents, "cylinder" (radius, length) along its
local z, "sphere" (radius,). Poses are `Pose` (position, quaternion x y z w),
with `.matrix` for a 4x4 aMb. The simulator reads the same file
(`rpgrip sim --cell FILE`), so the host's collision scene and the simulated
world are built from the same numbers.
"""

from __future__ import annotations

import difflib
import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple, NoReturn

import numpy as np
from scipy.spatial.transform import Rotation

from rpgrip.host.files import FileFormatError, load_json_file, write_json_atomic

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

CELL_KIND = "rpgrip-cell"
CELL_VERSION = 1
_SECTIONS = ("support", "fixture", "camera", "arm", "workspace", "obstacles")
SHAPES = {"box": 3, "cylinder": 2, "sphere": 1}  # shape -> number of size values


class CellError(FileFormatError):
    """A cell file is missing, unreadable, or has a bad field (`field`, dotted)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


# --- geometry -------------------------------------------------------------------------


@dataclass(frozen=True)
class Pose:
    """A rigid transform aMb: position and unit quaternion (x, y, z, w)."""

    position: Vec3 = (0.0, 0.0, 0.0)
    quaternion: Quat = (0.0, 0.0, 0.0, 1.0)

    @staticmethod
    def from_matrix(m: np.ndarray) -> Pose:
        m = np.asarray(m, dtype=float)
        q = Rotation.from_matrix(m[:3, :3]).as_quat()
        return Pose(_vec3(m[:3, 3]), _quat(q))

    @staticmethod
    def from_rpy(position: Vec3, rpy: Vec3) -> Pose:
        """Roll, pitch, yaw (rad) about fixed x, y, z, as URDF."""
        return Pose(_vec3(position), _quat(Rotation.from_euler("xyz", rpy).as_quat()))

    @property
    def matrix(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = Rotation.from_quat(self.quaternion).as_matrix()
        out[:3, 3] = self.position
        return out

    def __matmul__(self, other: Pose) -> Pose:
        return Pose.from_matrix(self.matrix @ other.matrix)

    def inverse(self) -> Pose:
        r = Rotation.from_quat(self.quaternion).inv()
        return Pose(_vec3(-r.apply(self.position)), _quat(r.as_quat()))

    def to_dict(self) -> dict[str, list[float]]:
        return {"position": list(self.position), "quaternion": list(self.quaternion)}


def _vec3(v: Any) -> Vec3:
    a = [float(x) for x in v]
    return (a[0], a[1], a[2])


def _quat(q: Any) -> Quat:
    a = np.asarray(q, dtype=float)
    a = a / np.linalg.norm(a)
    if a[3] < 0:  # one sign for the same rotation, so poses compare equal
        a = -a
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))


class Obstacle(NamedTuple):
    """A fixed body of the cell: unpacks as (name, shape, size, pose)."""

    name: str
    shape: str  # "box" | "cylinder" | "sphere"
    size: tuple[float, ...]  # box (x, y, z); cylinder (radius, length); sphere (radius,)
    pose: Pose  # world frame, at the centre of the shape

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "shape": self.shape,
            "size": list(self.size),
            "pose": self.pose.to_dict(),
        }


# --- the cell's parts -----------------------------------------------------------------


@dataclass(frozen=True)
class Support:
    """The table: its top at `top_z`, a box of `size` centred under the world origin."""

    top_z: float
    size: Vec3

    @property
    def obstacle(self) -> Obstacle:
        sz = self.size[2]
        return Obstacle("table", "box", self.size, Pose((0.0, 0.0, self.top_z - sz / 2)))


@dataclass(frozen=True)
class Fixture:
    """The reconfiguration post: a vertical cylinder standing on the table."""

    position: tuple[float, float]
    radius: float
    height: float

    def obstacle(self, table_top_z: float) -> Obstacle:
        x, y = self.position
        pose = Pose((x, y, table_top_z + self.height / 2))
        return Obstacle("fixture", "cylinder", (self.radius, self.height), pose)


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole with square pixels, principal point at the image centre, a vertical
    field of view; `near`..`far` the depth range (m)."""

    width: int = 640
    height: int = 480
    fov_deg: float = 45.0
    near: float = 0.1
    far: float = 2.0

    @property
    def fy(self) -> float:
        return self.height / 2.0 / math.tan(self.fov_deg * (math.pi / 180.0) / 2.0)

    @property
    def fx(self) -> float:
        return self.fy  # square pixels

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0


@dataclass(frozen=True)
class CameraMount:
    """The depth camera: intrinsics, and where it is (`eye` looking at `target`)."""

    intrinsics: CameraIntrinsics
    eye: Vec3
    target: Vec3

    @property
    def pose(self) -> Pose:
        """world_M_camera, OpenCV axes (x right, y down, z along the view)."""
        return look_at(self.eye, self.target)


@dataclass(frozen=True)
class ArmPlacement:
    """Where the arm stands and its named joint positions (rad, arm joint order)."""

    base_pose: Pose
    named_poses: Mapping[str, tuple[float, ...]]

    def named(self, name: str) -> tuple[float, ...]:
        try:
            return self.named_poses[name]
        except KeyError:
            raise CellError(
                f"the cell names no arm pose {name!r} (it has {', '.join(self.named_poses)})",
                f"arm.named_poses.{name}",
            ) from None


@dataclass(frozen=True)
class Workspace:
    """Where objects are: the cloud's crop box, and the region objects are placed in."""

    box_min: Vec3
    box_max: Vec3
    centre: tuple[float, float]
    half_size: tuple[float, float]

    @property
    def box(self) -> tuple[Vec3, Vec3]:
        return self.box_min, self.box_max


@dataclass(frozen=True)
class Cell:
    """The work cell: support, fixture, obstacle groups, camera, arm, workspace."""

    name: str
    support: Support
    fixture: Fixture
    camera: CameraMount
    arm: ArmPlacement
    workspace: Workspace
    groups: Mapping[str, tuple[Obstacle, ...]] = field(default_factory=dict)

    @property
    def table_top_z(self) -> float:
        return self.support.top_z

    def element(self, name: str) -> list[Obstacle]:
        """The obstacles of one element: 'table', 'fixture' or an obstacle group."""
        if name == "table":
            return [self.support.obstacle]
        if name == "fixture":
            return [self.fixture.obstacle(self.support.top_z)]
        if name in self.groups:
            return list(self.groups[name])
        raise CellError(
            f"cell {self.name!r} has no element {name!r}; "
            f"the elements are {', '.join(self.elements)}",
            f"obstacles.{name}",
        )

    @property
    def elements(self) -> tuple[str, ...]:
        return ("table", "fixture", *self.groups)

    def obstacles(self, elements: Sequence[str] | None = None) -> list[Obstacle]:
        """Every fixed body (or those of `elements`), world frame."""
        out: list[Obstacle] = []
        for e in self.elements if elements is None else elements:
            out.extend(self.element(e))
        return out

    # --- the file -----------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        i = self.camera.intrinsics
        return {
            "kind": CELL_KIND,
            "version": CELL_VERSION,
            "name": self.name,
            "support": {"top_z": self.support.top_z, "size": list(self.support.size)},
            "fixture": {
                "position": list(self.fixture.position),
                "radius": self.fixture.radius,
                "height": self.fixture.height,
            },
            "camera": {
                "intrinsics": {
                    "width": i.width,
                    "height": i.height,
                    "fov_deg": i.fov_deg,
                    "near": i.near,
                    "far": i.far,
                },
                "extrinsics": {"eye": list(self.camera.eye), "target": list(self.camera.target)},
            },
            "arm": {
                "base_pose": self.arm.base_pose.to_dict(),
                "named_poses": {k: list(v) for k, v in self.arm.named_poses.items()},
            },
            "workspace": {
                "box_min": list(self.workspace.box_min),
                "box_max": list(self.workspace.box_max),
                "centre": list(self.workspace.centre),
                "half_size": list(self.workspace.half_size),
            },
            "obstacles": {g: [o.to_dict() for o in obs] for g, obs in self.groups.items()},
        }

    @classmethod
    def from_dict(cls, data: object, source: str = "cell") -> Cell:
        """Validate a parsed cell file; CellError names the bad field."""
        r = _Reader(source)
        d = r.mapping(data, "", ("kind", "version", "name", *_SECTIONS))
        kind = d.get("kind")
        if kind != CELL_KIND:
            raise CellError(
                f"{source}: not a cell file (kind {kind!r}, expected {CELL_KIND!r})", "kind"
            )
        if d.get("version") != CELL_VERSION:
            raise CellError(
                f"{source}: cell file version {d.get('version')!r}; this rpgrip reads "
                f"version {CELL_VERSION}",
                "version",
            )
        sup = r.mapping(r.get(d, "support", ""), "support", ("top_z", "size"))
        support = Support(
            r.number(r.get(sup, "top_z", "support"), "support.top_z"),
            r.vec3(r.get(sup, "size", "support"), "support.size", positive=True),
        )
        fix = r.mapping(r.get(d, "fixture", ""), "fixture", ("position", "radius", "height"))
        fixture = Fixture(
            r.vec2(r.get(fix, "position", "fixture"), "fixture.position"),
            r.number(r.get(fix, "radius", "fixture"), "fixture.radius", positive=True),
            r.number(r.get(fix, "height", "fixture"), "fixture.height", positive=True),
        )
        cam = r.mapping(r.get(d, "camera", ""), "camera", ("intrinsics", "extrinsics"))
        intr = r.mapping(r.get(cam, "intrinsics", "camera"), "camera.intrinsics",
                         ("width", "height", "fov_deg", "near", "far"))  # fmt: skip
        intrinsics = CameraIntrinsics(
            r.integer(r.get(intr, "width", "camera.intrinsics"), "camera.intrinsics.width"),
            r.integer(r.get(intr, "height", "camera.intrinsics"), "camera.intrinsics.height"),
            r.number(
                r.get(intr, "fov_deg", "camera.intrinsics"),
                "camera.intrinsics.fov_deg",
                positive=True,
            ),
            r.number(
                r.get(intr, "near", "camera.intrinsics"), "camera.intrinsics.near", positive=True
            ),
            r.number(
                r.get(intr, "far", "camera.intrinsics"), "camera.intrinsics.far", positive=True
            ),
        )
        if not 1.0 < intrinsics.fov_deg < 170.0:
            r.fail(
                "camera.intrinsics.fov_deg",
                f"must be between 1 and 170 degrees, got {intrinsics.fov_deg}",
            )
        if not intrinsics.near < intrinsics.far:
            r.fail("camera.intrinsics.far", "must be beyond near")
        ext = r.mapping(r.get(cam, "extrinsics", "camera"), "camera.extrinsics", ("eye", "target"))
        eye = r.vec3(r.get(ext, "eye", "camera.extrinsics"), "camera.extrinsics.eye")
        target = r.vec3(r.get(ext, "target", "camera.extrinsics"), "camera.extrinsics.target")
        camera = CameraMount(intrinsics, eye, target)
        try:
            camera.pose  # noqa: B018 - validates eye, target
        except ValueError as e:
            r.fail("camera.extrinsics", str(e))
        arm = r.mapping(r.get(d, "arm", ""), "arm", ("base_pose", "named_poses"))
        base = r.pose(r.get(arm, "base_pose", "arm"), "arm.base_pose")
        named = r.mapping(r.get(arm, "named_poses", "arm"), "arm.named_poses")
        poses = {str(k): r.vector(v, f"arm.named_poses.{k}", 7) for k, v in named.items()}
        for required in ("capture", "home"):
            if required not in poses:
                r.fail(f"arm.named_poses.{required}", "is missing (7 joint angles, rad)")
        ws = r.mapping(r.get(d, "workspace", ""), "workspace",
                       ("box_min", "box_max", "centre", "half_size"))  # fmt: skip
        workspace = Workspace(
            r.vec3(r.get(ws, "box_min", "workspace"), "workspace.box_min"),
            r.vec3(r.get(ws, "box_max", "workspace"), "workspace.box_max"),
            r.vec2(r.get(ws, "centre", "workspace"), "workspace.centre"),
            r.vec2(r.get(ws, "half_size", "workspace"), "workspace.half_size", positive=True),
        )
        if not all(a < b for a, b in zip(workspace.box_min, workspace.box_max, strict=True)):
            r.fail("workspace.box_max", "must lie above box_min on every axis")
        groups: dict[str, tuple[Obstacle, ...]] = {}
        obs = r.mapping(d.get("obstacles", {}), "obstacles")
        for g, items in obs.items():
            if g in ("table", "fixture"):
                r.fail(f"obstacles.{g}", "is a reserved element name (support, fixture)")
            if not isinstance(items, list):
                r.fail(f"obstacles.{g}", f"must be a list of obstacles, got {type(items).__name__}")
            groups[str(g)] = tuple(
                r.obstacle(o, f"obstacles.{g}[{i}]") for i, o in enumerate(items)
            )
        name = d.get("name", Path(source).stem)
        return cls(
            str(name), support, fixture, camera, ArmPlacement(base, poses), workspace, groups
        )

    @classmethod
    def load(cls, path: str | Path) -> Cell:
        missing = f"no such cell file (write one: `rpgrip cell --out {path}` gives the default)"
        return cls.from_dict(load_json_file(path, CellError, missing), source=str(path))

    def save(self, path: str | Path) -> Path:
        """Write atomically: a reader never sees a half-written file."""
        return write_json_atomic(path, self.to_dict())


class _Reader:
    """Field checks that raise CellError naming the dotted field and the file."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, name: str, message: str) -> NoReturn:
        raise CellError(f"{self.source}: {name or 'the file'} {message}", name or None)

    def get(self, d: Mapping[str, Any], key: str, where: str) -> Any:
        if key not in d:
            self.fail(f"{where}.{key}" if where else key, "is missing")
        return d[key]

    def mapping(self, v: Any, name: str, keys: Sequence[str] | None = None) -> dict[str, Any]:
        """A JSON object; with `keys`, one that holds no other key (a misspelt
        optional key would otherwise be dropped without a word)."""
        if not isinstance(v, dict):
            self.fail(name, f"must be a JSON object, got {type(v).__name__}")
        if keys is not None:
            for k in v:
                if k not in keys:
                    close = difflib.get_close_matches(str(k), keys, n=1)
                    hint = f" (did you mean {close[0]!r}?)" if close else ""
                    where = f"{name}.{k}" if name else str(k)
                    self.fail(where, f"is not a field here{hint}; the fields are "
                              f"{', '.join(keys)}")  # fmt: skip
        return v

    def number(self, v: Any, name: str, positive: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            self.fail(name, f"must be a finite number, got {v!r}")
        if positive and not v > 0:
            self.fail(name, f"must be positive, got {v!r}")
        return float(v)

    def integer(self, v: Any, name: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            self.fail(name, f"must be a positive integer, got {v!r}")
        return v

    def vector(self, v: Any, name: str, n: int, positive: bool = False) -> tuple[float, ...]:
        if not isinstance(v, list) or len(v) != n:
            self.fail(name, f"must be a list of {n} numbers, got {v!r}")
        return tuple(self.number(x, f"{name}[{i}]", positive) for i, x in enumerate(v))

    def vec2(self, v: Any, name: str, positive: bool = False) -> tuple[float, float]:
        a = self.vector(v, name, 2, positive)
        return (a[0], a[1])

    def vec3(self, v: Any, name: str, positive: bool = False) -> Vec3:
        a = self.vector(v, name, 3, positive)
        return (a[0], a[1], a[2])

    def pose(self, v: Any, name: str) -> Pose:
        d = self.mapping(v, name, ("position", "quaternion"))
        pos = self.vec3(self.get(d, "position", name), f"{name}.position")
        q = self.vector(d.get("quaternion", [0.0, 0.0, 0.0, 1.0]), f"{name}.quaternion", 4)
        if not 0.99 < float(np.linalg.norm(q)) < 1.01:
            self.fail(f"{name}.quaternion", f"must be a unit quaternion (x, y, z, w), got {q}")
        return Pose(pos, (q[0], q[1], q[2], q[3]))  # as given: the file is exact

    def obstacle(self, v: Any, name: str) -> Obstacle:
        d = self.mapping(v, name, ("name", "shape", "size", "pose"))
        shape = self.get(d, "shape", name)
        if shape not in SHAPES:
            self.fail(f"{name}.shape", f"must be one of {', '.join(SHAPES)}, got {shape!r}")
        size = self.vector(self.get(d, "size", name), f"{name}.size", SHAPES[shape], positive=True)
        pose = self.pose(self.get(d, "pose", name), f"{name}.pose")
        return Obstacle(str(d.get("name", name)), shape, size, pose)


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0, 0, 1)) -> Pose:
    """world_M_camera (OpenCV axes) for a camera at `eye` looking at `target`;
    ValueError if they coincide or the view is parallel to `up`."""
    e, t, u = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = t - e
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("the view direction is parallel to `up`: give another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.column_stack([x, y, z])
    m[:3, 3] = e
    return Pose.from_matrix(m)


DEFAULT_CELL_FILE = "cell.json"


@functools.cache
def default_cell() -> Cell:
    """The cell that ships with the package (host/data/cell.json): the paper's setup
    as the simulator builds it."""
    text = resources.files("rpgrip.host").joinpath("data", DEFAULT_CELL_FILE).read_text()
    return Cell.from_dict(json.loads(text), source=f"rpgrip.host/data/{DEFAULT_CELL_FILE}")


def load_cell(path: str | Path | None) -> Cell:
    """The cell of `path`, or the default one for None."""
    return default_cell() if path is None else Cell.load(path)


__all__ = [
    "CELL_KIND",
    "CELL_VERSION",
    "ArmPlacement",
    "CameraIntrinsics",
    "CameraMount",
    "Cell",
    "CellError",
    "Fixture",
    "Obstacle",
    "Pose",
    "Support",
    "Workspace",
    "default_cell",
    "load_cell",
    "look_at",
]
