"""The servo plant's motion profile (Profile Velocity and Acceleration), and the
drive closing in step through it, over real ptys against the emulator."""

from __future__ import annotations

import pytest

from rpgrip.host.dynamixel import Register
from rpgrip.host.dynamixel.protocol import OperatingMode
from rpgrip.host.endpoints import Endpoints
from rpgrip.host.gripper import Gripper
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.sensor_model import SensorModel
from rpgrip.sim.devices.plant import FirstOrderPlant, PlantCommand
from rpgrip.sim.devices.sensor_board import SensorBoardEmulator
from rpgrip.sim.emulate import HOST_BUS_LATENCY_MS, gripper_bus

MAX_READS = 100_000  # state reads before a close that does not progress fails


def _command(goal: float, **profile: float) -> PlantCommand:
    return PlantCommand(True, OperatingMode.CURRENT_BASED_POSITION, goal, 0.0, 1.0, 1.2, **profile)


def _run(plant: FirstOrderPlant, command: PlantCommand, seconds: float, dt: float = 0.001):
    """Positions of `plant` every `dt` for `seconds`, `command` held."""
    plant.step(command, 0.0)
    out = []
    for k in range(1, round(seconds / dt) + 1):
        out.append(plant.step(command, k * dt).position)
    return out


def test_profile_velocity_caps_the_unloaded_speed_and_still_reaches_the_goal() -> None:
    free = _run(FirstOrderPlant.for_model("XM430-W350"), _command(6.0), 0.5)
    capped = _run(FirstOrderPlant.for_model("XM430-W350"), _command(6.0, profile_velocity=1.0), 7.0)
    assert free[-1] > 1.5  # on its own the servo is well past 1 rad in 0.5 s
    speed = (capped[400] - capped[200]) / 0.2
    assert speed == pytest.approx(1.0, rel=0.05)
    # The setpoint keeps its pace to the goal (6 s), where it stops.
    assert capped[-1] == pytest.approx(6.0, abs=0.02)


def test_profile_acceleration_ramps_the_speed_up_and_down() -> None:
    plant = FirstOrderPlant.for_model("XM430-W350")
    x = _run(plant, _command(2.0, profile_velocity=2.0, profile_acceleration=10.0), 2.0)
    early = (x[60] - x[40]) / 0.02  # around t = 0.05 s: speed ~ a t = 0.5 rad/s
    cruise = (x[350] - x[300]) / 0.05  # past the ramp (0.2 s): the profile speed
    assert early < 0.8
    assert cruise == pytest.approx(2.0, rel=0.05)
    assert x[-1] == pytest.approx(2.0, abs=0.01)
    assert max(x) <= 2.0 + 0.01  # slows down onto the goal rather than past it


def test_a_stalled_servo_under_a_profile_still_pulls_its_full_current() -> None:
    plant = FirstOrderPlant.for_model("XM430-W350", stop_position=0.5)
    cmd = _command(6.0, profile_velocity=1.0)
    _run(plant, cmd, 8.0)
    assert plant.position == pytest.approx(0.5, abs=1e-6)
    assert plant.current == pytest.approx(1.0)  # the goal current: a stall the host sees


@pytest.fixture
def free_rig():
    bus, _ = gripper_bus({})  # nothing in the fingers' way
    with SensorBoardEmulator() as sensors, bus:
        ends = Endpoints(sensors.port, bus.path, bus_latency_ms=HOST_BUS_LATENCY_MS)
        with Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal()) as gripper:
            yield gripper, bus


def _spread_when_one_is_halfway(gripper: Gripper, in_step: bool) -> float:
    """Close all three tendons; when the first passes half its travel, the
    spread of the three travels as a share of the leader's."""
    tendons = gripper.drive.config.tendons
    full = {t.finger: t.travel_rad * t.pulley_radius_m for t in tendons}
    cmd = MotorCommand(
        travel_m=dict(full), current_a={t.finger: 0.4 * t.current_limit_a for t in tendons}
    )
    gripper.drive.command(cmd, in_step=in_step)
    for _ in range(MAX_READS):  # a condition, not a clock: the servos' own progress
        state = gripper.drive.state()
        travel = [state[f].travel_m for f in full]
        if max(travel) > 0.5 * min(full.values()):
            return (max(travel) - min(travel)) / max(travel)
    raise AssertionError(f"no tendon wound half its travel in {MAX_READS} reads: {travel}")


def test_closing_in_step_keeps_the_fingers_with_the_thumb(free_rig) -> None:
    gripper, bus = free_rig
    apart = _spread_when_one_is_halfway(gripper, in_step=False)
    gripper.open()
    together = _spread_when_one_is_halfway(gripper, in_step=True)
    assert apart > 0.25  # the XM430 fingers outrun the XM540 thumb
    assert together < 0.1
    speed = gripper.drive.in_step_speed()
    for t in gripper.drive.config.tendons:
        raw = bus.servo(t.servo_id).get(Register.PROFILE_VELOCITY)
        assert gripper.bus.table(t.servo_id)[Register.PROFILE_VELOCITY].to_si(raw) == (
            pytest.approx(speed, rel=0.02)
        )
    gripper.open()  # an ordinary command takes the profile off again
    for t in gripper.drive.config.tendons:
        assert bus.servo(t.servo_id).get(Register.PROFILE_VELOCITY) == 0
