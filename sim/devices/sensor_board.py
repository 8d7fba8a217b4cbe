"""The joint-sensor board emulated in Python, speaking protocol/ on a pty.

It behaves as protocol/SPEC.md says the firmware does (HELLO at boot with seq 0,
commands, drift-free SAMPLE ticks, IIR filter, STATUS counters), so the host
cannot tell it from the real firmware in simavr (`rpgrip.sim.simavr_board`);
both take pin voltages through `set_voltages()` or a `VoltageSource`.

Fault switches (`SensorFaults`) make the failures a host must survive: dropped
or corrupted bytes, late replies, a silent board; `reset()`, `disconnect()` and
`reconnect()` do what the reset pin and the USB cable would.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from rpgrip.host.spec import counts_from_millivolts
from rpgrip.protocol import (
    CHANNELS,
    PROTOCOL_VERSION,
    Ack,
    Config,
    Decoder,
    Frame,
    FrameError,
    Hello,
    Info,
    InfoRequest,
    Message,
    MsgType,
    Nack,
    NackReason,
    PayloadLengthError,
    Ping,
    Pong,
    Reset,
    ResetCause,
    Sample,
    Start,
    Status,
    StatusFlag,
    Stop,
    UnknownTypeError,
    encode,
)
from rpgrip.sim.devices.line_noise import garble
from rpgrip.sim.devices.pty_port import PtyPort

FIRMWARE_VERSION = (0, 1, 0)
DEFAULT_CONFIG = Config(rate_hz=100, cutoff_dhz=100, channel_mask=0xFF)
IDLE_WAIT_S = 0.01  # s, the longest the board sleeps (stop and reset requests wait this long)
HOST_CLOSED_POLL_S = 0.002  # s, its poll while the host's side of the port is closed
# How old a sample the host should accept from an emulated board (the endpoints
# file's sensor_max_age_ms; `rpgrip emulate` and `rpgrip sim` write it): a
# limit, not a delay. This board, or the firmware in simavr, shares the cores
# with the physics and other trials, and a loaded 2-core machine has held its
# stream back past the SDK's 50 ms (54 ms seen in `make demo`), which a real
# board at 100 Hz does not do.
HOST_SENSOR_MAX_AGE_MS = 200.0

# Pin voltages in millivolts at a time in seconds: the plant seam the
# pybullet simulator fills with joint angles turned into sensor voltages.
VoltageSource = Callable[[float], Sequence[float]]


@dataclass
class SensorFaults:
    """Named failure switches; change them at any time from another thread."""

    drop_bytes: float = 0.0  # probability that a sent byte is lost
    corrupt_bytes: float = 0.0  # probability that a sent byte gets one bit flipped
    reply_delay_s: float = 0.0  # extra latency before answering a command
    silent: bool = False  # sends nothing at all (a hung or unpowered board)
    rng: random.Random = field(default_factory=lambda: random.Random(0))


class _LowPass:
    """First-order IIR per SPEC.md, in the firmware's fixed point (16 fraction bits)."""

    def __init__(self, rate_hz: int, cutoff_dhz: int) -> None:
        fc = cutoff_dhz / 10.0
        self.alpha_q16 = (
            65536 if fc == 0 else round(65536 * (1.0 - math.exp(-2 * math.pi * fc / rate_hz)))
        )
        self.state: list[int] | None = None

    def __call__(self, counts: list[int]) -> list[int]:
        if self.state is None:
            self.state = [c << 16 for c in counts]
        else:
            a = self.alpha_q16
            self.state = [
                y + ((a * ((c << 16) - y)) >> 16) for y, c in zip(self.state, counts, strict=True)
            ]
        return [(y + 0x8000) >> 16 for y in self.state]


class SensorBoardEmulator:
    """An rpgrip sensor board on a pty. Use as a context manager."""

    def __init__(
        self,
        source: VoltageSource | None = None,
        board_id: int = 0x52504701,
        faults: SensorFaults | None = None,
        protocol_version: int = PROTOCOL_VERSION,
    ) -> None:
        self._source = source
        self.protocol_version = protocol_version  # another value tests version checks
        self._voltages = [0.0] * CHANNELS
        self.board_id = board_id
        self.faults = faults or SensorFaults()
        self._pty: PtyPort | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reset_request = threading.Event()
        self._lock = threading.Lock()
        self.boots = 0

    # --- life cycle -------------------------------------------------------
    @property
    def port(self) -> str:
        if self._pty is None:
            raise RuntimeError("emulator not started")
        return self._pty.path

    def start(self) -> str:
        self._pty = PtyPort()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sensor-emulator", daemon=True)
        self._thread.start()
        return self._pty.path

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._pty is not None:
            self._pty.close()
            self._pty = None

    def __enter__(self) -> SensorBoardEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- the outside world ------------------------------------------------
    def set_voltages(self, millivolts: Sequence[float]) -> None:
        if len(millivolts) != CHANNELS:
            raise ValueError(f"need {CHANNELS} voltages, got {len(millivolts)}")
        with self._lock:
            self._voltages = [float(v) for v in millivolts]

    def set_channel(self, channel: int, millivolts: float) -> None:
        with self._lock:
            self._voltages[channel] = float(millivolts)

    def reset(self) -> None:
        """Reset the board as the reset pin would (a new HELLO follows)."""
        self._reset_request.set()

    def disconnect(self) -> None:
        """Unplug the USB cable: the host's open port fails, `port` vanishes."""
        if self._pty is not None:
            self._pty.disconnect()

    def reconnect(self) -> None:
        """Plug it back in: powered up again (a new boot), `port` works once reopened."""
        if self._pty is not None:
            self._pty.reconnect()
            self.reset()

    def _read_pins(self, t: float) -> list[float]:
        if self._source is not None:
            return [float(v) for v in self._source(t)]
        with self._lock:
            return list(self._voltages)

    # --- the board --------------------------------------------------------
    def _run(self) -> None:
        cause = ResetCause.POWER_ON
        while not self._stop.is_set():
            cause = self._boot(cause)

    def _boot(self, cause: ResetCause) -> ResetCause:
        """Run from reset until the next reset; returns that reset's cause."""
        self.boots += 1
        self._reset_request.clear()
        boot_time = time.monotonic()
        seq = 0
        config = DEFAULT_CONFIG
        streaming = False
        lowpass = _LowPass(config.rate_hz, config.cutoff_dhz)
        tick = 0
        tick0 = boot_time
        # Frames with a good CRC but an unknown type or wrong length are
        # commands the board NACKs (bad commands), not bad frames.
        refused: list[FrameError] = []
        decoder = Decoder(on_error=refused.append)
        overruns = bad_frames = bad_commands = 0
        flags = StatusFlag(0)
        last_status = 0.0
        reported = (0, 0, 0)
        watchdog_reset_at: float | None = None
        pty = self._pty
        assert pty is not None
        ready = host_closed = False  # the last wait ended on a readable pty; it gave nothing

        def send(msg: Message) -> None:
            nonlocal seq
            self._transmit(encode(msg, seq))
            seq = (seq + 1) & 0xFFFF

        v = FIRMWARE_VERSION
        send(Hello(self.protocol_version, v[0], v[1], v[2], self.board_id, CHANNELS, cause))
        if cause & ResetCause.WATCHDOG:
            flags |= StatusFlag.WATCHDOG_RESET
            send(Status(flags, 0, 0, 0))
            flags = StatusFlag(0)

        while not self._stop.is_set():
            if self._reset_request.is_set():
                return ResetCause.EXTERNAL
            now = time.monotonic()
            if watchdog_reset_at is not None and now >= watchdog_reset_at:
                return ResetCause.WATCHDOG
            period = 1.0 / config.rate_hz
            # Commands.
            bad_before = decoder.bad_frames
            received = pty.read_available()
            host_closed = ready and not received
            for frame in decoder.feed(received):
                reply, rejected = self._handle(frame, config, streaming, now - boot_time)
                if self.faults.reply_delay_s:
                    time.sleep(self.faults.reply_delay_s)
                if isinstance(frame.msg, Config) and not rejected:
                    config = frame.msg
                    lowpass = _LowPass(config.rate_hz, config.cutoff_dhz)
                    tick, tick0 = 0, time.monotonic()
                elif isinstance(frame.msg, Start) and not streaming:
                    streaming = True
                    lowpass = _LowPass(config.rate_hz, config.cutoff_dhz)
                    tick, tick0 = 0, time.monotonic()
                elif isinstance(frame.msg, Stop):
                    streaming = False
                elif isinstance(frame.msg, Reset):
                    watchdog_reset_at = time.monotonic() + 0.016
                if rejected:
                    bad_commands += 1
                    flags |= StatusFlag.BAD_COMMAND
                if reply is not None:
                    send(reply)
            for err in refused:
                if isinstance(err, UnknownTypeError | PayloadLengthError):
                    reason = (
                        NackReason.UNKNOWN_TYPE
                        if isinstance(err, UnknownTypeError)
                        else NackReason.BAD_LENGTH
                    )
                    send(Nack(err.msg_type or 0, err.seq or 0, reason))
                    bad_commands += 1
                    bad_before += 1
                    flags |= StatusFlag.BAD_COMMAND
            refused.clear()
            if decoder.bad_frames != bad_before:
                bad_frames += decoder.bad_frames - bad_before
                flags |= StatusFlag.BAD_FRAME
            # Samples on the tick grid; ticks missed by more than one period are
            # overruns, as on the board (skipped, counted, not hidden).
            if streaming:
                due = tick0 + tick * period
                if now >= due:
                    missed = int((now - due) / period)
                    if missed:
                        overruns += missed
                        flags |= StatusFlag.OVERRUN
                        tick += missed
                    t_board = (tick0 - boot_time) + tick * period
                    mv = self._read_pins(now)
                    raw = [counts_from_millivolts(x) for x in mv]
                    filtered = lowpass(raw)
                    mask = config.channel_mask
                    counts = tuple(c if mask >> i & 1 else 0 for i, c in enumerate(filtered))
                    send(Sample(int(t_board * 1e6) & 0xFFFFFFFF, mask, counts))
                    tick += 1
            counters = (overruns, bad_frames, bad_commands)
            if counters != reported and now - last_status >= 0.1:
                send(Status(flags, *(min(c, 0xFFFF) for c in counters)))
                reported, flags, last_status = counters, StatusFlag(0), now
            # Sleep until the next sample or reset is due, or the host sends a
            # command. With the host's side closed the pty reads as ready (EIO)
            # and gives nothing: then sleep instead of selecting.
            next_due = tick0 + tick * period if streaming else now + IDLE_WAIT_S
            if watchdog_reset_at is not None:
                next_due = min(next_due, watchdog_reset_at)
            wait = max(0.0, min(next_due - time.monotonic(), IDLE_WAIT_S))
            if host_closed:
                self._stop.wait(min(wait, HOST_CLOSED_POLL_S))
                ready = False
            else:
                ready = pty.wait_readable(wait)
        return ResetCause.POWER_ON

    def _handle(
        self, frame: Frame, config: Config, streaming: bool, uptime_s: float
    ) -> tuple[Message | None, bool]:
        """Answer one command: (reply, rejected)."""
        msg, seq = frame.msg, frame.seq
        cmd = int(msg.TYPE)
        if isinstance(msg, InfoRequest):
            v = FIRMWARE_VERSION
            info = Info(
                self.protocol_version, v[0], v[1], v[2], self.board_id, CHANNELS,
                config.rate_hz, config.cutoff_dhz, config.channel_mask, int(streaming),
                int(uptime_s * 1000) & 0xFFFFFFFF,
            )  # fmt: skip
            return info, False
        if isinstance(msg, Ping):
            return Pong(msg.token), False
        if isinstance(msg, Config):
            try:
                msg.validate()
            except ValueError:
                return Nack(cmd, seq, NackReason.OUT_OF_RANGE), True
            return Ack(cmd, seq), False
        if isinstance(msg, Start | Stop | Reset):
            return Ack(cmd, seq), False
        # A board-to-host message sent to the board is a bad command.
        return Nack(cmd, seq, NackReason.NOT_ALLOWED), True

    def _transmit(self, data: bytes) -> None:
        faults = self.faults
        if faults.silent or self._pty is None:
            return
        self._pty.write(garble(data, faults.drop_bytes, faults.corrupt_bytes, faults.rng))


__all__ = ["MsgType", "SensorBoardEmulator", "SensorFaults", "VoltageSource"]
