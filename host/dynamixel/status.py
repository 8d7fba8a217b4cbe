"""`rpgrip status --servo-port PORT`: what the servos on a bus say about themselves."""

from __future__ import annotations

from collections.abc import Iterable

from rpgrip.host.dynamixel.bus import DynamixelBus
from rpgrip.host.dynamixel.control_table import Register
from rpgrip.host.dynamixel.protocol import OperatingMode
from rpgrip.host.errors import RpgripError


def servo_status(
    port: str,
    baud: int = 1_000_000,
    ids: Iterable[int] | None = None,
    *,
    latency_ms: float | None = None,
) -> list[str]:
    """One line per servo found (broadcast ping, or a ping of each of `ids`), for a
    person checking wiring, IDs and faults; a servo that fails to answer is named.

    `latency_ms`: the answer latency to allow (None: the adapter's own, detected);
    an emulated bus names its own in its endpoints file."""
    lines = []
    with DynamixelBus(latency_ms=latency_ms) as bus:
        bus.connect(port, baud)
        found = bus.scan(ids)
        lines.append(
            f"DYNAMIXEL bus on {port} at {baud} bit/s: {len(found)} servo(s), "
            f"adapter latency {bus.latency_ms:g} ms"
        )
        if not found:
            lines.append("  nothing answered: check power (12 V), the baud rate and the adapter")
        for servo_id, model in sorted(found.items()):
            table = bus.table(servo_id)
            try:
                faults = bus.hardware_error(servo_id)
                fw = bus.read(servo_id, Register.FIRMWARE_VERSION, check_alert=False)
                block = bus.read_block(
                    servo_id,
                    Register.PRESENT_INPUT_VOLTAGE,
                    Register.PRESENT_TEMPERATURE,
                    check_alert=False,
                )
                mode = OperatingMode(
                    bus.read(servo_id, Register.OPERATING_MODE, check_alert=False)
                ).name
                torque = (
                    "on" if bus.read(servo_id, Register.TORQUE_ENABLE, check_alert=False) else "off"
                )
                delay_us = 2 * bus.read(servo_id, Register.RETURN_DELAY_TIME, check_alert=False)
                position = bus.read(servo_id, Register.PRESENT_POSITION, check_alert=False)
            except RpgripError as e:
                lines.append(f"  id {servo_id}: {table.model_name} ({model}): {e}")
                continue
            volts = block[Register.PRESENT_INPUT_VOLTAGE] * 0.1
            lines.append(
                f"  id {servo_id}: {table.model_name} ({model}) fw {fw}, {mode}, torque {torque}, "
                f"position {position}, {volts:.1f} V, "
                f"{block[Register.PRESENT_TEMPERATURE]} degC, return delay {delay_us} us, "
                f"hardware errors: {', '.join(faults) or 'none'}"
            )
    return lines


__all__ = ["servo_status"]
