"""`rpgrip emulate`: the gripper's two devices on ptys, without physics.

The sensor board (Python emulator, or the real firmware in simavr) and the
DYNAMIXEL bus with first-order servo plants, so the host SDK and scripts run
against them exactly as against the hardware. The endpoints file
(`rpgrip.host.endpoints.Endpoints`: `sensor_port`, `servo_port`, `bus_latency_ms`)
is written once both answer; the process runs until SIGTERM.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from rpgrip.host.dynamixel.control_table import TABLES_BY_NAME, ticks_to_rad
from rpgrip.host.endpoints import Endpoints
from rpgrip.host.spec import DEFAULT_SPEC
from rpgrip.host.tendon_drive import DriveConfig
from rpgrip.sim.devices.dynamixel_emulator import (
    HOST_BUS_LATENCY_MS,
    DynamixelEmulator,
    EmulatedServo,
)
from rpgrip.sim.devices.plant import MOTORS, FirstOrderPlant
from rpgrip.sim.devices.sensor_board import HOST_SENSOR_MAX_AGE_MS


def gripper_bus(
    stops: Mapping[int, float | None] | None = None,
    drive: DriveConfig | None = None,
    *,
    tick_clock: Callable[[], float] | None = None,
) -> tuple[DynamixelEmulator, dict[int, FirstOrderPlant]]:
    """The gripper's servo bus: ids and models from the spec, each plant starting
    at the drive's open position; `stops` (servo id -> rad of winding from open)
    puts an object in that finger's way; `tick_clock`: what the servos' Realtime
    Tick counts (default: the wall clock)."""
    drive = drive or DriveConfig.default()
    plants: dict[int, FirstOrderPlant] = {}
    servos = []
    for servo in DEFAULT_SPEC.servos:
        tendon = drive.tendon(servo.finger)
        open_rad = ticks_to_rad(tendon.open_position)
        stop = (stops or {}).get(servo.servo_id)
        plants[servo.servo_id] = FirstOrderPlant(
            MOTORS[servo.model],
            position=open_rad,
            stop_position=None if stop is None else open_rad + stop,
        )
        plant = plants[servo.servo_id]
        servos.append(
            EmulatedServo(servo.servo_id, TABLES_BY_NAME[servo.model], plant, tick_clock=tick_clock)
        )
    return DynamixelEmulator(servos), plants


def curled_stops() -> dict[int, float]:
    """Servo id -> winding (rad from open) where a finger with nothing in it is
    fully curled, its joints on their stops: its tendon stalls there, as on the
    hand (and in the simulator), instead of winding on through empty air."""
    from rpgrip.sim.gripper_physics import tendon_length

    winding = tendon_length(DEFAULT_SPEC.flexion_upper) / DEFAULT_SPEC.drive_pulley_radius
    return {servo.servo_id: winding for servo in DEFAULT_SPEC.servos}


@contextlib.contextmanager
def emulated_gripper(firmware: bool = False) -> Iterator[Endpoints]:
    """Both devices on ptys for the duration of the block; the fingers empty
    (each servo stalls where its finger is fully curled)."""
    bus, _ = gripper_bus(curled_stops())
    board: Any
    if firmware:
        from rpgrip.sim.simavr_board import FirmwareBoard

        board = FirmwareBoard()
    else:
        from rpgrip.sim.devices.sensor_board import SensorBoardEmulator

        board = SensorBoardEmulator()
    with bus, board:
        board.set_voltages(list(DEFAULT_SPEC.sensor_zero_mv))  # every joint at 0
        yield Endpoints(
            sensor_port=board.port,
            servo_port=bus.path,
            bus_latency_ms=HOST_BUS_LATENCY_MS,
            sensor_max_age_ms=HOST_SENSOR_MAX_AGE_MS,
        )


def run_emulate(endpoints_path: str, firmware: bool = False) -> int:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with emulated_gripper(firmware) as ends:
        ends.save(endpoints_path)
        print(f"sensor board on {ends.sensor_port}, servos on {ends.servo_port}", flush=True)
        print(f"endpoints in {endpoints_path}; stop with SIGTERM or Ctrl-C", flush=True)
        stop.wait()
    return 0
