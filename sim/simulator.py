"""The simulator: the pybullet work cell behind the gripper's real wire.

    with Simulator(SimOptions(scene="grasp")) as sim:
        ends = sim.endpoints            # sensor_port, servo_port, arm_endpoint,
        ...                             # bus_latency_ms: the host SDK talks to those,
                                        # unchanged (Gripper.from_endpoints(ends))

One `PhysicsLoop` thread steps pybullet at a fixed 1 ms step (the tendon model
needs it) and a real-time factor (1 by default; higher for benchmarks, 0 for as
fast as the CPU allows). After every step it runs the gripper physics (servos,
tendons, springs, RP latches) and the arm server's trajectory follower. The
device emulators answer at once from the newest physics snapshot: the DYNAMIXEL
bus through `PybulletTendonPlant`, the sensor board (the Python emulator, or
the real firmware in simavr with `firmware=True`) through `JointSensors`.

Sim time versus wall time: the physics has its own clock (steps x 1 ms); the
devices stamp nothing with it, and every host wait is a condition with a wall
timeout (a servo settled, a trajectory reported done), so the same host code
runs at any factor. A factor far above what the CPU can do simply runs flat
out; the loop never skips physics to catch up.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p

from rpgrip.host.arm_model import ARM_JOINT_NAMES
from rpgrip.host.cell import Cell, Pose, default_cell, load_cell
from rpgrip.host.dynamixel.control_table import TABLES_BY_NAME
from rpgrip.host.endpoints import Endpoints
from rpgrip.host.spec import DEFAULT_SPEC, GripperSpec
from rpgrip.host.urdf import write_arm_gripper_urdf
from rpgrip.sim.arm_server import ArmServer, PybulletArmBackend
from rpgrip.sim.camera import CameraNoise, save_png
from rpgrip.sim.camera_server import CameraServer
from rpgrip.sim.devices.dynamixel_emulator import (
    HOST_BUS_LATENCY_MS,
    DynamixelEmulator,
    EmulatedServo,
)
from rpgrip.sim.devices.sensor_board import HOST_SENSOR_MAX_AGE_MS
from rpgrip.sim.gripper_physics import GripperPhysics, PybulletTendonPlant
from rpgrip.sim.loop import PhysicsLoop
from rpgrip.sim.objects import ObjectSpec
from rpgrip.sim.sensors import JointSensors, SensorErrors
from rpgrip.sim.world import World

TIME_STEP = 1.0 / 1000.0  # the tendon model's stability limit (gripper_physics.max_dt)
# Arm joints with the gripper pointing down over the workspace, clear of the cage
# (the default cell's named pose "home").
HOME_Q = default_cell().arm.named("home")
RAY_BATCH = 8192  # rays per pybullet.rayTestBatch call (its limit is 16384)


@dataclass(frozen=True)
class SimOptions:
    """What to simulate. `errors=False` turns every modelled error off (sensor
    gain/offset/noise, camera depth noise and extrinsic error) for debugging.

    `seed` draws the scene (object placement, depth noise); `device_seed` draws
    the cell's fixed device errors (the gripper's sensor gains and offsets, the
    camera's extrinsic error), so a series of trials runs one physical cell in
    many scenes. None: the same as `seed`."""

    scene: str = "workcell"
    objects: Sequence[ObjectSpec] | None = None
    seed: int = 0
    device_seed: int | None = None
    firmware: bool = False
    gui: bool = False
    real_time_factor: float = 1.0
    errors: bool = True
    home_q: tuple[float, ...] | None = None  # None: the cell's "home"
    spec: GripperSpec = field(default=DEFAULT_SPEC)
    cell: str | None = None  # the work cell file; None: the default cell

    def load_cell(self) -> Cell:
        return load_cell(self.cell)


@dataclass(frozen=True)
class SimEndpoints(Endpoints):
    """The simulator's endpoints (the host's `Endpoints` file): it always has an arm."""

    arm_endpoint: str = ""  # required in practice: Endpoints rejects an empty one


def arm_joint_indices(client: int, body: int) -> list[int]:
    """The 7 revolute joints of the arm (the KUKA's), in order, not the gripper's."""
    out = []
    for j in range(p.getNumJoints(body, physicsClientId=client)):
        info = p.getJointInfo(body, j, physicsClientId=client)
        if info[2] == p.JOINT_REVOLUTE and info[1].decode() in ARM_JOINT_NAMES:
            out.append(j)
    if len(out) != 7:
        raise RuntimeError(f"arm + gripper URDF has {len(out)} arm joints, expected 7")
    return out


class Simulator:
    """The work cell, the arm with the gripper, and their device endpoints."""

    def __init__(self, options: SimOptions | None = None) -> None:
        self.options = options or SimOptions()
        self.world: World | None = None
        self.robot: int | None = None
        self.physics: GripperPhysics | None = None
        self.loop: PhysicsLoop | None = None
        self._stack = contextlib.ExitStack()
        self._endpoints: SimEndpoints | None = None

    @property
    def device_seed(self) -> int:
        o = self.options
        return o.seed if o.device_seed is None else o.device_seed

    # --- life cycle -------------------------------------------------------
    def build(self) -> Simulator:
        """The world, robot and physics, not yet stepping (snapshots need no more)."""
        o = self.options
        noise = None if o.errors else CameraNoise.off()
        cell = o.load_cell()
        world = World.from_scene(
            o.scene, objects=o.objects, seed=o.seed, gui=o.gui, camera_noise=noise, cell=cell
        )
        self._stack.callback(world.close)
        self.world = world
        if world.camera is not None and self.device_seed != o.seed:
            world.camera.draw_extrinsic_error(self.device_seed)
        p.setTimeStep(TIME_STEP, physicsClientId=world.client)
        self.robot = world.add_robot(write_arm_gripper_urdf(), name="robot")
        home = o.home_q if o.home_q is not None else cell.arm.named("home")
        for j, q in zip(arm_joint_indices(world.client, self.robot), home, strict=True):
            p.resetJointState(self.robot, j, q, physicsClientId=world.client)
        self.physics = GripperPhysics(world.client, self.robot, o.spec)
        return self

    def start(self, *, paused: bool = False) -> SimEndpoints:
        """Build (if needed), open the device endpoints and start stepping
        (`paused`: held before the first step, until `resume()`)."""
        if self.world is None:
            self.build()
        assert self.world is not None and self.robot is not None and self.physics is not None
        o = self.options
        client, physics = self.world.client, self.physics
        # The physics thread holds the GIL through each pybullet step; hand it
        # over every 0.5 ms (not Python's 5 ms) so the device emulators answer
        # within the servo bus's timeouts even while the physics runs flat out.
        sys.setswitchinterval(5e-4)
        try:
            arm = PybulletArmBackend(client, self.robot, arm_joint_indices(client, self.robot))
            loop = PhysicsLoop(client, time_step=TIME_STEP, real_time_factor=o.real_time_factor)
            server = self._stack.enter_context(ArmServer(arm, held=lambda: loop.paused))
            # The servos' Realtime Tick counts sim time: the host's waits on the
            # tendons count it too, so a slowed simulation is waited for as it runs.
            servos = [
                EmulatedServo(
                    s.servo_id,
                    TABLES_BY_NAME[s.model],
                    PybulletTendonPlant(physics, s.finger),
                    tick_clock=lambda: loop.sim_time,
                )
                for s in o.spec.servos
            ]
            bus = self._stack.enter_context(DynamixelEmulator(servos))
            errors = SensorErrors(seed=self.device_seed) if o.errors else SensorErrors.off()
            source = JointSensors.for_physics(physics, errors)
            board: Any
            if o.firmware:
                from rpgrip.sim.simavr_board import FirmwareBoard

                board = FirmwareBoard(source=source)
            else:
                from rpgrip.sim.devices.sensor_board import SensorBoardEmulator

                board = SensorBoardEmulator(source=source)
            self._stack.enter_context(board)
            loop.add_callback(lambda _t: physics.step(TIME_STEP))
            loop.add_callback(server.tick)
            loop.add_callback(source.next_reading)

            def serve_bus(_t: float) -> None:
                # Between steps, let a pending servo request be answered before the
                # next step takes the GIL again (see DynamixelEmulator.serve_pending).
                bus.serve_pending()

            loop.add_callback(serve_bus)
            self.loop = loop
            loop.start(paused=paused)
            self._stack.callback(loop.stop)
        except BaseException:
            self.stop()
            raise
        camera_endpoint = None
        if self.world.camera is not None:
            camera_endpoint = self._serve_camera().endpoint
        self._endpoints = SimEndpoints(
            sensor_port=board.port,
            servo_port=bus.path,
            arm_endpoint=server.endpoint,
            arm_kind="sim",
            camera_kind="sim" if camera_endpoint else None,
            camera_endpoint=camera_endpoint,
            cell=o.cell,
            bus_latency_ms=HOST_BUS_LATENCY_MS,
            sensor_max_age_ms=HOST_SENSOR_MAX_AGE_MS,
        )
        return self._endpoints

    def _serve_camera(self) -> CameraServer:
        """The depth camera on its endpoint: each capture renders between two steps."""
        assert self.world is not None and self.world.camera is not None
        camera = self.world.camera
        i = camera.intrinsics
        intrinsics = {"width": i.width, "height": i.height, "fov_deg": i.fov_deg,
                      "near": i.near, "far": i.far}  # fmt: skip

        def capture() -> tuple[np.ndarray, float, Pose]:
            with self.locked():
                points = camera.point_cloud()
                t = self.loop.sim_time if self.loop is not None else 0.0
                return points, t, camera.calibrated_pose

        server = CameraServer(capture, intrinsics, camera.calibrated_pose)
        self._stack.callback(server.close)
        return server

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """The physics paused for the block while the endpoints keep answering
        (lockstep: the world waits while the host captures, plans and chooses)."""
        assert self.loop is not None
        was = self.loop.paused
        self.loop.pause()
        try:
            yield
        finally:
            if not was:
                self.resume()

    def resume(self) -> None:
        """Step again after `start(paused=True)` or a hold; returns after the first
        step, so no endpoint reads the held state as stale."""
        assert self.loop is not None
        t = self.loop.sim_time
        self.loop.resume()
        if not self.loop.wait_until(t + TIME_STEP, timeout=10.0):
            raise RuntimeError("the physics loop did not step after resume()")

    def stop(self) -> None:
        self._stack.close()
        self.loop = None
        self.world = None

    def __enter__(self) -> Simulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def endpoints(self) -> SimEndpoints:
        if self._endpoints is None:
            raise RuntimeError("simulator not started")
        return self._endpoints

    # --- ground truth and sensors (thread-safe) ---------------------------
    @contextlib.contextmanager
    def locked(self) -> Iterator[World]:
        """The world with the physics paused between two steps."""
        assert self.world is not None
        if self.loop is None:
            yield self.world
        else:
            with self.loop.locked():
                yield self.world

    def point_cloud(self, **kwargs: Any) -> np.ndarray:
        """The depth camera's cloud in the world frame (with the modelled errors)."""
        with self.locked() as world:
            if world.camera is None:
                raise RuntimeError(f"scene {world.scene_name!r} has no camera")
            return world.camera.point_cloud(**kwargs)

    def true_joint_angles(self) -> np.ndarray:
        assert self.physics is not None
        return self.physics.snapshot.h_c.copy()

    def object_names(self) -> list[str]:
        """The objects in the scene (not the table, fixture or robot)."""
        with self.locked() as world:
            return [o.name for o in world.objects()]

    def object_centre(self, name: str) -> np.ndarray:
        """Ground truth: the object's centre of mass in the world frame (what a
        lift test judges by; a mesh's own origin can sit anywhere)."""
        with self.locked() as world:
            body = world.body(name)
            pos = p.getBasePositionAndOrientation(body, physicsClientId=world.client)[0]
            return np.array(pos)

    def object_pose(self, name: str) -> np.ndarray:
        """Ground truth: the object's model frame (its mesh's or primitive's axes),
        moved to its centre of mass, as a 4x4. (pybullet's base orientation is that
        of the inertia's principal axes, arbitrary for a cube or a sphere.)"""
        with self.locked() as world:
            model = world.pose(name).matrix
        out = model.copy()
        out[:3, 3] = self.object_centre(name)
        return out

    def object_aabb(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth: the object's axis-aligned bounding box (lower, upper corners)."""
        with self.locked() as world:
            lo, hi = p.getAABB(world.body(name), physicsClientId=world.client)
        return np.array(lo), np.array(hi)

    def object_seen_from_above(self, name: str, spacing: float = 0.002) -> np.ndarray:
        """Ground truth: the object's surface as straight-down rays on a grid of
        `spacing` m over its bounding box hit it (world points (N,3)), what an
        operator sees of it from above, free of sensor noise."""
        lo, hi = self.object_aabb(name)
        xs = np.arange(lo[0], hi[0] + spacing, spacing)
        ys = np.arange(lo[1], hi[1] + spacing, spacing)
        gx, gy = (g.ravel() for g in np.meshgrid(xs, ys))
        starts = np.column_stack([gx, gy, np.full_like(gx, hi[2] + 0.05)])
        ends = np.column_stack([gx, gy, np.full_like(gx, lo[2] - 0.01)])
        hits = []
        with self.locked() as world:
            body = world.body(name)
            for k in range(0, len(starts), RAY_BATCH):
                for h in p.rayTestBatch(starts[k : k + RAY_BATCH].tolist(),
                                        ends[k : k + RAY_BATCH].tolist(),
                                        physicsClientId=world.client):  # fmt: skip
                    if h[0] == body:
                        hits.append(h[3])
        return np.array(hits, dtype=float).reshape(-1, 3)

    def palm_pose(self) -> np.ndarray:
        """Ground truth: worldMpalm (4x4), to check what the host estimates."""
        with self.locked() as world:
            state = p.getLinkState(self.robot, self.physics_link("palm"),
                                   computeForwardKinematics=True,
                                   physicsClientId=world.client)  # fmt: skip
        out = np.eye(4)
        out[:3, :3] = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
        out[:3, 3] = state[4]
        return out

    def camera_position(self) -> np.ndarray:
        """Where the depth camera is, as its calibration says (not ground truth)."""
        with self.locked() as world:
            if world.camera is None:
                raise RuntimeError(f"scene {world.scene_name!r} has no camera")
            return np.array(world.camera.calibrated_pose.position, dtype=float)

    def turn_rp_joints_by_hand(self, angles: Sequence[float]) -> None:
        """The operator turns the RP joints (rad, rp1 and rp2) by hand while teaching:
        only allowed with the latches released (tendons slack)."""
        assert self.world is not None and self.physics is not None and self.robot is not None
        target = np.asarray(angles, dtype=float).reshape(-1)
        if target.shape != (2,) or not np.isfinite(target).all():
            raise ValueError(f"two finite RP angles needed, got {angles!r}")
        rp = self.options.spec.rp
        if ((target < rp.lower - 1e-9) | (target > rp.upper + 1e-9)).any():
            raise ValueError(f"RP angles {np.degrees(target)} deg outside the joints' range")
        with self.locked() as world:
            if any(self.physics.rp_locked.values()):
                raise RuntimeError("the RP latches are engaged: open the gripper first")
            for k in range(2):
                joint = self.physics.joint_ids[k]
                p.resetJointState(self.robot, joint, float(target[k]), 0.0,
                                  physicsClientId=world.client)  # fmt: skip

    def snapshot(self, path: str | Path) -> Path:
        """A PNG of the gripper, the arm and the objects, seen from the front left."""
        with self._held_for_a_look() as world:
            palm = np.array(p.getLinkState(self.robot, self.physics_link("palm"),
                                           physicsClientId=world.client)[4])  # fmt: skip
            target = (palm + np.array([0.0, 0.0, -0.14])).tolist()
            eye = (palm + np.array([0.28, -0.3, 0.09])).tolist()  # inside the cage
            image = world.snapshot(eye=tuple(eye), target=tuple(target))
        return save_png(path, image)

    def snapshot_object(self, path: str | Path, name: str) -> Path:
        """A PNG of an object and the hand around it, from the front right at a
        fixed offset (however the palm is turned, the arm stays out of the view)."""
        c = self.object_centre(name)
        eye = (float(c[0]) + 0.25, float(c[1]) - 0.25, float(c[2]) + 0.12)
        target = (float(c[0]), float(c[1]), float(c[2]) + 0.03)
        with self._held_for_a_look() as world:
            image = world.snapshot(eye=eye, target=target)
        return save_png(path, image)

    @contextlib.contextmanager
    def _held_for_a_look(self) -> Iterator[World]:
        """The world for a render, the physics held on purpose meanwhile: a snapshot
        takes a tenth of a second or more, which the endpoints must not read as a
        stalled simulation (the arm server's `stall_after`), and the PNG is written
        after the physics steps again."""
        hold = self.held() if self.loop is not None else contextlib.nullcontext()
        with hold, self.locked() as world:
            yield world

    def physics_link(self, name: str) -> int:
        """pybullet link index of a named link of the arm + gripper."""
        assert self.world is not None and self.robot is not None
        c = self.world.client
        for j in range(p.getNumJoints(self.robot, physicsClientId=c)):
            if p.getJointInfo(self.robot, j, physicsClientId=c)[12].decode() == name:
                return j
        raise KeyError(f"no link {name!r} in the arm + gripper")


def run_sim(options: SimOptions, endpoints_path: str) -> int:
    """`rpgrip sim`: run until SIGTERM, with the endpoints in a JSON file."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with Simulator(options) as sim:
        ends = sim.endpoints
        ends.save(endpoints_path)
        print(f"sensor board on {ends.sensor_port}, servos on {ends.servo_port}", flush=True)
        camera = f", camera on {ends.camera_endpoint}" if ends.camera_endpoint else ""
        print(f"arm on {ends.arm_endpoint}{camera}; endpoints in {endpoints_path}", flush=True)
        assert sim.loop is not None
        try:
            while sim.loop.running and not stop.wait(0.5):
                pass
        finally:
            # Its endpoints die with the simulator: leave no file pointing at them.
            Path(endpoints_path).unlink(missing_ok=True)
        if sim.loop.error is not None:
            print(f"physics loop failed: {sim.loop.error!r}", flush=True)
            return 1
    return 0


def bench_sim(seconds: float = 5.0, images: int = 10, seed: int = 0) -> dict[str, Any]:
    """Physics steps per second of the whole cell (arm + gripper + object, gripper
    closing, so contacts and tendons are live), and seconds per depth image."""
    import platform
    import time

    from rpgrip.sim.camera import Intrinsics

    sim = Simulator(SimOptions(scene="grasp", seed=seed)).build()
    try:
        assert sim.world is not None and sim.physics is not None
        client, physics = sim.world.client, sim.physics
        for finger in range(3):
            physics.command_winding(finger, 4.0, 0.6)
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(100):
                p.stepSimulation(physicsClientId=client)
                physics.step(TIME_STEP)
            steps += 100
        elapsed = time.perf_counter() - t0
        per_image: dict[str, float] = {}
        for w, h in ((320, 240), (640, 480)):
            camera = sim.world.add_camera(intrinsics=Intrinsics(w, h), seed=seed)
            t1 = time.perf_counter()
            for _ in range(images):
                camera.point_cloud()
            per_image[f"{w}x{h}"] = (time.perf_counter() - t1) / images
    finally:
        sim.stop()
    return {
        "bench": "sim",
        "physics_steps_per_s": steps / elapsed,
        "real_time_factor_possible": steps / elapsed * TIME_STEP,
        "time_step_s": TIME_STEP,
        "seconds_per_depth_image_with_cloud": per_image,
        "python": platform.python_version(),
    }
