"""SensorBoard: the host side of the joint-sensor board (protocol/SPEC.md).

The board streams SAMPLE frames; commands are answered by ACK/NACK (or
INFO/PONG). One reader thread owns the port: it decodes every byte, hands
answers to the waiting command and keeps the newest samples. Nothing here ever
hands out a sample twice or passes an old one off as new: `read()` returns only
samples newer than the last one it returned, and `latest(max_age)` refuses old
ones.

A real Nano resets when its port opens (DTR), so `connect()` waits for HELLO; a
board that is already running (simavr, an emulator, DTR reset disabled) is
handshaken by INFO_REQUEST instead. A board reset while connected (watchdog,
brown-out) shows as a new HELLO: the SDK counts it, restores the configuration
and, if it was streaming, restarts the stream.
"""

from __future__ import annotations

import collections
import itertools
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import serial

from rpgrip.host.errors import (
    CommandRejected,
    CommTimeout,
    DeviceNotConnected,
    ProtocolError,
    VersionMismatch,
)
from rpgrip.protocol import (
    CHANNELS,
    PROTOCOL_VERSION,
    Ack,
    Config,
    Decoder,
    Frame,
    Hello,
    Info,
    InfoRequest,
    Message,
    MsgType,
    Nack,
    NackReason,
    Ping,
    Pong,
    Reset,
    Sample,
    Start,
    Status,
    Stop,
    encode,
)

log = logging.getLogger(__name__)

BAUD = 1_000_000
_T_US_WRAP = 1 << 32


def _reason_name(reason: int) -> str:
    """A NACK reason by name; a code this SDK does not know still reads clearly."""
    try:
        return NackReason(reason).name
    except ValueError:
        return f"reason {reason} (unknown to this SDK)"


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """Board configuration in physical units."""

    rate_hz: int = 100
    cutoff_hz: float = 10.0  # 0 turns the filter off
    channel_mask: int = 0xFF

    def to_message(self) -> Config:
        msg = Config(
            rate_hz=self.rate_hz,
            cutoff_dhz=round(self.cutoff_hz * 10),
            channel_mask=self.channel_mask,
        )
        msg.validate()
        return msg


@dataclass(frozen=True, slots=True)
class SensorSample:
    """One filtered reading of the 8 channels.

    `t_us` is board time (unwrapped, restarting at a board reset; `epoch` counts
    resets), `received` is host `time.monotonic()` at decode.
    """

    seq: int
    t_us: int
    counts: tuple[int, ...]
    channel_mask: int
    received: float
    epoch: int

    @property
    def age(self) -> float:
        """Seconds since the host received this sample."""
        return time.monotonic() - self.received


@dataclass(slots=True)
class LinkStats:
    """What the link has seen since connect: the figures to check a cable by."""

    frames: int = 0
    samples: int = 0
    bad_frames: int = 0
    seq_gaps: int = 0
    lost_frames: int = 0
    resets: int = 0
    board_status: Status | None = None
    unexpected: int = 0


@dataclass(slots=True)
class _Pending:
    """A command waiting for its answer."""

    seq: int
    cmd_type: int
    answer_type: MsgType
    done: threading.Event = field(default_factory=threading.Event)
    reply: Message | None = None


class SensorBoard:
    """Joint-sensor board on a serial port (hardware, simavr or emulator)."""

    def __init__(
        self,
        port: str,
        *,
        config: SensorConfig | None = None,
        baud: int = BAUD,
        hello_timeout: float = 2.5,
        command_timeout: float = 0.5,
        retries: int = 2,
        buffer: int = 4096,
    ) -> None:
        self.port = port
        self.config = config or SensorConfig()
        self._baud = baud
        self._hello_timeout = hello_timeout
        self._command_timeout = command_timeout
        self._retries = retries
        self._serial: serial.Serial | None = None
        self._reader: threading.Thread | None = None
        self._stop_reader = threading.Event()
        self._lock = threading.Lock()
        self._new_sample = threading.Condition(self._lock)
        self._samples: collections.deque[SensorSample] = collections.deque(maxlen=buffer)
        self._latest: SensorSample | None = None
        self._last_read_key: tuple[int, int] = (-1, -1)
        self._pending: dict[int, _Pending] = {}
        self._cmd_seq = itertools.count(int(time.monotonic_ns()) & 0xFFFF)
        self._decoder = Decoder()
        self._baseline = (0, 0, 0, 0)
        self._hello: Hello | None = None
        self._hello_event = threading.Event()
        self._error: Exception | None = None
        self._streaming = False
        self._restoring = False  # a board reset is being undone: the stream comes back
        self._epoch = 0
        self._t_base = 0
        self._last_t_raw: int | None = None
        self.info: Info | None = None
        self.stats = LinkStats()

    # --- connection -------------------------------------------------------
    def connect(self) -> SensorBoard:
        """Open the port, handshake, check the protocol version, configure."""
        try:
            self._serial = serial.Serial(self.port, self._baud, timeout=0.02)
        except (serial.SerialException, OSError) as exc:
            raise DeviceNotConnected(
                f"cannot open sensor board port {self.port}: {exc}. "
                "Check the cable and the path (rpgrip find-port)."
            ) from exc
        self._stop_reader.clear()
        self._error = None
        self._reader = threading.Thread(target=self._read_loop, name="sensor-board", daemon=True)
        self._reader.start()
        try:
            self._handshake()
            self.configure(self.config)
        except Exception:
            self.close()
            raise
        return self

    def _handshake(self) -> None:
        # A Nano reset by DTR sends HELLO once its bootloader gives up (~1 s);
        # a board that was already running stays silent. So: a short wait for
        # HELLO, then INFO_REQUEST until hello_timeout. Either answer will do.
        self._hello_event.wait(min(0.3, self._hello_timeout))
        deadline = time.monotonic() + self._hello_timeout
        while True:
            try:
                reply = self._command(InfoRequest(), MsgType.INFO)
                break
            except CommTimeout:
                if time.monotonic() > deadline:
                    raise CommTimeout(
                        f"no HELLO or INFO from {self.port} within {self._hello_timeout} s: "
                        "is it an rpgrip sensor board with firmware flashed (make flash)?"
                    ) from None
        assert isinstance(reply, Info)
        self.info = reply
        if self.info.protocol_version != PROTOCOL_VERSION:
            raise VersionMismatch(
                f"board on {self.port} speaks protocol {self.info.protocol_version}, "
                f"this SDK speaks {PROTOCOL_VERSION}: flash matching firmware (make flash)"
            )
        if self.info.channel_count != CHANNELS:
            raise ProtocolError(f"board reports {self.info.channel_count} channels, need 8")
        # The board may be streaming from an earlier session: stop it, so that
        # no sample from before this connect is ever delivered.
        self._command(Stop(), MsgType.ACK)
        with self._lock:
            self._samples.clear()
            self._latest = None
        # Link figures count from here: bytes left in the port from before
        # this connect (a partial frame) are not a fault of this link.
        d = self._decoder
        self._baseline = (d.frames, d.bad_frames, d.seq_gaps, d.lost_frames)
        self._sync_stats()

    def reconnect(self) -> SensorBoard:
        """Reopen the port after DeviceNotConnected (a cable pulled and plugged back),
        handshake and configure again, and restart the stream if it was running."""
        was_streaming = self._streaming
        self.close()
        self._hello = None
        self._hello_event.clear()
        self.info = None
        self._decoder = Decoder()
        self._baseline = (0, 0, 0, 0)
        self._epoch += 1
        self._t_base, self._last_t_raw = 0, None
        self.connect()
        if was_streaming:
            self.start()
        return self

    def close(self) -> None:
        """Stop streaming (best effort) and release the port."""
        if self._serial is not None and self._error is None and self._streaming:
            try:
                self.stop()
            except Exception as exc:  # closing must not fail on a dead link
                log.debug("stop on close failed: %s", exc)
        self._stop_reader.set()
        if self._reader is not None:
            self._reader.join(timeout=1.0)
            self._reader = None
        if self._serial is not None:
            self._serial.close()
            self._serial = None
        self._wake_all()

    def __enter__(self) -> SensorBoard:
        return self.connect() if self._serial is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._serial is not None and self._error is None

    @property
    def streaming(self) -> bool:
        return self._streaming

    @property
    def hello(self) -> Hello | None:
        """The last HELLO seen (after a board reset)."""
        return self._hello

    # --- commands ---------------------------------------------------------
    def configure(self, config: SensorConfig) -> None:
        """Set rate, filter cut-off and channel mask (ValueError when out of range)."""
        msg = config.to_message()
        self._command(msg, MsgType.ACK)
        self.config = config

    def start(self) -> None:
        """Begin streaming; samples from before this call are discarded."""
        with self._lock:
            self._samples.clear()
        self._command(Start(), MsgType.ACK)
        self._streaming = True

    def stop(self) -> None:
        self._command(Stop(), MsgType.ACK)
        self._streaming = False

    def ping(self, token: int | None = None) -> float:
        """Round trip time in seconds."""
        token = token if token is not None else int(time.monotonic_ns()) & 0xFFFFFFFF
        t0 = time.perf_counter()
        reply = self._command(Ping(token), MsgType.PONG)
        assert isinstance(reply, Pong)
        if reply.token != token:
            raise ProtocolError(f"PONG token {reply.token:#x} does not match {token:#x}")
        return time.perf_counter() - t0

    def request_info(self) -> Info:
        reply = self._command(InfoRequest(), MsgType.INFO)
        assert isinstance(reply, Info)
        self.info = reply
        return reply

    def reset(self, timeout: float = 3.0) -> Hello:
        """Reset the board through its watchdog and wait for its HELLO."""
        self._hello_event.clear()
        self._command(Reset(), MsgType.ACK)
        if not self._hello_event.wait(timeout):
            self._check_error()
            raise CommTimeout(f"no HELLO within {timeout} s after RESET on {self.port}")
        assert self._hello is not None
        return self._hello

    def _command(self, msg: Message, answer: MsgType) -> Message:
        """Send a command and wait for its answer, retrying on timeout."""
        last: Exception | None = None
        for _attempt in range(self._retries + 1):
            self._check_error()
            seq = next(self._cmd_seq) & 0xFFFF
            pending = _Pending(seq=seq, cmd_type=int(msg.TYPE), answer_type=answer)
            with self._lock:
                self._pending[seq] = pending
            try:
                self._write(encode(msg, seq))
                if pending.done.wait(self._command_timeout):
                    self._check_error()
                    reply = pending.reply
                    if isinstance(reply, Nack):
                        raise CommandRejected(
                            f"board refused {msg.TYPE.name}: {_reason_name(reply.reason)}"
                        )
                    assert reply is not None
                    return reply
                last = CommTimeout(
                    f"no {answer.name} for {msg.TYPE.name} within {self._command_timeout} s "
                    f"on {self.port}"
                )
            finally:
                with self._lock:
                    self._pending.pop(seq, None)
        assert last is not None
        raise last

    def _write(self, data: bytes) -> None:
        ser = self._serial
        if ser is None:
            raise DeviceNotConnected(f"sensor board on {self.port} is not connected")
        try:
            # The leading 0x00 flushes any partial frame in the board's receiver.
            ser.write(b"\x00" + data)
        except (serial.SerialException, OSError) as exc:
            error = DeviceNotConnected(f"write to {self.port} failed: {exc}")
            self._set_error(error)
            raise error from exc

    # --- samples ----------------------------------------------------------
    def read(self, timeout: float = 1.0) -> SensorSample:
        """The next sample newer than the last one returned; CommTimeout if none."""
        deadline = time.monotonic() + timeout
        with self._new_sample:
            while True:
                self._check_error()
                while self._samples:
                    sample = self._samples.popleft()
                    key = (sample.epoch, sample.t_us)
                    if key > self._last_read_key:
                        self._last_read_key = key
                        return sample
                if not (self._streaming or self._restoring):
                    raise CommandRejected("not streaming: call start() first")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CommTimeout(f"no sample within {timeout} s on {self.port}")
                self._new_sample.wait(left)

    def wait_for_stream(self, since: float, timeout: float = 5.0) -> SensorSample:
        """Wait for a sample received after `since` (host `time.monotonic()`),
        consuming none: `latest()` then has fresh data. CommTimeout if none comes."""
        deadline = time.monotonic() + timeout
        with self._new_sample:
            while True:
                self._check_error()
                sample = self._latest
                if sample is not None and sample.received >= since:
                    return sample
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CommTimeout(f"no sample within {timeout} s of starting on {self.port}")
                self._new_sample.wait(left)

    def samples(self, timeout: float = 1.0) -> Iterator[SensorSample]:
        """Iterate over fresh samples until streaming stops or the link fails."""
        while self._streaming or self._restoring:
            yield self.read(timeout)

    def latest(self, max_age: float = 0.1) -> SensorSample:
        """The newest sample, if younger than max_age seconds (else CommTimeout)."""
        self._check_error()
        sample = self._latest
        if sample is None:
            raise CommTimeout(f"no sample received yet from {self.port}")
        if sample.age > max_age:
            raise CommTimeout(
                f"newest sample from {self.port} is {sample.age * 1e3:.0f} ms old "
                f"(limit {max_age * 1e3:.0f} ms): is the board streaming?"
            )
        return sample

    def drain(self) -> list[SensorSample]:
        """All buffered samples not yet returned, oldest first."""
        with self._lock:
            out = [s for s in self._samples if (s.epoch, s.t_us) > self._last_read_key]
            self._samples.clear()
            if out:
                self._last_read_key = (out[-1].epoch, out[-1].t_us)
        return out

    # --- reader thread ----------------------------------------------------
    def _read_loop(self) -> None:
        ser = self._serial
        assert ser is not None
        while not self._stop_reader.is_set():
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                if not self._stop_reader.is_set():
                    self._set_error(
                        DeviceNotConnected(f"sensor board on {self.port} disconnected: {exc}")
                    )
                return
            if chunk:
                frames = self._decoder.feed(chunk)
                for frame in frames:
                    self._dispatch(frame)
                self._sync_stats()

    def _sync_stats(self) -> None:
        d, b, s = self._decoder, self._baseline, self.stats
        s.frames, s.bad_frames = d.frames - b[0], d.bad_frames - b[1]
        s.seq_gaps, s.lost_frames = d.seq_gaps - b[2], d.lost_frames - b[3]

    def _dispatch(self, frame: Frame) -> None:
        msg = frame.msg
        if isinstance(msg, Sample):
            self._on_sample(frame.seq, msg)
        elif isinstance(msg, Hello):
            self._on_hello(msg)
        elif isinstance(msg, Status):
            self.stats.board_status = msg
        elif isinstance(msg, Ack | Nack):
            self._answer(msg.cmd_seq, msg, MsgType(msg.cmd_type))
        elif isinstance(msg, Info | Pong):
            self._answer_by_type(msg)
        else:
            self.stats.unexpected += 1

    def _answer(self, seq: int, msg: Message, cmd_type: MsgType) -> None:
        with self._lock:
            pending = self._pending.get(seq)
        if pending is None or pending.cmd_type != cmd_type:
            self.stats.unexpected += 1  # a late answer to a command already given up
            return
        if isinstance(msg, Ack) and pending.answer_type != MsgType.ACK:
            return  # INFO/PONG carry the answer, not ACK
        pending.reply = msg
        pending.done.set()

    def _answer_by_type(self, msg: Message) -> None:
        with self._lock:
            waiting = [p for p in self._pending.values() if p.answer_type == msg.TYPE]
        if not waiting:
            self.stats.unexpected += 1
            return
        pending = waiting[0]
        pending.reply = msg
        pending.done.set()

    def _on_sample(self, seq: int, msg: Sample) -> None:
        if not self._streaming:
            return  # left over from before start()/after stop(): never deliver
        if self._last_t_raw is not None and msg.t_us < self._last_t_raw:
            self._t_base += _T_US_WRAP
        self._last_t_raw = msg.t_us
        sample = SensorSample(
            seq=seq,
            t_us=self._t_base + msg.t_us,
            counts=msg.counts,
            channel_mask=msg.channel_mask,
            received=time.monotonic(),
            epoch=self._epoch,
        )
        with self._new_sample:
            self._samples.append(sample)
            self._latest = sample
            self.stats.samples += 1
            self._new_sample.notify_all()

    def _on_hello(self, msg: Hello) -> None:
        first = self._hello is None and self.info is None
        self._hello = msg
        self._hello_event.set()
        if first:
            return
        # The board reset under us: its configuration and stream are gone.
        self.stats.resets += 1
        self._epoch += 1
        self._t_base = 0
        self._last_t_raw = None
        was_streaming = self._streaming
        self._restoring = was_streaming
        self._streaming = False
        with self._lock:
            self._latest = None
        log.warning("sensor board on %s reset (cause %#x)", self.port, msg.reset_cause)
        threading.Thread(
            target=self._restore, args=(was_streaming,), name="sensor-restore", daemon=True
        ).start()

    def _restore(self, restart: bool) -> None:
        try:
            self.configure(self.config)
            if restart:
                self.start()
        except Exception as exc:
            log.error("could not restore sensor board after reset: %s", exc)
        finally:
            with self._new_sample:
                self._restoring = False
                self._new_sample.notify_all()  # a reader waiting on the restore re-checks

    # --- errors -----------------------------------------------------------
    def _set_error(self, exc: Exception) -> None:
        if self._error is None:
            self._error = exc
        self._wake_all()

    def _wake_all(self) -> None:
        """Wake every waiter so it sees the error (or the closed port)."""
        with self._new_sample:
            for pending in self._pending.values():
                pending.done.set()
            self._new_sample.notify_all()

    def _check_error(self) -> None:
        if self._error is not None:
            raise self._error
        if self._serial is None:
            raise DeviceNotConnected(f"sensor board on {self.port} is not connected")
