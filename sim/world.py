"""The pybullet world the gripper works in: table, fixture, cage, camera, objects.

    with World.from_scene("grasp", seed=3) as world:
        cloud = world.camera.point_cloud(bodies=[world.objects()[0].body])
        robot = world.add_robot("build/urdf/arm_gripper.urdf")   # the robot's owner
        world.obstacles()   # [(name, shape, size, pose), ...] for the motion planner

The frame and the layout of the cell are the cell file's (`rpgrip.host.cell`;
`World(cell=...)`, default the shipped cell); the scenes, which of its bodies
and objects a world holds, are `rpgrip.sim.scenes`. This module loads no robot: whoever
owns the arm/gripper URDF calls `add_robot` (or loads it into `world.client`).

A `World` owns a pybullet client that it connects (DIRECT unless `gui`) and
disconnects on `close()`, or uses a client it is given and leaves it open.
Objects are placed from a seed (`place_object`): "drop" samples a random
orientation, drops it from just above the table and lets it settle, so it
comes to rest on one of its stable faces with about the physical odds;
"upright" keeps the model's own up (YCB: as it stands) at a random yaw.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from rpgrip.host.cell import Cell, CellError, default_cell
from rpgrip.host.errors import RpgripError
from rpgrip.sim.camera import (
    CameraNoise,
    DepthCamera,
    Intrinsics,
    render_rgb,
    save_png,
)
from rpgrip.sim.objects import (
    MATERIALS,
    ObjectBody,
    ObjectSpec,
    VhacdParams,
    create_body,
    object_set,
)
from rpgrip.sim.scenes import (
    CAMERA_TARGET,
    COLOURS,
    SNAPSHOT_EYE,
    Obstacle,
    Pose,
    Vec3,
    get_scene,
)
from rpgrip.sim.tracker import link_pose

Region = tuple[tuple[float, float], tuple[float, float]]  # (xmin, xmax), (ymin, ymax)

OBJECT_COLOURS = (
    (0.30, 0.55, 0.85, 1.0),
    (0.90, 0.75, 0.20, 1.0),
    (0.40, 0.75, 0.40, 1.0),
    (0.80, 0.40, 0.60, 1.0),
)


class WorldError(RpgripError):
    """The world cannot do what was asked (a name that is not there, no stable pose)."""


class PlacementFailed(WorldError):
    """No stable pose in the region was found in the tries allowed."""


def workspace_region(margin: float = 0.0, cell: Cell | None = None) -> Region:
    """Where objects are placed: the cell's placement region grown by `margin`."""
    ws = (cell or default_cell()).workspace
    (cx, cy), (hx, hy) = ws.centre, ws.half_size
    return ((cx - hx - margin, cx + hx + margin), (cy - hy - margin, cy + hy + margin))


class World:
    """A pybullet world with the cell's fixed bodies, objects and a depth camera."""

    def __init__(
        self,
        client: int | None = None,
        *,
        gui: bool = False,
        gravity: float = 9.81,
        timestep: float = 1.0 / 240.0,
        vhacd: VhacdParams | None = None,
        cache_dir: Path | None = None,
        cell: Cell | None = None,
    ) -> None:
        self.cell = cell or default_cell()
        self._owns_client = client is None
        if client is None:
            client = pb.connect(pb.GUI if gui else pb.DIRECT)
            if client < 0:
                raise WorldError("pybullet could not connect (GUI needs a display)")
        self.client = client
        self.timestep = timestep
        self.vhacd = vhacd
        self.cache_dir = cache_dir
        self.scene_name = ""
        self.camera: DepthCamera | None = None
        self._bodies: dict[str, int] = {}
        self._obstacles: dict[str, Obstacle] = {}
        self._objects: dict[str, ObjectBody] = {}
        self._robots: dict[str, int] = {}
        pb.setGravity(0, 0, -gravity, physicsClientId=client)
        pb.setTimeStep(timestep, physicsClientId=client)

    # --- construction -------------------------------------------------------------

    @classmethod
    def from_scene(
        cls,
        name: str,
        *,
        objects: Sequence[ObjectSpec] | None = None,
        seed: int = 0,
        client: int | None = None,
        gui: bool = False,
        camera_noise: CameraNoise | None = None,
        intrinsics: Intrinsics | None = None,
        vhacd: VhacdParams | None = None,
        cache_dir: Path | None = None,
        cell: Cell | None = None,
    ) -> World:
        """Build the named scene (`rpgrip.sim.scenes.SCENES`). Objects: `objects` if
        given, else the scene's count drawn from its object set with `seed`."""
        scene = get_scene(name)
        world = cls(client, gui=gui, vhacd=vhacd, cache_dir=cache_dir, cell=cell)
        try:
            world.scene_name = scene.name
            for element in scene.elements:
                world.add_element(element)
            rng = np.random.default_rng(seed)
            region = workspace_region(scene.region_margin, world.cell)
            if objects is not None:
                for spec in objects:
                    world.place_object(spec, rng, placement=scene.placement, region=region)
            elif scene.n_objects:
                # Drawn in a random order; one that finds no room is passed over for
                # the next, so a crowded draw still gives the scene its count.
                pool = object_set(scene.object_set)
                failed: list[str] = []
                for i in rng.permutation(len(pool)):
                    if len(world.objects()) == scene.n_objects:
                        break
                    try:
                        world.place_object(
                            pool[int(i)], rng, placement=scene.placement, region=region
                        )
                    except PlacementFailed as exc:
                        failed.append(str(exc))
                if len(world.objects()) < scene.n_objects:
                    raise PlacementFailed(
                        f"scene {name}: placed {len(world.objects())} of {scene.n_objects} "
                        f"objects; {'; '.join(failed)}"
                    )
            if scene.camera:
                world.add_camera(noise=camera_noise, intrinsics=intrinsics, seed=seed)
        except BaseException:
            world.close()
            raise
        return world

    def _unique(self, name: str) -> str:
        if name not in self._bodies:
            return name
        k = 2
        while f"{name}_{k}" in self._bodies:
            k += 1
        return f"{name}_{k}"

    def add_obstacle(
        self, obstacle: Obstacle, colour: tuple[float, float, float, float] | None = None
    ) -> int:
        """A fixed body from its (name, shape, size, pose); listed by `obstacles()`."""
        if obstacle.name in self._bodies:
            raise WorldError(f"a body named {obstacle.name!r} is already in the world")
        kw: dict[str, Any] = {"physicsClientId": self.client}
        rgba = list(colour or (0.6, 0.6, 0.6, 1.0))
        if obstacle.shape == "box":
            half = [s / 2 for s in obstacle.size]
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, **kw)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba, **kw)
        elif obstacle.shape == "cylinder":
            r, h = obstacle.size
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=h, **kw)
            vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=r, length=h, rgbaColor=rgba, **kw)
        elif obstacle.shape == "sphere":
            (r,) = obstacle.size
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=r, **kw)
            vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=r, rgbaColor=rgba, **kw)
        else:
            raise WorldError(f"obstacle {obstacle.name}: shape {obstacle.shape!r} is not known")
        body = pb.createMultiBody(
            0.0,
            col,
            vis,
            basePosition=obstacle.pose.position,
            baseOrientation=obstacle.pose.quaternion,
            **kw,
        )
        m = MATERIALS["fixed"]
        pb.changeDynamics(body, -1, lateralFriction=m.lateral, restitution=m.restitution, **kw)
        self._bodies[obstacle.name] = body
        self._obstacles[obstacle.name] = obstacle
        return int(body)

    def add_element(self, element: str) -> list[int]:
        """A named part of the cell: 'table', 'fixture', or an obstacle group of the
        cell file ('cage', 'camera_stand' in the default cell)."""
        try:
            obstacles = self.cell.element(element)
        except CellError as exc:
            raise WorldError(str(exc)) from None
        colour = COLOURS.get(element)
        return [self.add_obstacle(o, colour) for o in obstacles]

    def add_object(
        self,
        spec: ObjectSpec,
        pose: Pose | None = None,
        *,
        name: str | None = None,
        colour: tuple[float, float, float, float] | None = None,
        fixed: bool = False,
    ) -> ObjectBody:
        """An object with its body frame at `pose` (no settling)."""
        label = self._unique(name or spec.label)
        colour = colour or OBJECT_COLOURS[len(self._objects) % len(OBJECT_COLOURS)]
        obj = create_body(
            self.client,
            spec,
            pose,
            vhacd=self.vhacd,
            cache_dir=self.cache_dir,
            colour=colour,
            fixed=fixed,
        )
        obj = dataclasses.replace(obj, name=label)
        self._bodies[label] = obj.body
        self._objects[label] = obj
        return obj

    def place_object(
        self,
        spec: ObjectSpec,
        rng: np.random.Generator | int,
        *,
        placement: str = "drop",
        region: Region | None = None,
        name: str | None = None,
        clearance: float = 0.01,
        tries: int = 10,
    ) -> ObjectBody:
        """Put `spec` on the table in a random stable pose inside `region` (default:
        the workspace), clear of the objects already there, and let it settle."""
        if placement not in ("drop", "upright"):
            raise WorldError(f"placement {placement!r}: use 'drop' or 'upright'")
        rng = np.random.default_rng(rng)
        region = region or workspace_region(cell=self.cell)
        (x0, x1), (y0, y1) = region
        keep_in = ((x0 - 0.08, x1 + 0.08), (y0 - 0.08, y1 + 0.08))  # rolled, not lost
        others = list(self._objects.values())
        obj = self.add_object(spec, name=name)
        centre = obj.centre
        for _ in range(tries):
            for _ in range(200):  # a free spot for a random orientation
                if placement == "drop":
                    rot = Rotation.random(random_state=rng)
                else:
                    rot = Rotation.from_euler("z", rng.uniform(-math.pi, math.pi))
                # The bounding-box centre lands on the sampled point (a mesh's own
                # origin may be far from the object, as for some YCB files).
                corners = rot.apply(obj.corners() - centre)
                radius = float(np.max(np.linalg.norm(corners[:, :2], axis=1)))
                xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
                if self._clear(xy, radius + clearance, others):
                    break
            else:
                self.remove(obj.name)
                raise PlacementFailed(
                    f"{spec.label}: no room left in the region for it; widen the region"
                )
            lift = 0.003 if placement == "upright" else 0.005
            at = np.array([xy[0], xy[1], self.cell.table_top_z - corners[:, 2].min() + lift])
            origin = at - rot.apply(centre)
            self.set_pose(obj.name, Pose((origin[0], origin[1], origin[2]), _q(rot.as_quat())))
            settled = self.settle(max_seconds=6.0)
            px, py, _ = obj.world_centre(self.client)
            inside = keep_in[0][0] <= px <= keep_in[0][1] and keep_in[1][0] <= py <= keep_in[1][1]
            if settled and inside and self._on_table(obj):
                return obj
        self.remove(obj.name)
        raise PlacementFailed(
            f"{spec.label}: no stable pose in the region after {tries} tries; "
            "widen the region or place it by hand (add_object)"
        )

    def _clear(self, xy: np.ndarray, radius: float, others: Sequence[ObjectBody]) -> bool:
        for o in others:
            if o.name not in self._objects:
                continue
            pos = np.array(o.world_centre(self.client)[:2])
            rot = Rotation.from_quat(o.pose(self.client).quaternion)
            r = float(np.max(np.linalg.norm(rot.apply(o.corners() - o.centre)[:, :2], axis=1)))
            if np.linalg.norm(pos - xy) < radius + r:
                return False
        return True

    def _on_table(self, obj: ObjectBody) -> bool:
        """Touching the table (within 2 mm): not resting on another object."""
        if "table" not in self._bodies:
            return True
        near = pb.getClosestPoints(
            obj.body, self._bodies["table"], 0.002, physicsClientId=self.client
        )
        return bool(near)

    def add_robot(
        self,
        urdf_path: str | Path,
        base_pose: Pose | None = None,
        *,
        name: str = "robot",
        fixed_base: bool = True,
        flags: int = pb.URDF_USE_INERTIA_FROM_FILE,
    ) -> int:
        """Load a URDF (the arm with the gripper: its owner's file) at `base_pose`
        (default: the cell's arm base)."""
        base_pose = base_pose if base_pose is not None else self.cell.arm.base_pose
        path = Path(urdf_path)
        if not path.is_file():
            raise WorldError(f"{path}: no such URDF")
        label = self._unique(name)
        try:
            body = pb.loadURDF(
                str(path),
                basePosition=base_pose.position,
                baseOrientation=base_pose.quaternion,
                useFixedBase=fixed_base,
                flags=flags,
                physicsClientId=self.client,
            )
        except pb.error as exc:
            raise WorldError(f"{path}: pybullet could not load it ({exc})") from exc
        self._bodies[label] = body
        self._robots[label] = body
        return int(body)

    def add_camera(
        self,
        pose: Pose | None = None,
        *,
        intrinsics: Intrinsics | None = None,
        noise: CameraNoise | None = None,
        seed: int = 0,
    ) -> DepthCamera:
        """The depth camera (default: on the camera stand, looking at the workspace)."""
        self.camera = DepthCamera(
            self.client,
            pose if pose is not None else self.cell.camera.pose,
            intrinsics=intrinsics or Intrinsics.of(self.cell.camera.intrinsics),
            noise=noise,
            seed=seed,
        )
        return self.camera

    # --- queries ------------------------------------------------------------------

    def obstacles(self) -> list[Obstacle]:
        """The fixed bodies as (name, shape, size, pose), world frame."""
        return list(self._obstacles.values())

    def objects(self) -> list[ObjectBody]:
        return list(self._objects.values())

    def object(self, name: str) -> ObjectBody:
        try:
            return self._objects[name]
        except KeyError:
            raise WorldError(
                f"no object {name!r}; the objects are {', '.join(self._objects) or 'none'}"
            ) from None

    def names(self) -> list[str]:
        return list(self._bodies)

    def body(self, name: str) -> int:
        try:
            return self._bodies[name]
        except KeyError:
            raise WorldError(
                f"no body {name!r}; the bodies are {', '.join(self._bodies) or 'none'}"
            ) from None

    def pose(self, name: str) -> Pose:
        """World pose of a body's frame: an object's model frame, a robot's URDF base
        frame (not the centre of mass that pybullet reports)."""
        if name in self._objects:
            return self._objects[name].pose(self.client)
        if name in self._obstacles:
            return self._obstacles[name].pose
        return Pose.from_matrix(link_pose(self.client, self.body(name), -1))

    def set_pose(self, name: str, pose: Pose) -> None:
        """Teleport an object (its body frame) and zero its velocity."""
        obj = self.object(name)
        pos, orn = pb.multiplyTransforms(
            pose.position, pose.quaternion, obj.centre_of_mass, (0, 0, 0, 1)
        )
        pb.resetBasePositionAndOrientation(obj.body, pos, orn, physicsClientId=self.client)
        pb.resetBaseVelocity(obj.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def describe(self) -> dict[str, Any]:
        """The scene as data (JSON-able): obstacles, objects with poses, the camera."""
        out: dict[str, Any] = {
            "scene": self.scene_name,
            "obstacles": [o.to_dict() for o in self.obstacles()],
            "objects": [
                {
                    "name": o.name,
                    "object": o.spec.to_line(),
                    "mass": o.mass,
                    "pose": o.pose(self.client).to_dict(),
                }
                for o in self.objects()
            ],
            "robots": {name: body for name, body in self._robots.items()},
        }
        if self.camera is not None:
            i = self.camera.intrinsics
            out["camera"] = {
                "pose": self.camera.true_pose.to_dict(),
                "width": i.width,
                "height": i.height,
                "fov_deg": i.fov_deg,
                "near": i.near,
                "far": i.far,
            }
        return out

    def snapshot(
        self,
        path: str | Path | None = None,
        *,
        eye: Vec3 = SNAPSHOT_EYE,
        target: Vec3 = CAMERA_TARGET,
        intrinsics: Intrinsics | None = None,
    ) -> np.ndarray:
        """An RGB image (H, W, 3) uint8 of the scene; written as PNG when `path` is given."""
        image = render_rgb(self.client, eye, target, intrinsics or Intrinsics(800, 600))
        if path is not None:
            save_png(path, image)
        return image

    # --- time ---------------------------------------------------------------------

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)

    def settle(
        self,
        bodies: Sequence[int] | None = None,
        *,
        max_seconds: float = 3.0,
        linear_tol: float = 0.002,
        angular_tol: float = 0.02,
        window_seconds: float = 0.25,
    ) -> bool:
        """Step until the objects (or `bodies`) move slower than the tolerances (m/s,
        rad/s), measured as the pose change over `window_seconds`; False if they still
        moved at `max_seconds`. (Poses, not reported velocities: a body resting on a
        face can report a steady solver velocity while it stays put.)"""
        ids = list(bodies) if bodies is not None else [o.body for o in self._objects.values()]
        if not ids:
            return True
        window = max(1, round(window_seconds / self.timestep))
        span = window * self.timestep

        def poses() -> list[tuple[Any, Any]]:
            return [pb.getBasePositionAndOrientation(b, physicsClientId=self.client) for b in ids]

        before = poses()
        for _ in range(max(1, round(max_seconds / span))):
            self.step(window)
            now = poses()
            moved = max(math.dist(a[0], b[0]) for a, b in zip(before, now, strict=True))
            turned = max(_angle(a[1], b[1]) for a, b in zip(before, now, strict=True))
            if moved < linear_tol * span and turned < angular_tol * span:
                return True
            before = now
        return False

    # --- lifetime -----------------------------------------------------------------

    def remove(self, name: str) -> None:
        body = self.body(name)
        pb.removeBody(body, physicsClientId=self.client)
        del self._bodies[name]
        self._objects.pop(name, None)
        self._obstacles.pop(name, None)
        self._robots.pop(name, None)

    def close(self) -> None:
        if self._owns_client and self.client >= 0:
            with contextlib.suppress(pb.error):  # already gone
                pb.disconnect(physicsClientId=self.client)
        self.client = -1

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _angle(q0: Any, q1: Any) -> float:
    """The angle (rad) between two unit quaternions."""
    dot = abs(sum(a * b for a, b in zip(q0, q1, strict=True)))
    return 2.0 * math.acos(min(1.0, dot))


def _q(q: Any) -> tuple[float, float, float, float]:
    a = [float(x) for x in q]
    return (a[0], a[1], a[2], a[3])
