"""Servo-bus benchmark: the gripper's control loop against the emulated bus.

`bench_servo()` starts the servo emulator in-process (ids 1 XM540-W270, 2 and 3
XM430-W350, 1 Mbit/s, Return Delay Time 0 as rpgrip configures the real servos),
then runs the loop a tendon controller runs: one sync read of Present Current,
Velocity and Position of the three servos and one sync write of their goal
positions, at `rate_hz` (0: as fast as it goes) for `seconds`. It also times the
missing-servo timeout (a ping of an ID nobody has). The result is a JSON-able dict;
`rpgrip bench servo --json OUT` writes it.

What the number means: the emulator answers at once (no wire time unless
`model_wire_time`), so the loop rate measures host + dynamixel-sdk + pty cost; on
a real 1 Mbit/s bus add about 0.9 ms of wire time per loop for three servos.
"""

from __future__ import annotations

import contextlib
import math
import platform
import statistics
import sys
import time
from typing import Any

from rpgrip.host.dynamixel.bus import DynamixelBus
from rpgrip.host.dynamixel.control_table import Register
from rpgrip.host.dynamixel.protocol import OperatingMode
from rpgrip.host.errors import RpgripError

GRIPPER_IDS = (1, 2, 3)
ABSENT_ID = 99


def _percentile(sorted_values: list[float], q: float) -> float:
    if not sorted_values:
        return math.nan
    k = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return sorted_values[k]


def _wait_until(deadline: float) -> None:
    """Sleep most of the way, then spin the last 0.2 ms (time.sleep overshoots)."""
    while True:
        left = deadline - time.perf_counter()
        if left <= 0:
            return
        if left > 0.0003:
            time.sleep(left - 0.0002)


def bench_servo(
    rate_hz: float = 1000.0,
    seconds: float = 5.0,
    *,
    fast_sync_read: bool = False,
    model_wire_time: bool = False,
    baud: int = 1_000_000,
) -> dict[str, Any]:
    """Run the servo control loop against the in-process emulator; see the module doc."""
    # Imported here: the simulator is not needed to import the host SDK.
    from rpgrip.sim.devices.dynamixel_emulator import DynamixelEmulator

    if seconds <= 0:
        raise ValueError("seconds must be > 0")
    errors: dict[str, int] = {}
    loop_times: list[float] = []
    with (
        DynamixelEmulator.gripper(baud=baud, model_wire_time=model_wire_time) as emu,
        DynamixelBus() as bus,
    ):
        bus.connect(emu.path, baud)
        for servo_id in GRIPPER_IDS:
            bus.set_torque(servo_id, False)
            bus.set_return_delay(servo_id, 0)
            bus.set_operating_mode(servo_id, OperatingMode.CURRENT_BASED_POSITION)
            bus.write(servo_id, Register.GOAL_CURRENT, 300)
            bus.set_torque(servo_id, True)

        # One ping each of IDs nobody has (a fresh ID each time: after a miss the bus
        # puts a ping barrier before the next request to that ID).
        missing: list[float] = []
        for k in range(5):
            t0 = time.perf_counter()
            with contextlib.suppress(RpgripError):
                bus.ping(ABSENT_ID + k, retries=0)
            missing.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        with contextlib.suppress(RpgripError):
            bus.ping(ABSENT_ID + 10)  # with the bus's retries (and barriers)
        missing_with_retries = (time.perf_counter() - t0) * 1e3

        period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        start = time.perf_counter()
        end = start + seconds
        next_tick = start
        loops = 0
        late = 0
        while True:
            now = time.perf_counter()
            if now >= end:
                break
            t_a = now
            try:
                state = bus.sync_read_state(GRIPPER_IDS, fast=fast_sync_read)
                phase = 2 * math.pi * 0.5 * (t_a - start)
                goals = {i: 2048 + int(400 * math.sin(phase + i)) for i in GRIPPER_IDS}
                bus.sync_write_goal_positions(goals)
                if len(state) != len(GRIPPER_IDS):
                    errors["missing_state"] = errors.get("missing_state", 0) + 1
            except RpgripError as e:
                errors[type(e).__name__] = errors.get(type(e).__name__, 0) + 1
            t_b = time.perf_counter()
            loop_times.append(t_b - t_a)
            loops += 1
            if period:
                next_tick += period
                if next_tick < t_b:
                    late += 1
                    next_tick = t_b  # no catch-up bursts after a late loop
                else:
                    _wait_until(next_tick)
        elapsed = time.perf_counter() - start
        latency_ms = bus.latency_ms
        bus_stats = dict(bus.stats)
        emu_stats = vars(emu.stats).copy()

    ordered = sorted(loop_times)
    return {
        "bench": "servo",
        "target_rate_hz": rate_hz,
        "seconds": round(elapsed, 3),
        "loops": loops,
        "achieved_rate_hz": round(loops / elapsed, 1),
        "loop_time_ms": {
            "p50": round(_percentile(ordered, 0.50) * 1e3, 4),
            "p99": round(_percentile(ordered, 0.99) * 1e3, 4),
            "max": round(ordered[-1] * 1e3, 4) if ordered else math.nan,
            "mean": round(statistics.fmean(ordered) * 1e3, 4) if ordered else math.nan,
        },
        "late_loops": late,
        "errors": errors,
        "error_count": sum(errors.values()),
        "missing_servo_timeout_ms": round(statistics.median(missing), 3),
        "missing_servo_timeout_with_retries_ms": round(missing_with_retries, 3),
        "bus": {
            "ids": list(GRIPPER_IDS),
            "baud": baud,
            "latency_ms": latency_ms,
            "return_delay_us": 0,
            "fast_sync_read": fast_sync_read,
            "retries": bus.retries,
            "stats": bus_stats,
        },
        "emulator": {"model_wire_time": model_wire_time, "stats": emu_stats},
        "host": {"python": sys.version.split()[0], "machine": platform.machine()},
    }


def main() -> None:
    import json

    print(json.dumps(bench_servo(), indent=2))


if __name__ == "__main__":
    main()
