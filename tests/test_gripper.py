"""Gripper and TendonDrive over real ptys, against the sensor-board and
DYNAMIXEL emulators (first-order servo plants; a position stop is an object)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from rpgrip.host.dynamixel import Register
from rpgrip.host.dynamixel.protocol import HardwareErrorBit
from rpgrip.host.endpoints import Endpoints
from rpgrip.host.errors import CommTimeout, HardwareError
from rpgrip.host.files import FileFormatError
from rpgrip.host.finger_kinematics import fingers_oppose, thumb_balance
from rpgrip.host.gripper import Gripper, RPNotLocked, UnsafeCommand
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import SENSOR_JOINTS, rp_index
from rpgrip.host.tendon_drive import DriveConfig, MotionTimeout, ServoClockStalled
from rpgrip.sim.devices.sensor_board import SensorBoardEmulator
from rpgrip.sim.emulate import HOST_BUS_LATENCY_MS, gripper_bus

OPEN_RAD = math.pi  # DriveConfig.default(): open at raw position 2048


@pytest.fixture
def rig(request):
    stops = getattr(request, "param", {1: 2.0, 2: 2.5, 3: 3.0})
    bus, plants = gripper_bus(stops)
    with SensorBoardEmulator() as sensors, bus:
        sensors.set_voltages([500 + 400 * k for k in range(8)])
        ends = Endpoints(sensors.port, bus.path, bus_latency_ms=HOST_BUS_LATENCY_MS)
        with Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal()) as gripper:
            yield gripper, bus, plants, sensors


def test_close_stalls_on_the_object_and_locks_rp_joints(rig):
    gripper, _, plants, _ = rig
    verdict = gripper.close(effort=0.5)
    assert verdict == {0: "stalled", 1: "stalled", 2: "stalled"}
    state = gripper.tendons()
    for finger, servo_id in ((0, 1), (1, 2), (2, 3)):
        assert state[finger].motor_rad == pytest.approx(plants[servo_id].stop_position - OPEN_RAD,
                                                        abs=0.01)  # fmt: skip
    limit = {t.finger: t.current_limit_a for t in gripper.drive.config.tendons}
    assert state[1].current_a == pytest.approx(0.5 * limit[1], rel=0.05)
    assert gripper.rp_locked == {1: True, 2: True}
    with gripper.holding(), pytest.raises(UnsafeCommand):
        gripper.open()
    gripper.open()
    assert gripper.rp_locked == {1: False, 2: False}
    assert all(abs(s.motor_rad) < 0.05 for s in gripper.tendons().values())


BALANCES = [((0, 0), 1.0), ((30, 30), math.sqrt(3)), ((60, 60), 2.0), ((90, 90), math.sqrt(3))]


@pytest.mark.parametrize(("rp_deg", "ratio"), BALANCES)
def test_thumb_balance_cancels_the_fingers_pull_along_its_line(rp_deg, ratio):
    assert thumb_balance(tuple(np.radians(rp_deg))) == pytest.approx(ratio)


def test_thumb_balance_reads_an_rp_angle_past_a_stop_as_the_stop():
    assert thumb_balance(tuple(np.radians((-3, 95)))) == pytest.approx(
        thumb_balance(tuple(np.radians((0, 90))))
    )


def test_which_fingers_close_against_each_other():
    """The thumb opposes either finger at any RP setting; the two RP fingers each
    other only while their closing lines are more than 90 degrees apart."""
    for rp in (0, 30, 60, 90):
        assert fingers_oppose([0, 1], tuple(np.radians((rp, rp))))
        assert fingers_oppose([2, 0], tuple(np.radians((rp, rp))))
    assert fingers_oppose([1, 2], (0.0, 0.0))  # the Y tripod: 120 degrees apart
    assert not fingers_oppose([1, 2], tuple(np.radians((30, 30))))  # 60 apart
    assert not fingers_oppose([1, 2], tuple(np.radians((60, 60))))  # side by side
    assert not fingers_oppose([0], (0.0, 0.0)) and not fingers_oppose([], (0.0, 0.0))


def test_a_balanced_grip_pulls_the_thumb_against_the_fingers_at_the_rp_setting(rig):
    """The fingers pull `effort` of their limit; the thumb's XM540 pulls 1x their
    tension at RP 0/0 and 2x at 60/60 (at equal efforts it pulls 2.25x at any
    setting), and the servos on the wire are sent those currents."""
    gripper, _, _, _ = rig
    spec, tendons = gripper.spec, {t.finger: t for t in gripper.drive.config.tendons}
    k = {s.finger: s.torque_per_amp / tendons[s.finger].pulley_radius_m for s in spec.servos}

    def tension(currents, finger):
        return currents[finger] * k[finger]

    equal = gripper.grip_currents(0.5, balanced=False)
    assert tension(equal, 0) / tension(equal, 1) == pytest.approx(2.25, rel=0.01)
    for rp_deg, ratio in (((0, 0), 1.0), ((60, 60), 2.0)):
        currents = gripper.grip_currents(0.5, rp_rad=tuple(np.radians(rp_deg)))
        assert currents[1] == currents[2] == pytest.approx(0.5 * tendons[1].current_limit_a)
        assert tension(currents, 0) / tension(currents, 1) == pytest.approx(ratio)
    measured = np.array([gripper.joint_state().h_c[rp_index(f)] for f in (1, 2)])
    want = gripper.grip_currents(0.5, rp_rad=tuple(measured))
    gripper.close(effort=0.5)
    state = gripper.tendons()
    assert state[0].current_a == pytest.approx(want[0], rel=0.05)
    assert state[0].current_a < 0.5 * tendons[0].current_limit_a


@pytest.mark.parametrize("rig", [{1: 2.0, 2: 2.0, 3: None}], indirect=True)
def test_free_finger_reaches_goal_and_leaves_its_rp_joint_unlocked(rig):
    gripper, _, _, _ = rig
    verdict = gripper.close(effort=0.5)
    assert verdict == {0: "stalled", 1: "stalled", 2: "reached"}
    assert gripper.rp_locked == {1: True, 2: False}
    with pytest.raises(RPNotLocked, match=r"\[2\]"), gripper.holding():
        pass


@pytest.mark.parametrize("rig", [{1: None, 2: None, 3: None}], indirect=True)
def test_default_waits_cover_a_full_free_travel(rig):
    """Nothing in the way: every servo winds its whole travel (the thumb's XM540
    about 3 s at no load) and unwinds it at open()'s lower current, within the
    waits the commands derive (`motion_timeout`), with no timeout given."""
    gripper, _, _, _ = rig
    assert gripper.close(effort=0.6) == dict.fromkeys(range(3), "reached")
    travel = {t.finger: t.travel_rad for t in gripper.drive.config.tendons}
    for finger, s in gripper.tendons().items():
        assert s.motor_rad == pytest.approx(travel[finger], abs=0.01)
    assert gripper.open() == dict.fromkeys(range(3), "reached")


def test_goals_and_currents_are_clamped(rig):
    gripper, bus, _, _ = rig
    cfg = gripper.drive.config.tendon(1)
    gripper.drive.command(MotorCommand(travel_m={1: 10.0}, current_a={1: 50.0}))
    gripper.tendons()  # a round trip: the sync write (no reply) has been processed
    servo = bus.servo(cfg.servo_id)
    goal_ticks = servo.get(Register.GOAL_POSITION) - cfg.open_position
    assert goal_ticks == round(cfg.travel_rad * 4096 / (2 * math.pi))
    table = gripper.bus.table(cfg.servo_id)
    goal_a = table[Register.GOAL_CURRENT].to_si(servo.get(Register.GOAL_CURRENT))
    assert goal_a == pytest.approx(cfg.current_limit_a, rel=0.01)


def test_a_connected_gripper_has_its_sensor_state_at_once():
    """`connect` returns once a sample of the new stream is in: a state read right
    after it (as the reconfiguration's first step does) finds it, not CommTimeout
    (the first sample comes milliseconds after the start)."""
    bus, _ = gripper_bus({1: 2.0, 2: 2.5, 3: 3.0})
    with SensorBoardEmulator() as sensors, bus:
        ends = Endpoints(sensors.port, bus.path, bus_latency_ms=HOST_BUS_LATENCY_MS)
        gripper = Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal())
        t0 = time.monotonic()
        with gripper:
            sample = gripper.sensors.latest(max_age=5.0)
            assert sample.received >= t0 and len(sample.counts) == len(SENSOR_JOINTS)


def test_a_board_that_never_streams_fails_the_connect_with_a_timeout(monkeypatch):
    bus, _ = gripper_bus({1: 2.0, 2: 2.5, 3: 3.0})
    with SensorBoardEmulator() as sensors, bus:
        ends = Endpoints(sensors.port, bus.path, bus_latency_ms=HOST_BUS_LATENCY_MS)
        gripper = Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal())
        monkeypatch.setattr(gripper.sensors, "start", lambda: None)  # a board that stays quiet
        monkeypatch.setattr("rpgrip.host.gripper.FIRST_SAMPLE_TIMEOUT_S", 0.5)
        with pytest.raises(CommTimeout, match=r"no sample within 0\.5 s of starting"):
            gripper.connect()
        assert not gripper.bus.is_connected  # what it opened is released


def test_joint_state_through_the_sensor_model(rig):
    gripper = rig[0]
    gripper.close(effort=0.5)
    js = gripper.joint_state()
    assert js.h_c.shape == (14,)
    model = gripper.sensor_model
    sample = gripper.sensors.latest()
    expected = np.array(sample.counts) * model.gain + model.offset
    np.testing.assert_allclose(js.h_c[list(SENSOR_JOINTS)], expected, atol=0.02)
    assert js.rp_locked == {1: True, 2: True}
    assert np.all(np.isfinite(js.h_c))


def test_overload_is_a_hardware_error_until_recovered(rig):
    gripper, bus, _, _ = rig
    bus.raise_hardware_error(2, int(HardwareErrorBit.OVERLOAD))
    with pytest.raises(HardwareError) as info:
        gripper.tendons()
    assert "OVERLOAD" in info.value.bits
    gripper.drive.recover()
    assert set(gripper.tendons()) == {0, 1, 2}


def test_lost_bus_during_motion_is_typed(rig):
    gripper, bus, _, _ = rig
    gripper.drive.command(MotorCommand(travel_m={0: 0.02}, current_a={0: 0.5}))
    bus.faults.silent = True
    with pytest.raises(CommTimeout):
        gripper.drive.wait_settled(timeout=1.0)


def test_drive_config_file(tmp_path):
    cfg = DriveConfig.default()
    path = cfg.save(tmp_path / "drive.json")
    assert DriveConfig.load(path) == cfg
    text = path.read_text().replace('"finger": 2', '"finger": 1')
    (tmp_path / "dup.json").write_text(text)
    with pytest.raises(FileFormatError, match="one tendon per finger"):
        DriveConfig.load(tmp_path / "dup.json")


def _rig_with_servo_clock(tick_clock):
    bus, _ = gripper_bus({1: 2.0, 2: 2.5, 3: 3.0}, tick_clock=tick_clock)
    sensors = SensorBoardEmulator()
    return bus, sensors


def test_a_wait_counts_the_servos_clock_so_a_slow_simulation_is_waited_for():
    """Servos whose clock runs at a fifth of the wall clock (a simulator slowed by
    a busy machine): the thumb's stroke takes longer on the wall clock than the
    timeout allows, but not on the servos' clock, which is what counts."""
    t0 = time.monotonic()
    bus, sensors = _rig_with_servo_clock(lambda: (time.monotonic() - t0) / 5.0)
    with sensors, bus:
        ends = Endpoints(sensors.port, bus.path, bus_latency_ms=HOST_BUS_LATENCY_MS)
        with Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal()) as gripper:
            gripper.drive.command(MotorCommand(travel_m={0: 0.03}, current_a={0: 0.5}))
            start = time.monotonic()
            assert gripper.drive.wait_settled(timeout=1.0) == {0: "stalled"}
            assert time.monotonic() - start > 1.0  # past the timeout on the wall clock


def test_a_wait_on_servos_whose_clock_stands_still_ends_with_a_clear_error():
    bus, sensors = _rig_with_servo_clock(lambda: 0.0)
    with sensors, bus:
        ends = Endpoints(sensors.port, bus.path, bus_latency_ms=HOST_BUS_LATENCY_MS)
        with Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal()) as gripper:
            gripper.drive.command(MotorCommand(travel_m={0: 0.02}, current_a={0: 0.5}))
            with pytest.raises(ServoClockStalled, match=r"servos' clock advanced 0\.00 s"):
                gripper.drive.wait_settled(timeout=0.05)


@pytest.mark.parametrize("rig", [{1: None, 2: None, 3: None}], indirect=True)
def test_a_grip_whose_tendons_keep_moving_is_an_outcome_not_a_device_fault(rig):
    from rpgrip.planner.execution import GraspExecutionError, grip

    gripper, _, _, _ = rig
    slow = MotorCommand(travel_m={0: 0.09}, current_a={0: 0.3})  # a long stroke, nothing in it
    with pytest.raises(GraspExecutionError) as info:
        grip(gripper, slow, timeout=0.2)
    assert info.value.stage == "grip not settled"
    cause = info.value.__cause__
    assert isinstance(cause, MotionTimeout) and not isinstance(cause, ServoClockStalled)
