"""DynamixelBus against the servo emulator over a real pty: typed errors, retries,
no stale data, the stall of a tendon against an object."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from rpgrip.host.dynamixel import (
    XM430_W350,
    XM540_W270,
    DynamixelBus,
    HardwareErrorBit,
    LatencyWarning,
    OperatingMode,
    Register,
)
from rpgrip.host.dynamixel.bus import ftdi_latency_path, lower_latency_timer
from rpgrip.host.errors import (
    CommandRejected,
    CommTimeout,
    DeviceNotConnected,
    HardwareError,
    ProtocolError,
)
from rpgrip.sim.devices.dynamixel_emulator import DynamixelEmulator
from rpgrip.sim.devices.plant import FirstOrderPlant
from rpgrip.sim.emulate import HOST_BUS_LATENCY_MS
from rpgrip.sim.servo_bench import bench_servo

IDS = (1, 2, 3)
# The answer latency the emulated bus asks a host to allow (its endpoints file's
# bus_latency_ms): the emulator is a thread on a shared machine, not a servo.
LATENCY_MS = HOST_BUS_LATENCY_MS


def timeout_s(bus: DynamixelBus) -> float:
    """The bus's per-try answer timeout for a short packet (the SDK's formula)."""
    return (2.0 * bus.latency_ms + 2.0) / 1000.0


@pytest.fixture
def emu() -> Iterator[DynamixelEmulator]:
    with DynamixelEmulator.gripper(reboot_time_s=0.05) as e:
        yield e


@pytest.fixture
def bus(emu: DynamixelEmulator) -> Iterator[DynamixelBus]:
    with DynamixelBus(latency_ms=LATENCY_MS) as b:
        b.connect(emu.path, 1_000_000)
        yield b


def wait_until(predicate: Callable[[], bool], timeout: float = 3.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError("condition not reached in time")
        time.sleep(0.005)


# --- basics -------------------------------------------------------------------


def test_ping_scan_and_tables(bus: DynamixelBus) -> None:
    assert [bus.ping(i) for i in IDS] == [1120, 1020, 1020]
    assert bus.table(1) is XM540_W270 and bus.table(2) is XM430_W350
    assert bus.scan(range(0, 6)) == {1: 1120, 2: 1020, 3: 1020}
    assert bus.scan() == {1: 1120, 2: 1020, 3: 1020}  # broadcast ping
    bus.attach(2, XM430_W350)
    with pytest.raises(ProtocolError, match="not XM540-W270"):
        bus.attach(2, XM540_W270)


def test_pty_needs_no_latency_timer(emu: DynamixelEmulator) -> None:
    assert ftdi_latency_path(emu.path) is None
    with DynamixelBus() as bus:  # nothing to lower on a pty: 1 ms unless told
        bus.connect(emu.path, 1_000_000)
        assert bus.latency_ms == 1.0


def test_read_write_by_register_name(emu: DynamixelEmulator, bus: DynamixelBus) -> None:
    bus.write(2, Register.LED, 1)
    assert bus.read(2, Register.LED) == 1
    bus.set_operating_mode(3, OperatingMode.EXTENDED_POSITION)
    bus.write(3, Register.GOAL_POSITION, -2000)  # signed
    assert bus.read(3, Register.GOAL_POSITION) == -2000
    assert emu.servo(2).get(Register.LED) == 1
    block = bus.read_block(1, Register.PRESENT_INPUT_VOLTAGE, Register.PRESENT_TEMPERATURE)
    assert block == {Register.PRESENT_INPUT_VOLTAGE: 120, Register.PRESENT_TEMPERATURE: 30}


def test_out_of_range_values_are_refused_before_sending(
    emu: DynamixelEmulator, bus: DynamixelBus
) -> None:
    bus.ping(2)
    before = emu.stats.packets
    with pytest.raises(ValueError, match="LED"):
        bus.write(2, Register.LED, 2)
    with pytest.raises(ValueError, match="one of"):
        bus.write(2, Register.OPERATING_MODE, 2)
    with pytest.raises(ValueError, match="read-only"):
        bus.write(2, Register.PRESENT_POSITION, 0)
    assert emu.stats.packets == before
    # limits held in other registers: Goal Current vs Current Limit
    bus.set_current_limit(2, 400)
    with pytest.raises(ValueError, match="limit"):
        bus.write(2, Register.GOAL_CURRENT, 401)
    with pytest.raises(ValueError):
        bus.sync_write_goal_currents({2: -450, 3: 10})
    bus.write(2, Register.GOAL_CURRENT, -400)
    # Goal Position in position mode is bounded by the position limits
    with pytest.raises(ValueError, match=r"0\.\.4095"):
        bus.write(3, Register.GOAL_POSITION, 5000)
    bus.set_operating_mode(3, OperatingMode.EXTENDED_POSITION)
    bus.write(3, Register.GOAL_POSITION, 5000)  # allowed there
    assert emu.servo(3).get(Register.GOAL_POSITION) == 5000


def test_servo_refusals_raise_command_rejected(bus: DynamixelBus) -> None:
    bus.set_torque(1, True)
    with pytest.raises(CommandRejected, match="access error"):
        bus.set_operating_mode(1, OperatingMode.CURRENT_BASED_POSITION)  # EEPROM, torque on
    bus.set_torque(1, False)
    bus.set_operating_mode(1, OperatingMode.CURRENT_BASED_POSITION)
    assert bus.read(1, Register.OPERATING_MODE) == OperatingMode.CURRENT_BASED_POSITION
    bus.set_return_delay(1, 0)
    assert bus.read(1, Register.RETURN_DELAY_TIME) == 0


def test_sync_read_state_is_one_contiguous_sync_read(
    emu: DynamixelEmulator, bus: DynamixelBus
) -> None:
    for i in IDS:
        bus.ping(i)
        bus.set_operating_mode(i, OperatingMode.EXTENDED_POSITION)
    bus.set_torque(IDS, True)
    goals = {1: 800, 2: -600, 3: 1200}
    bus.sync_write_goal_positions(goals)
    wait_until(lambda: all(abs(s.position - goals[i]) <= 2
                           for i, s in bus.sync_read_state(IDS).items()))  # fmt: skip
    packets = emu.stats.packets
    state = bus.sync_read_state(IDS)
    assert emu.stats.packets == packets + 1  # one instruction on the wire
    assert all(abs(state[i].position - g) <= 2 for i, g in goals.items())
    for i in IDS:
        servo = emu.servo(i)
        assert state[i].position == servo.get(Register.PRESENT_POSITION)
        assert state[i].current == servo.get(Register.PRESENT_CURRENT)
        assert state[i].velocity == servo.get(Register.PRESENT_VELOCITY)
        assert state[i].tick_ms == servo.get(Register.REALTIME_TICK)  # the servo's clock too
    assert state[2].position_rad == pytest.approx(-600 * 2 * 3.14159265 / 4096, rel=1e-3)
    fast = bus.sync_read_state(IDS, fast=True)
    assert all(abs(fast[i].position - state[i].position) <= 2 for i in IDS)
    block = bus.sync_read([2, 3], Register.GOAL_POSITION, Register.GOAL_POSITION)
    assert block == {2: {Register.GOAL_POSITION: -600}, 3: {Register.GOAL_POSITION: 1200}}


def test_sync_write_goal_currents(emu: DynamixelEmulator, bus: DynamixelBus) -> None:
    bus.sync_write_goal_currents({1: 900, 2: -300, 3: 0})
    wait_until(lambda: emu.servo(1).get(Register.GOAL_CURRENT) == 900)
    assert emu.servo(2).get(Register.GOAL_CURRENT) == -300


# --- faults ---------------------------------------------------------------------


def test_timeout_after_bounded_retries(emu: DynamixelEmulator, bus: DynamixelBus) -> None:
    bus.ping(2)
    emu.faults.silent_ids = frozenset({2})
    before = dict(bus.stats)
    t = time.perf_counter()
    with pytest.raises(CommTimeout, match="servo 2"):
        bus.read(2, Register.PRESENT_POSITION)
    elapsed = time.perf_counter() - t
    assert bus.stats["transactions"] - before["transactions"] == 1 + bus.retries
    # Each try waited out its timeout, and the call gave up (no hang): bounds
    # that load can only widen toward, never cross from below.
    assert elapsed >= (1 + bus.retries) * timeout_s(bus) * 0.9
    assert elapsed < 20 * (1 + bus.retries) * timeout_s(bus)
    with pytest.raises(CommTimeout, match="servo 2"):
        bus.sync_read_state(IDS)
    emu.faults.silent_ids = frozenset()
    assert bus.read(2, Register.MODEL_NUMBER) == 1020


def test_a_lost_reply_is_retried(emu: DynamixelEmulator, bus: DynamixelBus) -> None:
    bus.ping(1)
    retries = bus.stats["retries"]
    emu.faults.drop_replies = 1
    assert bus.read(1, Register.MODEL_NUMBER) == 1120
    assert bus.stats["retries"] >= retries + 1
    emu.faults.drop_replies = 1
    assert set(bus.sync_read_state(IDS)) == set(IDS)


def test_corrupt_replies_retry_then_succeed_or_fail(
    emu: DynamixelEmulator, bus: DynamixelBus
) -> None:
    bus.ping(3)
    emu.faults.corrupt_replies = 2
    assert bus.read(3, Register.MODEL_NUMBER) == 1020  # third try is clean
    emu.faults.corrupt_replies = 100
    with pytest.raises((ProtocolError, CommTimeout)):
        bus.read(3, Register.MODEL_NUMBER)
    emu.faults.corrupt_replies = 0
    emu.faults.corrupt_replies = 1
    assert set(bus.sync_read_state(IDS)) == set(IDS)
    emu.faults.corrupt_replies = 1
    assert set(bus.sync_read_state(IDS, fast=True)) == set(IDS)


def test_noisy_line_never_yields_wrong_values(emu: DynamixelEmulator, bus: DynamixelBus) -> None:
    bus.write(2, Register.GOAL_CURRENT, 321)
    emu.faults.seed = 7
    emu.faults.corrupt_bytes = 0.01
    emu.faults.drop_bytes = 0.01
    ok = failed = 0
    for _ in range(60):
        try:
            value = bus.read(2, Register.GOAL_CURRENT)
        except (ProtocolError, CommTimeout):
            failed += 1
        else:
            assert value == 321  # a value that comes back is the right one
            ok += 1
    assert ok > 30


def test_late_replies_raise_and_are_not_taken_for_the_next_answer(
    emu: DynamixelEmulator, bus: DynamixelBus
) -> None:
    bus.write(2, Register.GOAL_CURRENT, 111)
    bus.write(3, Register.GOAL_CURRENT, 333)
    delay = 1.5 * timeout_s(bus)  # beyond the timeout: the try fails
    assert delay < 0.25  # and within the window in which the bus expects late answers
    emu.faults.reply_delay_s = delay
    retries, bus.retries = bus.retries, 0  # one try, so its answer lands in the next calls
    with pytest.raises(CommTimeout):
        bus.read(2, Register.GOAL_CURRENT)
    emu.faults.reply_delay_s = 0.0
    bus.retries = retries
    # The late answers (111) are still on their way; none may pass for these:
    bus.write(2, Register.GOAL_CURRENT, 222)
    assert bus.read(2, Register.GOAL_CURRENT) == 222
    assert bus.read(3, Register.GOAL_CURRENT) == 333
    assert bus.read(2, Register.GOAL_CURRENT) == 222
    time.sleep(delay)  # every late answer has arrived by now
    assert bus.read(2, Register.GOAL_CURRENT) == 222


def test_hardware_error_is_named_and_reboot_recovers(
    emu: DynamixelEmulator, bus: DynamixelBus
) -> None:
    bus.set_torque(2, True)
    emu.raise_hardware_error(2, HardwareErrorBit.OVERLOAD)
    with pytest.raises(HardwareError) as info:
        bus.read(2, Register.PRESENT_POSITION)
    assert info.value.bits == ("OVERLOAD",)
    assert "reboot" in str(info.value)
    with pytest.raises(HardwareError):
        bus.sync_read_state(IDS)
    with pytest.raises(HardwareError, match="refused"):
        bus.set_torque(2, True)  # shut down until reboot
    assert bus.hardware_error(2) == ("OVERLOAD",)
    bus.reboot(2)
    assert bus.hardware_error(2) == ()
    assert bus.read(2, Register.TORQUE_ENABLE) == 0
    bus.set_torque(2, True)
    assert set(bus.sync_read_state(IDS)) == set(IDS)


def test_several_hardware_bits_and_a_persistent_cause(
    emu: DynamixelEmulator, bus: DynamixelBus
) -> None:
    bits = HardwareErrorBit.OVERHEATING | HardwareErrorBit.INPUT_VOLTAGE
    emu.raise_hardware_error(1, bits, persistent=True)
    with pytest.raises(HardwareError) as info:
        bus.ping(1)
    assert set(info.value.bits) == {"OVERHEATING", "INPUT_VOLTAGE"}
    with pytest.raises(HardwareError, match="after a reboot"):
        bus.reboot(1)


def test_unplug_raises_device_not_connected_and_replug_recovers(
    emu: DynamixelEmulator, bus: DynamixelBus
) -> None:
    bus.ping(1)
    emu.disconnect()
    with pytest.raises(DeviceNotConnected, match="reconnect"):
        bus.read(1, Register.PRESENT_POSITION)
    assert not bus.is_connected
    with pytest.raises(DeviceNotConnected):
        bus.read(1, Register.PRESENT_POSITION)
    with pytest.raises(DeviceNotConnected, match="cannot open"):
        bus.reconnect()
    emu.reconnect()
    bus.reconnect()
    assert bus.ping(1) == 1120
    # unplugged for a moment, back on its own
    emu.disconnect(for_s=0.1)
    with pytest.raises(DeviceNotConnected):
        bus.sync_read_state(IDS)
    wait_until(lambda: emu.port.connected)
    bus.reconnect()
    assert set(bus.sync_read_state(IDS)) == set(IDS)


def test_never_connected_and_closed_bus() -> None:
    bus = DynamixelBus()
    with pytest.raises(DeviceNotConnected, match="connect"):
        bus.read(1, Register.PRESENT_POSITION)
    with pytest.raises(DeviceNotConnected):
        bus.connect("/nonexistent/ttyUSB9")


def test_fresh_data_every_call(emu: DynamixelEmulator, bus: DynamixelBus) -> None:
    bus.set_operating_mode(2, OperatingMode.EXTENDED_POSITION)
    bus.set_torque(2, True)
    bus.write(2, Register.GOAL_POSITION, 4000)
    seen = []
    for _ in range(5):
        s = bus.sync_read_state([2])[2]
        seen.append((s.timestamp, s.position))
        time.sleep(0.02)
    stamps = [t for t, _ in seen]
    assert stamps == sorted(stamps) and len(set(stamps)) == 5
    assert seen[-1][1] > seen[0][1]  # moving toward the goal, reported as it moves
    emu.faults.silent = True
    with pytest.raises(CommTimeout):
        bus.sync_read_state([2])  # no old value instead of an answer


# --- the tendon stall -------------------------------------------------------------


def test_stall_against_an_object_is_visible(emu: DynamixelEmulator, bus: DynamixelBus) -> None:
    plant = FirstOrderPlant.for_model("XM430-W350", stop_position=1.0)  # object at 1 rad
    emu.servo(2).plant = plant
    bus.set_operating_mode(2, OperatingMode.CURRENT_BASED_POSITION)
    bus.write(2, Register.GOAL_CURRENT, 200)  # 0.54 A grip
    bus.set_torque(2, True)
    bus.write(2, Register.GOAL_POSITION, 4096)  # a full turn: far past the object
    wait_until(lambda: bus.read(2, Register.MOVING) == 0)
    first = bus.sync_read_state([2])[2]
    time.sleep(0.05)
    second = bus.sync_read_state([2])[2]
    stop_pulses = round(1.0 / (2 * 3.141592653589793 / 4096))
    assert abs(second.position - stop_pulses) <= 1  # stopped at the object
    assert second.position == first.position  # not advancing
    assert second.velocity == 0
    assert second.current == 200  # saturated at the goal current
    # a heavier load than the grip current can hold pushes the tendon back
    plant.stop_position = None
    plant.load_torque = 2.0
    wait_until(lambda: bus.sync_read_state([2])[2].position < first.position - 100)


def test_overload_shutdown_after_stalling_at_full_current() -> None:
    with (
        DynamixelEmulator.gripper(overload_after_s=0.1) as emu,
        DynamixelBus(latency_ms=LATENCY_MS) as bus,
    ):
        bus.connect(emu.path)
        emu.servo(3).plant = FirstOrderPlant.for_model("XM430-W350", stop_position=0.2)
        bus.set_torque(3, True)  # position mode: current up to Current Limit
        bus.write(3, Register.GOAL_POSITION, 4000)

        def overloaded() -> bool:
            try:
                bus.read(3, Register.PRESENT_CURRENT)
            except HardwareError as e:
                return e.bits == ("OVERLOAD",)
            return False

        wait_until(overloaded, timeout=2.0)
        assert emu.servo(3).get(Register.TORQUE_ENABLE) == 0


# --- latency timer ------------------------------------------------------------------


def _fake_adapter(tmp_path: Path, value: str) -> tuple[str, Path, Path]:
    device = tmp_path / "dev" / "ttyUSB7"
    device.parent.mkdir()
    device.touch()
    timer = tmp_path / "sys" / "bus" / "usb-serial" / "devices" / "ttyUSB7" / "latency_timer"
    timer.parent.mkdir(parents=True)
    timer.write_text(value)
    return str(device), tmp_path / "sys", timer


def test_latency_timer_is_lowered_when_writable(tmp_path: Path) -> None:
    port, sysfs, timer = _fake_adapter(tmp_path, "16\n")
    assert ftdi_latency_path(port, sysfs) == timer
    assert lower_latency_timer(port, sysfs=sysfs) == 1
    assert timer.read_text().strip() == "1"


def test_latency_timer_warning_gives_the_command(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    port, sysfs, timer = _fake_adapter(tmp_path, "16\n")

    def refuse(self: Path, *a: object, **k: object) -> int:
        raise PermissionError("read-only")

    monkeypatch.setattr(Path, "write_text", refuse)
    with pytest.warns(LatencyWarning, match=f"echo 1 \\| sudo tee {timer}"):
        assert lower_latency_timer(port, sysfs=sysfs) == 16


# --- bench --------------------------------------------------------------------------


def test_bench_servo_reports_json() -> None:
    result = bench_servo(rate_hz=500.0, seconds=0.5)
    json.dumps(result)
    assert result["loops"] > 50
    assert result["achieved_rate_hz"] > 100
    assert 0 < result["loop_time_ms"]["p50"] <= result["loop_time_ms"]["p99"]
    assert 1.0 < result["missing_servo_timeout_ms"] < 50.0
    assert result["bus"]["baud"] == 1_000_000


def test_servo_status_lists_servos_and_faults(emu: DynamixelEmulator) -> None:
    from rpgrip.host.dynamixel.status import servo_status

    emu.raise_hardware_error(3, HardwareErrorBit.OVERLOAD)
    lines = servo_status(emu.path, ids=[1, 2, 3, 4], latency_ms=LATENCY_MS)
    assert "3 servo(s)" in lines[0]
    assert "id 1: XM540-W270 (1120)" in lines[1] and "hardware errors: none" in lines[1]
    assert "id 3: XM430-W350 (1020)" in lines[3] and "OVERLOAD" in lines[3]
