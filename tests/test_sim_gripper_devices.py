"""The seams the simulator process uses: the DYNAMIXEL emulator on the pybullet
tendons (PybulletTendonPlant), driven by the host's TendonDrive and Gripper over
real ptys, and the joint sensors feeding the sensor-board emulator."""

from __future__ import annotations

import threading
import time

import numpy as np
import pybullet as p
import pytest

from rpgrip.host.dynamixel import DynamixelBus
from rpgrip.host.dynamixel.control_table import XM430_W350, XM540_W270
from rpgrip.host.endpoints import Endpoints
from rpgrip.host.gripper import Gripper
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import DEFAULT_SPEC, SENSOR_JOINTS, flexion_index
from rpgrip.host.tendon_drive import DriveConfig, TendonDrive
from rpgrip.host.urdf import write_gripper_urdf
from rpgrip.sim.devices.dynamixel_emulator import DynamixelEmulator, EmulatedServo
from rpgrip.sim.devices.plant import ServoPlant
from rpgrip.sim.devices.sensor_board import SensorBoardEmulator
from rpgrip.sim.gripper_physics import GripperPhysics, PybulletTendonPlant
from rpgrip.sim.sensors import JointSensors, SensorErrors
from rpgrip.sim.simulator import HOST_BUS_LATENCY_MS

DT = 1e-3
SPEC = DEFAULT_SPEC
DEG = np.pi / 180
TABLES = {"XM430-W350": XM430_W350, "XM540-W270": XM540_W270}


class PhysicsLoop:
    """The simulator's loop in miniature: steps pybullet and the gripper physics
    under a lock at a real-time factor, in its own thread, and between steps lets
    the servo bus answer a pending request first (`serve`, as the simulator does)."""

    def __init__(self, urdf: str, factor: float = 1.0) -> None:
        self.client = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setTimeStep(DT, physicsClientId=self.client)
        self.body = p.loadURDF(urdf, useFixedBase=True, physicsClientId=self.client)
        self.physics = GripperPhysics(self.client, self.body)
        self.lock = threading.Lock()
        self.factor = factor
        self.serve: DynamixelEmulator | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        start = time.monotonic()
        steps = 0
        while not self._stop.is_set():
            with self.lock:
                for _ in range(5):
                    p.stepSimulation(physicsClientId=self.client)
                    self.physics.step(DT)
                    if self.serve is not None:
                        self.serve.serve_pending()
                steps += 5
            ahead = steps * DT / self.factor - (time.monotonic() - start)
            if ahead > 0:
                time.sleep(ahead)

    def __enter__(self) -> PhysicsLoop:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        p.disconnect(self.client)


@pytest.fixture(scope="module")
def urdf(tmp_path_factory):
    return str(write_gripper_urdf(tmp_path_factory.mktemp("models") / "gripper.urdf"))


def servo_bus(loop: PhysicsLoop) -> DynamixelEmulator:
    servos = [
        EmulatedServo(s.servo_id, TABLES[s.model], PybulletTendonPlant(loop.physics, s.finger))
        for s in SPEC.servos
    ]
    loop.serve = DynamixelEmulator(servos)
    return loop.serve


def test_plant_is_a_servo_plant(urdf):
    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(urdf, useFixedBase=True, physicsClientId=client)
        plant = PybulletTendonPlant(GripperPhysics(client, body), 1)
        assert isinstance(plant, ServoPlant)
        with pytest.raises(ValueError):
            PybulletTendonPlant(plant.physics, 3)
    finally:
        p.disconnect(client)


def test_tendon_drive_moves_a_finger_through_the_emulator_on_pybullet(urdf):
    with (
        PhysicsLoop(urdf) as loop,
        servo_bus(loop) as emu,
        DynamixelBus(latency_ms=HOST_BUS_LATENCY_MS) as bus,
    ):
        physics = loop.physics
        bus.connect(emu.path, 1_000_000)
        drive = TendonDrive(bus, DriveConfig.default())
        drive.setup()
        state = drive.state()
        assert all(abs(state[f].motor_rad) < 0.01 for f in range(3))  # open = raw 2048
        # Wind finger 1's tendon 4 mm: the servo reaches it, the finger flexes.
        drive.command(MotorCommand(travel_m={1: 0.004}, current_a={1: 0.5}))
        assert drive.wait_settled(timeout=5.0) == {1: "reached"}
        snap = physics.snapshot
        assert snap.winding[1] == pytest.approx(0.4, abs=0.03)
        assert snap.h_c[flexion_index(1, 1)] > 15 * DEG
        assert abs(drive.state()[1].motor_rad - physics.snapshot.winding[1]) < 0.01
        # Close all three hard: each tendon stalls at its current cap, fingers on
        # their stops, and the RP joints latch.
        caps = {0: 0.8, 1: 0.4, 2: 0.4}
        travel = {f: 0.09 for f in range(3)}
        drive.command(MotorCommand(travel_m=travel, current_a=caps))
        assert drive.wait_settled(timeout=8.0) == dict.fromkeys(range(3), "stalled")
        state = drive.state()
        for finger, amps in caps.items():
            assert state[finger].current_a == pytest.approx(amps, abs=0.02)
            i = flexion_index(finger, 1)
            assert physics.snapshot.h_c[i] > 80 * DEG
        assert physics.snapshot.rp_locked == (True, True)


def test_gripper_closes_on_an_object_and_estimates_its_joints(urdf):
    """The whole host Gripper on both emulators over the physics: it closes the
    thumb on a box (stall) and the fingers free, sees its RP joints lock, and its
    joint state (sensor model) tracks the true joints where they are sensed."""
    loop = PhysicsLoop(urdf)
    box_shape = p.createCollisionShape(
        p.GEOM_BOX, halfExtents=[0.015, 0.015, 0.07], physicsClientId=loop.client
    )
    p.createMultiBody(0, box_shape, basePosition=[0.005, 0, 0.09], physicsClientId=loop.client)
    sensors = JointSensors.for_physics(loop.physics, SensorErrors.off())
    board = SensorBoardEmulator(source=sensors)
    with loop, servo_bus(loop) as emu, board:
        ends = Endpoints(board.port, emu.path, bus_latency_ms=HOST_BUS_LATENCY_MS)
        gripper = Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal())
        with gripper:
            verdict = gripper.close(effort=0.4, timeout=5.0)
            assert verdict == {0: "stalled", 1: "stalled", 2: "stalled"}
            assert gripper.rp_locked == {1: True, 2: True}
            truth = loop.physics.true_joint_angles()
            js = gripper.joint_state()
            sensed = list(SENSOR_JOINTS)
            # Quantisation (4.9 mV a count) and the board's filter: well under a degree.
            assert np.abs(js.h_c[sensed] - truth[sensed]).max() < 1.0 * DEG
            gripper.open(timeout=5.0)
            assert gripper.rp_locked == {1: False, 2: False}
            assert loop.physics.snapshot.rp_locked == (False, False)
