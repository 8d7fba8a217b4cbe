"""`DynamixelBus`: DYNAMIXEL Protocol 2.0 servos by register name, on dynamixel-sdk.

    with DynamixelBus() as bus:
        bus.connect("/dev/serial/by-id/usb-FTDI_...", 1_000_000)
        bus.set_torque([1, 2, 3], True)
        state = bus.sync_read_state([1, 2, 3])        # one sync read, 16 bytes per servo
        bus.sync_write_goal_positions({1: 2048, 2: 1900, 3: 1900})

The official dynamixel-sdk does the wire work (framing, CRC, timeouts); this layer
adds what a hand needs:

- Registers by name (`Register.GOAL_CURRENT`); size, sign and range come from the
  servo's control table (found by ping). Out-of-range values raise ValueError
  before anything is sent, including limits set in other registers (Goal Current
  vs Current Limit, Goal Position vs the position limits in position mode).
- Typed errors: `CommTimeout` (no status packet after bounded retries),
  `ProtocolError` (status packets kept arriving corrupt or malformed),
  `CommandRejected` (the status error byte says no: range, limit, access, ...),
  `HardwareError` (the alert bit was set; Hardware Error Status is read and its
  bits named; `reboot()` clears it), `DeviceNotConnected` (port closed or gone).
- Never stale data: every value returned was parsed from this call's status
  packet(s), with ID, length and error byte checked; a failure raises, it never
  answers zeros or the previous value. dynamixel-sdk's GroupSyncRead is not used
  because it drops the per-servo error byte (so a shut-down servo would go
  unnoticed); the sync read here uses the SDK's syncReadTx/rxPacket directly.
  Protocol 2.0 has no sequence numbers: after a lost or late answer, the next
  request to that servo is preceded by a ping barrier (see `_settle`), so a late
  answer is never taken for the answer to a later request.
- Latency: on FTDI adapters (U2D2, USB2Dynamixel) the kernel's latency timer
  (default 16 ms) is set to 1 ms through sysfs or the low-latency flag; if neither
  is allowed a `LatencyWarning` gives the exact command. The SDK's timeout formula
  (``LATENCY_TIMER`` is a module constant, 16 ms) is applied per port with the
  latency actually in force (1 ms on a pty), instead of changing the module
  constant for every port in the process.
"""

from __future__ import annotations

import contextlib
import os
import select
import termios
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import serial
from dynamixel_sdk import PacketHandler, PortHandler
from dynamixel_sdk.robotis_def import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
)

from rpgrip.host.dynamixel.control_table import ControlTable, Register, table_for_model
from rpgrip.host.dynamixel.protocol import (
    ALERT_BIT,
    BROADCAST_ID,
    MAX_ID,
    Instruction,
    OperatingMode,
    StatusError,
    decode_hardware_error,
)
from rpgrip.host.errors import (
    CommandRejected,
    CommTimeout,
    DeviceNotConnected,
    HardwareError,
    ProtocolError,
)

_PORT_ERRORS = (serial.SerialException, OSError, termios.error)
_LIMIT_REGISTERS = (
    Register.OPERATING_MODE,
    Register.CURRENT_LIMIT,
    Register.VELOCITY_LIMIT,
    Register.PWM_LIMIT,
    Register.MAX_POSITION_LIMIT,
    Register.MIN_POSITION_LIMIT,
)
# Realtime Tick (120) through Present Position (135): the servo's own clock comes
# with its state, so waits can count the servos' time (in a simulation, its time).
_STATE_FIRST, _STATE_LAST = Register.REALTIME_TICK, Register.PRESENT_POSITION
TICK_WRAP_MS = 32768  # Realtime Tick counts milliseconds 0..32767
_LATE_WINDOW_S = 0.25  # an answer later than this after its request is not waited for
_BARRIER_LENGTHS = tuple(range(23, 47))  # read lengths only the barrier uses


class LatencyWarning(RuntimeWarning):
    """The USB adapter's latency timer could not be lowered (slow bus)."""


@dataclass(frozen=True)
class ServoState:
    """Present current, velocity and position of one servo, from one status packet."""

    id: int
    position: int  # raw pulses (control_table.TICKS_PER_TURN a turn), multi-turn
    velocity: int  # raw, 0.229 rev/min units, signed
    current: int  # raw, 2.69 mA units (XM), signed
    timestamp: float  # time.monotonic() when the status packet was parsed
    table: ControlTable = field(repr=False, compare=False)
    tick_ms: int = 0  # Realtime Tick: the servo's clock, ms, wraps at TICK_WRAP_MS

    @property
    def current_a(self) -> float:
        return float(self.table[Register.PRESENT_CURRENT].to_si(self.current))

    @property
    def velocity_rad_s(self) -> float:
        return float(self.table[Register.PRESENT_VELOCITY].to_si(self.velocity))

    @property
    def position_rad(self) -> float:
        return float(self.table[Register.PRESENT_POSITION].to_si(self.position))


def ftdi_latency_path(port: str, sysfs: Path = Path("/sys")) -> Path | None:
    """The sysfs latency_timer file of the USB-serial adapter behind `port`, if any.

    Ptys and CDC-ACM devices have none (they have no latency timer to lower).
    """
    name = os.path.basename(os.path.realpath(port))
    candidate = sysfs / "bus" / "usb-serial" / "devices" / name / "latency_timer"
    return candidate if candidate.exists() else None


def lower_latency_timer(
    port: str, ser: Any = None, *, sysfs: Path = Path("/sys"), target_ms: int = 1
) -> int | None:
    """Set the adapter's latency timer to `target_ms`; returns the value in force.

    Tries sysfs, then pyserial's low-latency flag (the ftdi_sio driver then sets
    1 ms, no root needed); warns with the exact command when neither works.
    Returns None for ports without a latency timer (ptys, CDC-ACM).
    """
    path = ftdi_latency_path(port, sysfs)
    if path is None:
        return None
    try:
        current = int(path.read_text().strip())
    except (OSError, ValueError):
        return None
    if current <= target_ms:
        return current
    try:
        path.write_text(f"{target_ms}\n")
    except OSError:
        if ser is not None and hasattr(ser, "set_low_latency_mode"):
            with contextlib.suppress(OSError, ValueError):
                ser.set_low_latency_mode(True)
    try:
        current = int(path.read_text().strip())
    except (OSError, ValueError):
        return None
    if current > target_ms:
        warnings.warn(
            f"{port}: the USB adapter's latency timer is {current} ms, so every DYNAMIXEL "
            f"transaction waits up to {current} ms. Lower it with:\n"
            f"    echo {target_ms} | sudo tee {path}\n"
            "or for good with a udev rule, e.g. /etc/udev/rules.d/99-ftdi-latency.rules:\n"
            '    ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", '
            f'ATTR{{latency_timer}}="{target_ms}"',
            LatencyWarning,
            stacklevel=3,
        )
    return current


class _PortHandler(PortHandler):  # type: ignore[misc]
    """dynamixel-sdk's PortHandler with the latency of *this* port in its timeout.

    The SDK computes ``tx_time*bytes + 2*LATENCY_TIMER + 2`` ms from a module
    constant (16); here the constant is an attribute, set from the adapter.
    """

    latency_ms: float = 16.0
    poll_s: float = 0.0005

    def setPacketTimeout(self, packet_length: int) -> None:
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.latency_ms * 2.0 + 2.0

    def readPort(self, length: int) -> bytes:
        """As the SDK's, but when nothing has arrived, block (GIL released) up to
        `poll_s` for the next byte instead of spinning: the SDK's receive loop
        polls with timeout 0, which burns a core and, with an emulator in the same
        process, starves it of the GIL for a whole switch interval (5 ms)."""
        data = self.ser.read(length)
        if not data:
            fd = getattr(self.ser, "fd", None)
            if fd is not None:
                with contextlib.suppress(OSError, ValueError):
                    select.select([fd], [], [], self.poll_s)
        return data  # type: ignore[no-any-return]


class DynamixelBus:
    """One DYNAMIXEL Protocol 2.0 bus. Thread-safe; use as a context manager.

    `retries`: extra attempts after a timeout, a corrupt answer or a CRC error
    reported by the servo (so a call tries at most retries + 1 times).
    `latency_ms`: override the adapter latency used in timeouts (None: detect).
    """

    def __init__(
        self,
        *,
        retries: int = 2,
        latency_ms: float | None = None,
        reboot_timeout_s: float = 2.0,
        sysfs: Path = Path("/sys"),
    ) -> None:
        if retries < 0:
            raise ValueError("retries must be >= 0")
        self.retries = retries
        self._latency_override = latency_ms
        self.reboot_timeout_s = reboot_timeout_s
        self._sysfs = sysfs
        self._lock = threading.RLock()
        self._port: _PortHandler | None = None
        self._ph = PacketHandler(2.0)
        self._port_name = ""
        self._baud = 0
        self._tables: dict[int, ControlTable] = {}
        self._limits: dict[int, dict[Register, int]] = {}
        self._tainted: dict[int, float] = {}  # id -> when an answer of it went missing
        self._barrier_count = 0
        self.stats = {"transactions": 0, "retries": 0, "timeouts": 0, "corrupt": 0}

    # --- connection ---------------------------------------------------------
    def connect(self, port: str, baud: int = 1_000_000) -> None:
        """Open `port` at `baud`; DeviceNotConnected if it cannot be opened."""
        with self._lock:
            self.close()
            handler = _PortHandler(port)
            if handler.getCFlagBaud(baud) <= 0:
                raise ValueError(f"dynamixel-sdk cannot open {baud} bit/s")
            handler.baudrate = baud
            try:
                handler.openPort()
            except _PORT_ERRORS as e:
                raise DeviceNotConnected(
                    f"cannot open DYNAMIXEL port {port}: {e}. Check the USB cable and the "
                    "path (ls -l /dev/serial/by-id/), and that no other program holds it."
                ) from e
            latency = lower_latency_timer(port, handler.ser, sysfs=self._sysfs)
            if self._latency_override is not None:
                handler.latency_ms = float(self._latency_override)
            else:
                handler.latency_ms = float(latency) if latency is not None else 1.0
            self._port = handler
            self._tainted.clear()
            self._port_name = port
            self._baud = baud

    def reconnect(self) -> None:
        """Reopen the last port (after DeviceNotConnected, once it is back)."""
        if not self._port_name:
            raise DeviceNotConnected("never connected: call connect(port, baud) first")
        self.connect(self._port_name, self._baud)

    def close(self) -> None:
        with self._lock:
            port, self._port = self._port, None
            if port is not None:
                with contextlib.suppress(*_PORT_ERRORS):
                    port.closePort()

    def __enter__(self) -> DynamixelBus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def is_connected(self) -> bool:
        return self._port is not None

    @property
    def port_name(self) -> str:
        return self._port_name

    @property
    def baud(self) -> int:
        return self._baud

    @property
    def latency_ms(self) -> float:
        """The adapter latency used in this port's timeouts."""
        return self._require_port().latency_ms

    # --- discovery -----------------------------------------------------------
    def ping(self, servo_id: int, *, retries: int | None = None, check_alert: bool = True) -> int:
        """The model number of `servo_id`; CommTimeout if it does not answer,
        HardwareError if it reports a fault (unless `check_alert` is False)."""
        _check_id(servo_id)
        with self._lock:

            def learn(data: bytes) -> None:
                self._learn_model(servo_id, data[0] | data[1] << 8)

            data = self._transact(
                servo_id,
                Instruction.PING,
                b"",
                3,
                retries=retries,
                check_alert=check_alert,
                on_data=learn,
            )
            return data[0] | data[1] << 8

    def scan(self, ids: Iterable[int] | None = None) -> dict[int, int]:
        """{id: model number} of the servos present: a broadcast ping (about 0.8 s
        at 1 Mbit/s, as the SDK waits for all 253 IDs), or a ping of each of `ids`
        (two tries each, so one lost answer does not hide a servo). Servos reporting a
        hardware error are listed too."""
        with self._lock:
            found: dict[int, int] = {}
            if ids is None:
                with self._io() as port:
                    data, result = self._ph.broadcastPing(port)
                if result not in (COMM_SUCCESS, COMM_RX_TIMEOUT):
                    raise ProtocolError(f"broadcast ping: {self._ph.getTxRxResult(result)}")
                for servo_id, (model, _fw) in sorted(data.items()):
                    found[servo_id] = model
                    self._learn_model(servo_id, model)
                return found
            for servo_id in ids:
                try:
                    found[servo_id] = self.ping(
                        servo_id, retries=min(1, self.retries), check_alert=False
                    )
                except CommTimeout:
                    continue
            return found

    def table(self, servo_id: int) -> ControlTable:
        """The control table of `servo_id` (pinged once to learn its model)."""
        with self._lock:
            table = self._tables.get(servo_id)
            if table is None:
                self.ping(servo_id)
                table = self._tables[servo_id]
            return table

    def attach(self, servo_id: int, table: ControlTable) -> None:
        """Declare the model of `servo_id`; checked by a ping."""
        model = self.ping(servo_id)
        if model != table.model_number:
            self._tables.pop(servo_id, None)
            raise ProtocolError(
                f"servo {servo_id} is model {model}, not {table.model_name} "
                f"({table.model_number}); check the wiring and IDs"
            )

    def _learn_model(self, servo_id: int, model: int) -> None:
        known = self._tables.get(servo_id)
        if known is not None and known.model_number == model:
            return
        try:
            self._tables[servo_id] = table_for_model(model)
        except KeyError as e:
            raise ProtocolError(f"servo {servo_id}: {e.args[0]}") from None
        self._limits.pop(servo_id, None)

    # --- single servo ------------------------------------------------------------
    def read(self, servo_id: int, register: Register, *, check_alert: bool = True) -> int:
        """One register, as the servo reports it now.

        HardwareError if the servo's alert bit is set, unless `check_alert` is False
        (diagnostics: the value is still this answer's, never an old one)."""
        _check_id(servo_id)
        with self._lock:
            spec = self.table(servo_id)[register]
            params = bytes((spec.address & 0xFF, spec.address >> 8, spec.size, 0))
            data = self._transact(
                servo_id, Instruction.READ, params, spec.size, check_alert=check_alert
            )
            value = int(spec.decode(data))
            if register in _LIMIT_REGISTERS:
                self._limits.setdefault(servo_id, {})[register] = value
            return value

    def read_block(
        self, servo_id: int, first: Register, last: Register, *, check_alert: bool = True
    ) -> dict[Register, int]:
        """The registers first..last (inclusive) in one read (`check_alert` as `read`)."""
        _check_id(servo_id)
        with self._lock:
            table = self.table(servo_id)
            address, length = table.span(first, last)
            params = bytes((address & 0xFF, address >> 8, length & 0xFF, length >> 8))
            data = self._transact(
                servo_id, Instruction.READ, params, length, check_alert=check_alert
            )
            return _decode_block(table, address, data)

    def write(self, servo_id: int, register: Register, value: int) -> None:
        """Write one register; ValueError before sending if `value` is out of range."""
        _check_id(servo_id)
        with self._lock:
            spec = self.table(servo_id)[register]
            self._check(servo_id, register, value)
            params = bytes((spec.address & 0xFF, spec.address >> 8)) + spec.encode(value)
            self._transact(servo_id, Instruction.WRITE, params, 0)
            if register in _LIMIT_REGISTERS:
                self._limits.setdefault(servo_id, {})[register] = value

    def hardware_error(self, servo_id: int) -> tuple[str, ...]:
        """The named Hardware Error Status bits of `servo_id` (() when healthy)."""
        with self._lock:
            spec = self.table(servo_id)[Register.HARDWARE_ERROR_STATUS]
            params = bytes((spec.address & 0xFF, spec.address >> 8, spec.size, 0))
            data = self._transact(servo_id, Instruction.READ, params, spec.size, check_alert=False)
            return tuple(decode_hardware_error(spec.decode(data)))

    def reboot(self, servo_id: int, *, wait: bool = True) -> None:
        """Reboot `servo_id` (clears hardware errors; torque comes back off).

        With `wait`, returns once the servo answers again; HardwareError if the
        fault is still there after the reboot (its cause persists).
        """
        _check_id(servo_id)
        with self._lock:
            self._transact(servo_id, Instruction.REBOOT, b"", 0, check_alert=False)
            if not wait:
                return
            deadline = time.monotonic() + self.reboot_timeout_s
            while True:
                try:
                    self._transact(servo_id, Instruction.PING, b"", 3, retries=0,
                                   check_alert=False)  # fmt: skip
                    break
                except CommTimeout:
                    if time.monotonic() > deadline:
                        raise CommTimeout(
                            f"servo {servo_id} did not come back within "
                            f"{self.reboot_timeout_s} s of a reboot; check its power"
                        ) from None
            bits = self.hardware_error(servo_id)
            if bits:
                raise HardwareError(
                    f"servo {servo_id} still reports {', '.join(bits)} after a reboot: the "
                    "cause persists (supply voltage, temperature, a jammed tendon); fix it "
                    "before enabling torque",
                    bits,
                )

    # --- configuration helpers ----------------------------------------------------
    def set_torque(self, ids: int | Iterable[int], on: bool) -> None:
        for servo_id in [ids] if isinstance(ids, int) else list(ids):
            self.write(servo_id, Register.TORQUE_ENABLE, int(bool(on)))

    def set_operating_mode(self, servo_id: int, mode: OperatingMode) -> None:
        """Needs torque off (EEPROM); CommandRejected otherwise."""
        self.write(servo_id, Register.OPERATING_MODE, int(mode))

    def set_current_limit(self, servo_id: int, raw: int) -> None:
        """Current Limit in raw units (2.69 mA); needs torque off (EEPROM)."""
        self.write(servo_id, Register.CURRENT_LIMIT, raw)

    def set_return_delay(self, servo_id: int, microseconds: int = 0) -> None:
        """Return Delay Time (2 us steps; 0 for the fastest bus); needs torque off."""
        if microseconds < 0 or microseconds % 2:
            raise ValueError("return delay must be an even number of microseconds >= 0")
        self.write(servo_id, Register.RETURN_DELAY_TIME, microseconds // 2)

    # --- many servos ----------------------------------------------------------------
    def sync_read(
        self, ids: Iterable[int], first: Register, last: Register, *, fast: bool = False
    ) -> dict[int, dict[Register, int]]:
        """first..last of every servo in `ids`, in one (fast) sync read."""
        with self._lock:
            ids = list(ids)
            address, length, tables = self._common_span(ids, first, last)
            raw = self._sync_read_raw(ids, address, length, fast=fast)
            return {i: _decode_block(tables[i], address, raw[i][0]) for i in ids}

    def sync_read_state(self, ids: Iterable[int], *, fast: bool = False) -> dict[int, ServoState]:
        """Realtime Tick and Present Current, Velocity and Position of `ids` in ONE
        sync read of the contiguous block 120..135 (16 bytes per servo)."""
        with self._lock:
            ids = list(ids)
            address, length, tables = self._common_span(ids, _STATE_FIRST, _STATE_LAST)
            raw = self._sync_read_raw(ids, address, length, fast=fast)
            out: dict[int, ServoState] = {}
            for i in ids:
                data, stamp = raw[i]
                t = tables[i]

                def field_(register: Register, t: ControlTable = t, data: bytes = data) -> int:
                    spec = t[register]
                    return int(spec.decode(data[spec.address - address : spec.end - address]))

                out[i] = ServoState(
                    id=i,
                    position=field_(Register.PRESENT_POSITION),
                    velocity=field_(Register.PRESENT_VELOCITY),
                    current=field_(Register.PRESENT_CURRENT),
                    timestamp=stamp,
                    table=t,
                    tick_ms=field_(Register.REALTIME_TICK),
                )
            return out

    def sync_write(self, register: Register, values: Mapping[int, int]) -> None:
        """One sync write of `register` to several servos (no answer comes back, so
        only port failures are detected). Values are checked before sending."""
        if not values:
            return
        with self._lock:
            specs = {i: self.table(i)[register] for i in values}
            spec = next(iter(specs.values()))
            if any((s.address, s.size) != (spec.address, spec.size) for s in specs.values()):
                raise ValueError(f"{register.value} is not at the same address on all servos")
            param: list[int] = []
            for servo_id, value in values.items():
                _check_id(servo_id)
                self._check(servo_id, register, value)
                param.append(servo_id)
                param.extend(specs[servo_id].encode(value))
            with self._io() as port:
                result = self._ph.syncWriteTxOnly(port, spec.address, spec.size, param, len(param))
            if result != COMM_SUCCESS:
                raise DeviceNotConnected(f"sync write failed: {self._ph.getTxRxResult(result)}")
            for servo_id, value in values.items():
                if register in _LIMIT_REGISTERS:
                    self._limits.setdefault(servo_id, {})[register] = value

    def sync_write_goal_positions(self, positions: Mapping[int, int]) -> None:
        self.sync_write(Register.GOAL_POSITION, positions)

    def sync_write_goal_currents(self, currents: Mapping[int, int]) -> None:
        self.sync_write(Register.GOAL_CURRENT, currents)

    # --- internals ------------------------------------------------------------------
    def _require_port(self) -> _PortHandler:
        if self._port is None:
            raise DeviceNotConnected(
                "DYNAMIXEL bus not connected: call connect(port, baud) (or reconnect())"
            )
        return self._port

    @contextmanager
    def _io(self) -> Iterator[_PortHandler]:
        port = self._require_port()
        try:
            yield port
        except _PORT_ERRORS as e:
            self.close()
            raise DeviceNotConnected(
                f"DYNAMIXEL port {self._port_name} failed ({e}): the adapter was unplugged "
                "or lost power. Plug it back in and call reconnect()."
            ) from e
        finally:
            port.is_using = False

    def _check(self, servo_id: int, register: Register, value: int) -> None:
        table = self._tables[servo_id]
        spec = table[register]
        if not spec.writable:
            raise ValueError(f"{register.value} is read-only")
        if spec.range_error(value) is not None:
            lo, hi = spec.minimum, spec.maximum
            allowed = f" (one of {sorted(spec.allowed)})" if spec.allowed else ""
            raise ValueError(
                f"servo {servo_id} ({table.model_name}): {register.value} = {value} is outside "
                f"{lo}..{hi}{allowed}"
            )
        if spec.limit is None:
            return
        bounds = table.limit_range(register, lambda r: self._limit(servo_id, r))
        if bounds is not None and not bounds[0] <= value <= bounds[1]:
            raise ValueError(
                f"servo {servo_id} ({table.model_name}): {register.value} = {value} is outside "
                f"{bounds[0]}..{bounds[1]} set by its limit registers"
            )

    def _limit(self, servo_id: int, register: Register) -> int:
        cache = self._limits.setdefault(servo_id, {})
        if register not in cache:
            cache[register] = self.read(servo_id, register)
        return cache[register]

    def _common_span(
        self, ids: list[int], first: Register, last: Register
    ) -> tuple[int, int, dict[int, ControlTable]]:
        if not ids:
            raise ValueError("no servo ids given")
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate ids in {ids}")
        for i in ids:
            _check_id(i)
        tables = {i: self.table(i) for i in ids}
        spans = {t.span(first, last) for t in tables.values()}
        if len(spans) != 1:
            raise ValueError(f"{first.value}..{last.value} differs between these models")
        address, length = spans.pop()
        return address, length, tables

    def _taint(self, ids: Iterable[int]) -> None:
        """These servos may still send an answer we stopped waiting for."""
        now = time.monotonic()
        for servo_id in ids:
            self._tainted[servo_id] = now

    def _settle(self, port: _PortHandler, ids: Iterable[int]) -> None:
        """Make sure no late answer of `ids` can be taken for the next one.

        Protocol 2.0 has no sequence numbers, so an answer that arrives after its
        timeout (a busy or preempted device) looks exactly like the answer to the
        next request of the same shape. A servo answers in order, so a barrier
        request sent now is answered after anything still pending: read and discard
        until the barrier's answer arrives. The barrier reads the model number with a
        length no other request uses (and a new one each time), so its answer cannot
        be mistaken either. Only after a failure, and only for a while after it
        (later, anything late has arrived and the SDK flushes it before sending).
        """
        now = time.monotonic()
        for servo_id in list(ids):
            since = self._tainted.get(servo_id)
            if since is None:
                continue
            if now - since > _LATE_WINDOW_S or self._barrier(port, servo_id):
                del self._tainted[servo_id]
            else:
                self._tainted[servo_id] = time.monotonic()  # the barrier may be late too

    def _barrier(self, port: _PortHandler, servo_id: int) -> bool:
        self._barrier_count += 1
        length = _BARRIER_LENGTHS[self._barrier_count % len(_BARRIER_LENGTHS)]
        tx = [0, 0, 0, 0, servo_id, 7, 0, int(Instruction.READ), 0, 0, length, 0, 0, 0]
        if self._ph.txPacket(port, tx) != COMM_SUCCESS:
            return False
        port.setPacketTimeout(length + 11)
        table = self._tables.get(servo_id)
        while True:
            rx, result = self._ph.rxPacket(port, False)
            if result != COMM_SUCCESS:
                return False
            if rx[4] == servo_id and (rx[5] | rx[6] << 8) == length + 4:
                model = rx[9] | rx[10] << 8
                if table is None or model == table.model_number:
                    return True

    def _fail(self, servo_id: int, what: str, result: int) -> Exception:
        error: Exception
        if result == COMM_RX_TIMEOUT:
            self.stats["timeouts"] += 1
            error = CommTimeout(
                f"servo {servo_id} did not answer {what}: check its power, ID and baud rate "
                f"({self._baud} bit/s on {self._port_name})"
            )
        else:
            self.stats["corrupt"] += 1
            error = ProtocolError(
                f"servo {servo_id}: corrupt answer to {what} "
                f"({self._ph.getTxRxResult(result)}); check the bus wiring and termination"
            )
        return error

    def _status_error(self, servo_id: int, what: str, error: int, *, check_alert: bool) -> None:
        number = error & 0x7F
        if check_alert and error & ALERT_BIT:
            bits = self.hardware_error(servo_id)
            refused = ""
            if number:
                refused = f"; it refused {what}: {_describe(number)}"
            raise HardwareError(
                f"servo {servo_id} reports a hardware error: {', '.join(bits) or 'unknown'}"
                f"{refused}. Torque is off if this bit is in its Shutdown mask; "
                "call reboot() to clear it",
                bits,
            )
        if number:
            raise CommandRejected(f"servo {servo_id} refused {what}: {_describe(number)}")

    def _transact(
        self,
        servo_id: int,
        instruction: Instruction,
        params: bytes,
        expect: int,
        *,
        retries: int | None = None,
        check_alert: bool = True,
        on_data: Callable[[bytes], None] | None = None,
    ) -> bytes:
        """One instruction to one servo; returns the status parameters (`expect` bytes).

        `on_data` sees a well-formed answer before its alert bit is acted on (ping
        learns the model there, which reading Hardware Error Status needs)."""
        what = instruction.name
        attempts = 1 + (self.retries if retries is None else retries)
        last: Exception | None = None
        for attempt in range(attempts):
            if attempt:
                self.stats["retries"] += 1
            if self._tainted:
                with self._io() as port:
                    self._settle(port, [servo_id])
            self.stats["transactions"] += 1
            tx = [0] * (10 + len(params))
            tx[4] = servo_id
            tx[5] = (len(params) + 3) & 0xFF
            tx[6] = (len(params) + 3) >> 8
            tx[7] = int(instruction)
            tx[8 : 8 + len(params)] = params
            with self._io() as port:
                rx, result, _ = self._ph.txRxPacket(port, tx)
                if result != COMM_SUCCESS:
                    last = self._fail(servo_id, what, result)
                    self._taint([servo_id])
                    continue
            length = rx[5] | rx[6] << 8
            error = rx[8]
            data = bytes(rx[9 : 9 + length - 4])
            number = error & 0x7F
            if number == StatusError.CRC:
                last = ProtocolError(f"servo {servo_id} saw a corrupted {what} (CRC error)")
                continue
            if not number:
                if len(data) != expect:
                    self.stats["corrupt"] += 1
                    last = ProtocolError(
                        f"servo {servo_id} answered {what} with {len(data)} bytes, not {expect}"
                    )
                    self._taint([servo_id])
                    continue
                if on_data is not None:
                    on_data(data)
            self._status_error(servo_id, what, error, check_alert=check_alert)
            return data
        assert last is not None
        raise last

    def _sync_read_raw(
        self, ids: list[int], address: int, length: int, *, fast: bool
    ) -> dict[int, tuple[bytes, float]]:
        what = f"{'FAST_' if fast else ''}SYNC_READ of {length} bytes at {address}"
        last: Exception | None = None
        for attempt in range(1 + self.retries):
            self.stats["transactions"] += 1
            with self._io() as port:
                if attempt:
                    self.stats["retries"] += 1
                if self._tainted:
                    self._settle(port, ids)
                result = self._ph.syncReadTx(port, address, length, ids, len(ids), fast)
                if result != COMM_SUCCESS:
                    raise DeviceNotConnected(
                        f"sync read not sent: {self._ph.getTxRxResult(result)}"
                    )
                if fast:
                    got, failure = self._fast_rx(port, ids, length)
                else:
                    got, failure = self._sync_rx(port, ids, length)
                if failure is not None:
                    servo_id, result = failure
                    last = self._fail(servo_id, what, result)
                    self._taint(ids)
                    continue
            crc_retry = False
            for servo_id in ids:
                error = got[servo_id][0]
                if error & 0x7F == StatusError.CRC:
                    crc_retry = True
                    last = ProtocolError(f"servo {servo_id} saw a corrupted {what} (CRC error)")
            if crc_retry:
                continue
            short = [i for i in ids if not got[i][0] & 0x7F and len(got[i][1]) != length]
            if short:
                self.stats["corrupt"] += 1
                last = ProtocolError(f"servo {short[0]} answered {what} with the wrong length")
                self._taint(ids)
                continue
            for servo_id in ids:
                self._status_error(servo_id, what, got[servo_id][0], check_alert=True)
            return {i: (got[i][1], got[i][2]) for i in ids}
        assert last is not None
        raise last

    def _sync_rx(
        self, port: _PortHandler, ids: list[int], length: int
    ) -> tuple[dict[int, tuple[int, bytes, float]], tuple[int, int] | None]:
        """Status packets of a sync read, in `ids` order; (got, (id, result) | None)."""
        got: dict[int, tuple[int, bytes, float]] = {}
        for servo_id in ids:
            while True:
                rx, result = self._ph.rxPacket(port, False)
                if result != COMM_SUCCESS or rx[4] == servo_id:
                    break
            if result != COMM_SUCCESS:
                return got, (servo_id, result)
            n = (rx[5] | rx[6] << 8) - 4
            got[servo_id] = (rx[8], bytes(rx[9 : 9 + n]), time.monotonic())
        return got, None

    def _fast_rx(
        self, port: _PortHandler, ids: list[int], length: int
    ) -> tuple[dict[int, tuple[int, bytes, float]], tuple[int, int] | None]:
        """The single 0xFE status packet of a fast sync read, split per servo; every
        block's CRC (over the packet up to that block) is checked too."""
        rx, result = self._ph.rxPacket(port, True)
        if result != COMM_SUCCESS:
            return {}, (ids[0], result)
        stamp = time.monotonic()
        total = 7 + (rx[5] | rx[6] << 8)
        got: dict[int, tuple[int, bytes, float]] = {}
        k = 8
        for servo_id in ids:
            end = k + 2 + length + 2
            if rx[4] != BROADCAST_ID or end > total or rx[k + 1] != servo_id:
                return got, (servo_id, COMM_RX_CORRUPT)
            crc = rx[end - 2] | rx[end - 1] << 8
            if self._ph.updateCRC(0, rx, end - 2) != crc:
                return got, (servo_id, COMM_RX_CORRUPT)
            got[servo_id] = (rx[k], bytes(rx[k + 2 : k + 2 + length]), stamp)
            k = end
        return got, None


def _decode_block(table: ControlTable, address: int, data: bytes) -> dict[Register, int]:
    out: dict[Register, int] = {}
    for spec in table:
        if spec.address >= address and spec.end <= address + len(data):
            out[spec.register] = spec.decode(data[spec.address - address : spec.end - address])
    return out


def _describe(number: int) -> str:
    try:
        return str(StatusError(number).description)
    except ValueError:
        return f"unknown error {number}"


def _check_id(servo_id: int) -> None:
    if not 0 <= servo_id <= MAX_ID:
        raise ValueError(f"servo id {servo_id} is not 0..{MAX_ID}")


__all__ = [
    "DynamixelBus",
    "LatencyWarning",
    "ServoState",
    "ftdi_latency_path",
    "lower_latency_timer",
]
