"""`rpgrip bench sensors`: the sensor stream measured end to end.

A simulated board (the real firmware in simavr, or the Python emulator) gets
stepped voltages on its 8 pins; the host reads the stream through SensorBoard
over the pty and checks what came back: frames per second in wall time, CRC
errors, sequence gaps, timestamp spacing, and the worst difference between the
injected voltage (as ideal 10-bit counts) and the filtered reading once the
filter has settled.
"""

from __future__ import annotations

import contextlib
import platform
import time
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np

from rpgrip.host.sensor_board import SensorBoard, SensorConfig

VREF_MV = 5000.0
MAX_COUNT = 1023


def ideal_counts(millivolts: np.ndarray | list[float]) -> np.ndarray:
    """What an ideal 10-bit ADC referenced to AVcc reads for these voltages."""
    mv = np.asarray(millivolts, dtype=float)
    counts: np.ndarray = np.clip(np.rint(mv * (MAX_COUNT / VREF_MV)), 0, MAX_COUNT)
    return counts


class SimulatedBoard(Protocol):
    """What the bench needs of a simulated board: a port and pin voltages."""

    port: str

    def set_voltages(self, millivolts: list[float]) -> None: ...


@contextlib.contextmanager
def simulated_board(firmware: bool) -> Iterator[SimulatedBoard]:
    """The real firmware in simavr, or the Python emulator, on a pty."""
    board: Any
    if firmware:
        from rpgrip.sim.simavr_board import FirmwareBoard

        board = FirmwareBoard()
    else:
        from rpgrip.sim.devices.sensor_board import SensorBoardEmulator

        board = SensorBoardEmulator()
    with board:
        yield board


def bench_sensors(
    seconds: float = 10.0,
    rate_hz: int = 1000,
    firmware: bool = False,
    port: str | None = None,
    cutoff_hz: float = 20.0,
    step_s: float = 0.5,
    settle_s: float = 0.15,
    seed: int = 0,
) -> dict[str, Any]:
    """Stream for `seconds` and report the figures (a JSON-able dict)."""
    rng = np.random.default_rng(seed)
    config = SensorConfig(rate_hz=rate_hz, cutoff_hz=min(cutoff_hz, rate_hz / 2 * 0.9))
    with contextlib.ExitStack() as stack:
        sim: SimulatedBoard | None = None
        if port is None:
            sim = stack.enter_context(simulated_board(firmware))
            port = sim.port
        board = stack.enter_context(SensorBoard(port, config=config))
        levels = rng.uniform(200.0, 4800.0, size=8)
        if sim is not None:
            sim.set_voltages(levels.tolist())
        changes: list[tuple[float, np.ndarray]] = [(time.monotonic(), levels)]
        time.sleep(settle_s)  # let the first levels reach the pins before we start
        board.start()
        t_start = time.monotonic()
        next_step = t_start + step_s
        samples = []
        while True:
            now = time.monotonic()
            if now - t_start >= seconds:
                break
            if sim is not None and now >= next_step:
                levels = rng.uniform(200.0, 4800.0, size=8)
                sim.set_voltages(levels.tolist())
                changes.append((time.monotonic(), levels))
                next_step += step_s
            samples.append(board.read(timeout=1.0))
        board.stop()
        samples.extend(board.drain())
        stats = board.stats

    n = len(samples)
    received = np.array([s.received for s in samples])
    t_us = np.array([s.t_us for s in samples], dtype=np.int64)
    counts = np.array([s.counts for s in samples], dtype=float)
    elapsed = received[-1] - received[0] if n > 1 else float("nan")
    period_us = 1e6 / rate_hz
    dt = np.diff(t_us)
    result: dict[str, Any] = {
        "source": "port" if sim is None else ("firmware-simavr" if firmware else "python-emulator"),
        "rate_hz": rate_hz,
        "cutoff_hz": config.cutoff_hz,
        "seconds": seconds,
        "samples": n,
        "frames_per_s": (n - 1) / elapsed if n > 1 else 0.0,
        "crc_errors": stats.bad_frames,
        "seq_gaps": stats.seq_gaps,
        "lost_frames": stats.lost_frames,
        "board_resets": stats.resets,
        "board_overruns": stats.board_status.overruns if stats.board_status else 0,
        "timestamp_period_us": float(np.median(dt)) if n > 1 else None,
        "timestamp_off_period": int(np.count_nonzero(np.abs(dt - period_us) > 1.0)),
        "board_vs_host_clock_ppm": (
            ((t_us[-1] - t_us[0]) * 1e-6 / elapsed - 1.0) * 1e6 if n > 1 else None
        ),
        "python": platform.python_version(),
    }
    if sim is not None and n:
        change_times = np.array([c[0] for c in changes])
        # Only samples received a settle time after the latest change are judged.
        idx = np.searchsorted(change_times, received, side="right") - 1
        settled = (received - change_times[idx]) >= settle_s
        expected = np.array([ideal_counts(changes[i][1]) for i in idx])
        err = np.abs(counts - expected)[settled]
        result["settled_samples"] = int(settled.sum())
        result["worst_error_counts"] = float(err.max()) if err.size else None
        result["mean_abs_error_counts"] = float(err.mean()) if err.size else None
    worst = result.get("worst_error_counts")
    result["passed"] = bool(
        result["frames_per_s"] >= 0.99 * rate_hz
        and result["crc_errors"] == 0
        and result["seq_gaps"] == 0
        and (worst is None or worst <= 2.0)
    )
    return result
