"""A DYNAMIXEL Protocol 2.0 servo bus on a pty, answering byte for byte as X-series
servos do, so dynamixel-sdk and `rpgrip.host.dynamixel.DynamixelBus` run unmodified.

    with DynamixelEmulator.gripper() as emu:      # ids 1 (XM540-W270), 2, 3 (XM430-W350)
        bus = DynamixelBus(); bus.connect(emu.path, 1_000_000)

What a servo does here (ROBOTIS e-Manual, protocol 2.0 and the X-series tables):

- Instructions: ping (a broadcast ping is answered by every servo in ID order,
  each after its Return Delay Time), read, write, reg write + action, factory
  reset (0xFF / 0x01 / 0x02; a broadcast reset-all is ignored), reboot, clear
  (multi-turn), sync read, fast sync read, bulk read, fast bulk read, sync write,
  bulk write. Sync/bulk reads are answered in the order of the IDs in the request.
  A fast read is one status packet with ID 0xFE built by the servos in turn (the
  first sends the header and its block, the next ones append theirs); if a listed
  servo does not answer, the packet stops there and the host sees it truncated.
- Status error byte: result fail, instruction, CRC, data range, data length, data
  limit, access; bit 0x80 (alert) while Hardware Error Status != 0. Status Return
  Level is honoured (0: ping only, 1: ping and reads, 2: all).
- Writes are checked as a whole before any byte lands: read-only or undefined
  address -> access error; part of a register -> data length error; outside the
  register's range -> data range error; outside a limit set in another register
  (Goal Current vs Current Limit, Goal Position vs position limits in position
  mode, Goal Velocity / Goal PWM vs their limits) -> data limit error; EEPROM while
  Torque Enable is 1 -> access error.
- A hardware error whose bit is in Shutdown (63) turns the torque off; Torque
  Enable cannot be set again (result fail) until a reboot clears the error. A reboot
  answers, then the servo is deaf for `reboot_time_s` (an assumed figure: 0.1 s
  by default) and comes back with RAM defaults and Present Position folded into one
  turn. With `overload_after_s`, a servo held at Current Limit that long raises
  OVERLOAD by itself, as the real one does when it stalls at full output.
- Return Delay Time (units of 2 us) is waited before each status packet. The
  kernel does not enforce baud rates on a pty, so each servo compares the rate the
  host set on its side (termios) with its Baud Rate register and ignores packets
  at another rate (as a real servo ignores a garbled line); custom rates the pty
  cannot report are accepted. With `model_wire_time`, the time the bytes would take
  on the wire at that rate is waited too (off by default: answers come at once).

Fault switches (`DynamixelFaults`, settable at any time through `emu.faults`):
`drop_bytes` / `corrupt_bytes` (probability per reply byte), `drop_replies` /
`corrupt_replies` (the next N status packets are lost / get one bit flipped),
`reply_delay_s` (extra latency before every reply), `silent` (no servo hears or
answers: bus power lost), `silent_ids` (those servos are off the bus: they neither
execute nor answer). Beyond the switches: `disconnect(for_s=None)` /
`reconnect()` unplug the USB adapter (see `PtyPort`: the host's open port fails
with EIO, `path` vanishes and comes back at the same path), and
`raise_hardware_error(id, HardwareErrorBit.OVERLOAD)` (also OVERHEATING,
INPUT_VOLTAGE, ...) sets Hardware Error Status and what goes with it (torque off
for Shutdown bits; present temperature / input voltage out of their limits).

Time: plants are stepped to `clock()` whenever a packet is handled, so register
reads are never older than the request. The emulator answers from a reader thread;
its state is guarded by one lock, so tests may poke servos from any thread.
"""

from __future__ import annotations

import contextlib
import logging
import random
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from types import TracebackType

from rpgrip.host.dynamixel.control_table import (
    TICKS_PER_TURN,
    XM430_W350,
    XM540_W270,
    Area,
    ControlTable,
    Register,
    RegisterSpec,
)
from rpgrip.host.dynamixel.protocol import (
    ALERT_BIT,
    BAUD_RATES,
    BROADCAST_ID,
    HardwareErrorBit,
    Instruction,
    OperatingMode,
    StatusError,
    baud_register_value,
)
from rpgrip.sim.devices.dynamixel_packet import (
    CorruptPacket,
    Packet,
    PacketParser,
    encode_status,
    fast_status_prefix_and_blocks,
)
from rpgrip.sim.devices.line_noise import garble
from rpgrip.sim.devices.plant import MOTORS, FirstOrderPlant, PlantCommand, ServoPlant
from rpgrip.sim.devices.pty_port import PtyPort

_log = logging.getLogger(__name__)
# The servo-bus answer latency a host should allow these emulated servos
# (`Gripper`'s bus_latency_ms; `rpgrip emulate` and `rpgrip sim` write it to the
# endpoints file): a timeout, not a delay. The emulated bus shares the cores
# with the physics, the planner and other trials, and a loaded 2-core machine
# can leave its thread unscheduled for tens of ms (80 ms seen at load 5), which
# no real servo does.
HOST_BUS_LATENCY_MS = 50.0

_CLEAR_MULTI_TURN = bytes((0x01, 0x44, 0x58, 0x4C, 0x22))


@dataclass
class DynamixelFaults:
    """Named fault switches; change any field while the emulator runs."""

    drop_bytes: float = 0.0  # probability that a reply byte is lost
    corrupt_bytes: float = 0.0  # probability that a reply byte gets one bit flipped
    drop_replies: int = 0  # lose the next N status packets (then back to normal)
    corrupt_replies: int = 0  # flip one bit in each of the next N status packets
    reply_delay_s: float = 0.0  # extra latency before every status packet
    silent: bool = False  # nothing on the bus hears or answers (servo power lost)
    silent_ids: frozenset[int] = frozenset()  # these servos are off the bus
    seed: int | None = None  # for the byte-level random faults
    rng: random.Random = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def clear(self) -> None:
        """All switches off."""
        self.drop_bytes = self.corrupt_bytes = 0.0
        self.drop_replies = self.corrupt_replies = 0
        self.reply_delay_s = 0.0
        self.silent = False
        self.silent_ids = frozenset()


class EmulatedServo:
    """One servo: a control-table memory image, a plant and the rules of the table."""

    def __init__(
        self,
        servo_id: int,
        table: ControlTable,
        plant: ServoPlant | None = None,
        *,
        baud: int = 1_000_000,
        return_delay: int | None = None,
        overload_after_s: float | None = None,
        tick_clock: Callable[[], float] | None = None,
    ) -> None:
        """`tick_clock`: the clock Realtime Tick counts (the simulator's time, for
        a servo in a simulation); None: the emulator's own clock."""
        if not 0 <= servo_id <= 252:
            raise ValueError(f"servo id {servo_id} is not 0..252")
        self.table = table
        # (address, end, signed) per register: the hot path of every packet reads
        # and writes registers by name, so skip the spec lookup and its checks.
        self._layout = {spec.register: (spec.address, spec.end, spec.signed) for spec in table}
        self._size = table.size
        self.memory = table.defaults()
        self._put(Register.ID, servo_id)
        self._put(Register.BAUD_RATE, baud_register_value(baud))
        if return_delay is not None:
            self._put(Register.RETURN_DELAY_TIME, return_delay)
        self._eeprom_at_power_on = bytes(self.memory)
        if plant is None:
            motor = MOTORS.get(table.model_name)
            plant = FirstOrderPlant(motor) if motor else FirstOrderPlant()
        self.plant: ServoPlant = plant
        self.overload_after_s = overload_after_s
        self.booting_until = 0.0
        self.persistent_errors = 0  # hardware error bits that come back after a reboot
        self._turn_offset = 0  # pulses subtracted so Present Position is one-turn after boot
        self._registered: tuple[int, bytes] | None = None
        self._t_boot: float | None = None
        self._tick_clock = tick_clock
        self._tick_boot: float | None = None
        self._t_last: float | None = None
        self._saturated_s = 0.0
        self.reboots = 0

    # --- register access (no protocol checks) --------------------------------
    @property
    def id(self) -> int:
        return self.get(Register.ID)

    @property
    def baud(self) -> int:
        return BAUD_RATES.get(self.get(Register.BAUD_RATE), 0)

    @property
    def return_delay_s(self) -> float:
        return self.get(Register.RETURN_DELAY_TIME) * 2e-6

    def get(self, register: Register) -> int:
        try:
            address, end, signed = self._layout[register]
        except KeyError:
            self.table[register]  # raises the KeyError that names the model
            raise
        return int.from_bytes(self.memory[address:end], "little", signed=signed)

    def _put(self, register: Register, value: int) -> None:
        spec = self.table[register]
        self.memory[spec.address : spec.end] = spec.encode(value)

    def _si(self, register: Register) -> float:
        return self.table[register].to_si(self.get(register))

    # --- the motor ----------------------------------------------------------
    def _direction(self) -> int:
        return -1 if self.get(Register.DRIVE_MODE) & 1 else 1

    def command(self) -> PlantCommand:
        sign = self._direction()
        pos_spec = self.table[Register.GOAL_POSITION]
        goal_raw = self.get(Register.GOAL_POSITION) - self.get(Register.HOMING_OFFSET)
        goal_raw += self._turn_offset
        pwm_limit = max(1, self.get(Register.PWM_LIMIT))
        # Drive Mode bit 2 selects a time-based profile (the registers then hold
        # milliseconds); only the velocity-based one, the default, is modelled.
        velocity_based = not self.get(Register.DRIVE_MODE) & 4
        return PlantCommand(
            torque_enabled=bool(self.get(Register.TORQUE_ENABLE)),
            mode=OperatingMode(self.get(Register.OPERATING_MODE)),
            goal_position=sign * pos_spec.to_si(goal_raw),
            goal_velocity=sign * self._si(Register.GOAL_VELOCITY),
            goal_current=sign * self._si(Register.GOAL_CURRENT),
            current_limit=self._si(Register.CURRENT_LIMIT),
            goal_pwm=sign * self.get(Register.GOAL_PWM) / pwm_limit,
            profile_velocity=self._si(Register.PROFILE_VELOCITY) if velocity_based else 0.0,
            profile_acceleration=(
                self._si(Register.PROFILE_ACCELERATION) if velocity_based else 0.0
            ),
        )

    def refresh(self, now: float) -> None:
        """Step the plant to `now` and update the Present registers."""
        if self._t_boot is None:
            self._t_boot = now
        tick_now = now if self._tick_clock is None else self._tick_clock()
        if self._tick_boot is None:
            self._tick_boot = tick_now
        state = self.plant.step(self.command(), now)
        sign = self._direction()
        t = self.table
        raw_pos = t[Register.PRESENT_POSITION].from_si(sign * state.position)
        raw_pos += self.get(Register.HOMING_OFFSET) - self._turn_offset
        self._put_clamped(Register.PRESENT_POSITION, raw_pos)
        raw_vel = t[Register.PRESENT_VELOCITY].from_si(sign * state.velocity)
        self._put_clamped(Register.PRESENT_VELOCITY, raw_vel)
        raw_cur = t[Register.PRESENT_CURRENT].from_si(sign * state.current)
        self._put_clamped(Register.PRESENT_CURRENT, raw_cur)
        moving = abs(raw_vel) > self.get(Register.MOVING_THRESHOLD)
        self._put(Register.MOVING, int(moving))
        tick = int((tick_now - self._tick_boot) * 1000) % 32768
        self._put(Register.REALTIME_TICK, tick)
        self._put(Register.VELOCITY_TRAJECTORY, self.get(Register.GOAL_VELOCITY))
        self._put(Register.POSITION_TRAJECTORY, self.get(Register.GOAL_POSITION))
        # Overload: held at full output (Current Limit) for too long.
        limit = self.get(Register.CURRENT_LIMIT)
        if self._t_last is not None and self.overload_after_s is not None:
            if limit and abs(raw_cur) >= 0.95 * limit and self.get(Register.TORQUE_ENABLE):
                self._saturated_s += now - self._t_last
                if self._saturated_s >= self.overload_after_s:
                    self.raise_hardware_error(HardwareErrorBit.OVERLOAD)
            else:
                self._saturated_s = 0.0
        self._t_last = now

    def _put_clamped(self, register: Register, value: int) -> None:
        lo, hi = self.table[register].raw_bounds
        self._put(register, max(lo, min(hi, value)))

    # --- faults -------------------------------------------------------------
    @property
    def hardware_error(self) -> int:
        return self.get(Register.HARDWARE_ERROR_STATUS)

    def raise_hardware_error(self, bits: int, *, persistent: bool = False) -> None:
        """Set Hardware Error Status bits; a Shutdown bit turns the torque off.

        `persistent`: the condition outlives a reboot (the error comes straight back).
        """
        bits = int(bits)
        self._put(Register.HARDWARE_ERROR_STATUS, self.hardware_error | bits)
        if persistent:
            self.persistent_errors |= bits
        if bits & HardwareErrorBit.OVERHEATING:
            self._put(Register.PRESENT_TEMPERATURE, self.get(Register.TEMPERATURE_LIMIT) + 5)
        if bits & HardwareErrorBit.INPUT_VOLTAGE:
            self._put(Register.PRESENT_INPUT_VOLTAGE, self.get(Register.MIN_VOLTAGE_LIMIT) - 5)
        if bits & self.get(Register.SHUTDOWN):
            self._put(Register.TORQUE_ENABLE, 0)

    def _shut_down(self) -> bool:
        return bool(self.hardware_error & self.get(Register.SHUTDOWN))

    def error_byte(self, error: StatusError | None = None) -> int:
        value = int(error) if error is not None else 0
        return value | (ALERT_BIT if self.hardware_error else 0)

    # --- protocol operations ---------------------------------------------------
    def read(self, address: int, length: int) -> tuple[StatusError | None, bytes]:
        if address < 0 or length < 0 or address + length > self._size:
            return StatusError.ACCESS, b""
        return None, bytes(self.memory[address : address + length])

    def check_write(
        self, address: int, data: bytes
    ) -> tuple[StatusError | None, list[tuple[RegisterSpec, int]]]:
        """Validate a write as a whole: (error, [(spec, value), ...])."""
        end = address + len(data)
        if address < 0 or not data or end > self._size:
            return StatusError.ACCESS, []
        updates: list[tuple[RegisterSpec, int]] = []
        pos = address
        torque_on = bool(self.get(Register.TORQUE_ENABLE))
        while pos < end:
            spec = self.table.spec_at(pos)
            if spec is None or not spec.writable:
                return StatusError.ACCESS, []
            if spec.address != pos or spec.end > end:
                return StatusError.DATA_LENGTH, []
            if spec.area is Area.EEPROM and torque_on:
                return StatusError.ACCESS, []
            updates.append((spec, spec.decode(data[pos - address : spec.end - address])))
            pos = spec.end
        new = {spec.register: value for spec, value in updates}

        def lookup(register: Register) -> int:
            return new[register] if register in new else self.get(register)

        for spec, value in updates:
            err = self.table.check_value(spec.register, value, lookup)
            if err is not None:
                return err, []
        if new.get(Register.TORQUE_ENABLE) == 1 and self._shut_down():
            return StatusError.RESULT_FAIL, []
        return None, updates

    def write(self, address: int, data: bytes, now: float) -> StatusError | None:
        err, updates = self.check_write(address, data)
        if err is not None:
            return err
        self.refresh(now)  # the old command holds until now
        for spec, value in updates:
            self._put(spec.register, value)
        return None

    def reg_write(self, address: int, data: bytes) -> StatusError | None:
        err, _ = self.check_write(address, data)
        if err is not None:
            return err
        self._registered = (address, bytes(data))
        self._put(Register.REGISTERED_INSTRUCTION, 1)
        return None

    def action(self, now: float) -> StatusError | None:
        if self._registered is None:
            return StatusError.INSTRUCTION
        address, data = self._registered
        self._registered = None
        self._put(Register.REGISTERED_INSTRUCTION, 0)
        return self.write(address, data, now)

    def reboot(self, now: float, reboot_time_s: float) -> None:
        self.refresh(now)
        keep = bytes(self.memory)
        fresh = self.table.defaults()
        for spec in self.table:
            if spec.area is Area.EEPROM:
                fresh[spec.address : spec.end] = keep[spec.address : spec.end]
        self.memory = fresh
        self._registered = None
        self._saturated_s = 0.0
        self._fold_turns(now)
        self._t_boot = now
        self._tick_boot = now if self._tick_clock is None else self._tick_clock()
        self.booting_until = now + reboot_time_s
        self.reboots += 1
        if self.persistent_errors:
            self.raise_hardware_error(self.persistent_errors)

    def _fold_turns(self, now: float) -> None:
        """Present Position back into 0..4095, keeping the shaft where it is."""
        self.refresh(now)
        present = self.get(Register.PRESENT_POSITION)
        self._turn_offset += (present // TICKS_PER_TURN) * TICKS_PER_TURN
        self.refresh(now)
        # Hold the shaft: the goal follows the folded count.
        self._put(Register.GOAL_POSITION, self.get(Register.PRESENT_POSITION))

    def clear_multi_turn(self, now: float) -> StatusError | None:
        self.refresh(now)
        if self.get(Register.MOVING):
            return StatusError.RESULT_FAIL
        goal_delta = self.get(Register.GOAL_POSITION) - self.get(Register.PRESENT_POSITION)
        self._fold_turns(now)
        self._put(Register.GOAL_POSITION, self.get(Register.PRESENT_POSITION) + goal_delta)
        return None

    def factory_reset(self, option: int, now: float) -> StatusError | None:
        if option not in (0xFF, 0x01, 0x02):
            return StatusError.DATA_RANGE
        servo_id, baud = self.get(Register.ID), self.get(Register.BAUD_RATE)
        self.refresh(now)
        self.memory = self.table.defaults()
        if option in (0x01, 0x02):
            self._put(Register.ID, servo_id)
        if option == 0x02:
            self._put(Register.BAUD_RATE, baud)
        self._registered = None
        self._fold_turns(now)
        return None

    def hears(self, now: float, host_baud: int | None) -> bool:
        if now < self.booting_until:
            return False
        return host_baud is None or host_baud == self.baud

    def answers(self, instruction: int) -> bool:
        """Status Return Level: 0 ping only, 1 ping and reads, 2 everything."""
        level = self.get(Register.STATUS_RETURN_LEVEL)
        if instruction == Instruction.PING:
            return True
        if instruction in (Instruction.READ, Instruction.SYNC_READ, Instruction.BULK_READ,
                           Instruction.FAST_SYNC_READ, Instruction.FAST_BULK_READ):  # fmt: skip
            return level >= 1
        return level >= 2


@dataclass
class EmulatorStats:
    packets: int = 0
    crc_errors: int = 0
    ignored: int = 0  # packets no servo heard (wrong baud, silent, booting, absent id)
    replies: int = 0
    handled: int = 0  # packets dealt with to the end (answered, ignored or lost)
    # The last answer's first status packet: when it was due to start after its
    # instruction had arrived (s; Return Delay Time + reply_delay_s), as scheduled.
    last_reply_delay_s: float = 0.0


class DynamixelEmulator:
    """Any number of servos on one emulated bus behind a pty (`path`)."""

    def __init__(
        self,
        servos: Iterable[EmulatedServo | tuple[int, ControlTable]],
        *,
        faults: DynamixelFaults | None = None,
        baud: int = 1_000_000,
        clock: Callable[[], float] = time.monotonic,
        reboot_time_s: float = 0.1,
        packet_timeout_s: float = 0.02,
        model_wire_time: bool = False,
        check_baud: bool = True,
        overload_after_s: float | None = None,
    ) -> None:
        self._lock = threading.RLock()
        self._servos: dict[int, EmulatedServo] = {}
        for item in servos:
            if isinstance(item, EmulatedServo):
                servo = item
            else:
                servo_id, table = item
                servo = EmulatedServo(servo_id, table, baud=baud,
                                      overload_after_s=overload_after_s)  # fmt: skip
            self.add_servo(servo)
        self.faults = faults or DynamixelFaults()
        self.clock = clock
        self.reboot_time_s = reboot_time_s
        self.packet_timeout_s = packet_timeout_s
        self.model_wire_time = model_wire_time
        self.check_baud = check_baud
        self.stats = EmulatorStats()
        self._parser = PacketParser()
        self._last_rx = 0.0
        self._line_free = 0.0  # perf_counter() when the modelled line is next idle
        self._port: PtyPort | None = None
        self._stop = threading.Event()
        self._served = threading.Condition(threading.Lock())
        self._batches = 0  # byte batches from the host handled so far
        self._busy = False  # the reader thread is handling a batch
        self._timer: threading.Timer | None = None

    @classmethod
    def gripper(cls, **kw: object) -> DynamixelEmulator:
        """The rpgrip bus: thumb XM540-W270 id 1, fingers XM430-W350 ids 2 and 3."""
        servos = [(1, XM540_W270), (2, XM430_W350), (3, XM430_W350)]
        return cls(servos, **kw)  # type: ignore[arg-type]

    # --- life cycle -------------------------------------------------------------
    @property
    def path(self) -> str:
        if self._port is None:
            raise RuntimeError("emulator not started: call start() or use it as a context manager")
        return self._port.path

    @property
    def port(self) -> PtyPort:
        if self._port is None:
            raise RuntimeError("emulator not started")
        return self._port

    def start(self) -> str:
        if self._port is None:
            self._stop.clear()
            self._port = PtyPort(self._on_bytes, name="dynamixel")
        return self._port.path

    def close(self) -> None:
        self._stop.set()
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._port is not None:
            self._port.close()
            self._port = None

    stop = close

    def __enter__(self) -> DynamixelEmulator:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- servos -----------------------------------------------------------------
    def add_servo(self, servo: EmulatedServo) -> None:
        with self._lock:
            if servo.id in self._servos:
                raise ValueError(f"two servos with id {servo.id} on one bus")
            self._servos[servo.id] = servo

    def remove_servo(self, servo_id: int) -> EmulatedServo:
        """Take a servo off the bus (its cable unplugged)."""
        with self._lock:
            return self._servos.pop(servo_id)

    def servo(self, servo_id: int) -> EmulatedServo:
        with self._lock:
            return self._servos[servo_id]

    @property
    def servos(self) -> list[EmulatedServo]:
        with self._lock:
            return [self._servos[i] for i in sorted(self._servos)]

    def raise_hardware_error(self, servo_id: int, bits: int, *, persistent: bool = False) -> None:
        with self._lock:
            servo = self._servos[servo_id]
            servo.refresh(self.clock())
            servo.raise_hardware_error(bits, persistent=persistent)

    # --- the USB cable ----------------------------------------------------------
    def disconnect(self, for_s: float | None = None) -> None:
        """Unplug the adapter; with `for_s`, plug it back in after that many seconds."""
        self.port.disconnect()
        if for_s is not None:
            self._timer = threading.Timer(for_s, self.reconnect)
            self._timer.daemon = True
            self._timer.start()

    def reconnect(self) -> None:
        if self._port is not None and not self._port.closed:
            self._port.reconnect()

    # --- the bus ----------------------------------------------------------------
    def _on_bytes(self, data: bytes) -> None:
        self._busy = True
        try:
            now = self.clock()
            if self._parser.pending and now - self._last_rx > self.packet_timeout_s:
                self._parser.reset()  # the rest of that packet never came
            self._last_rx = now
            arrived = time.perf_counter()
            for packet in self._parser.feed(data):
                self.stats.packets += 1
                # With wire time: the instruction's last byte is in only after its wire
                # time, and not before the line is free of earlier traffic.
                start = max(arrived, self._line_free)
                self._line_free = start + self._wire_time(len(packet.raw))
                self._handle(packet, self._line_free)
                self.stats.handled += 1
        finally:
            with self._served:
                self._busy = False
                self._batches += 1
                self._served.notify_all()

    def serve_pending(self, timeout: float = 0.005) -> bool:
        """Let the bus answer first: if the host has sent bytes the emulator has not
        handled yet, block (the GIL released) until it has, for at most `timeout` s.

        For a thread that holds the GIL for long stretches in one process with the
        emulator (the simulator's physics loop calls this between steps): Python
        hands the GIL to a waiting thread only every switch interval, and the reader
        thread needs it several times per request (wake-up, read, write), so without
        this each request waits out several physics steps. Returns True if it waited.
        """
        port = self._port
        if port is None:
            return False
        with self._served:
            seen = self._batches
        if not (self._busy or port.wait_readable(0)):
            return False
        with self._served:
            self._served.wait_for(lambda: self._batches != seen and not self._busy, timeout)
        return True

    def _host_baud(self) -> int | None:
        if not self.check_baud or self._port is None:
            return None
        return self._port.host_baud()

    def _listeners(self, now: float) -> dict[int, EmulatedServo]:
        faults = self.faults
        if faults.silent:
            return {}
        baud = self._host_baud()
        return {
            i: s
            for i, s in self._servos.items()
            if i not in faults.silent_ids and s.hears(now, baud)
        }

    def _handle(self, packet: Packet | CorruptPacket, received: float) -> None:
        replies: list[tuple[EmulatedServo, bytes]] = []
        with self._lock:
            now = self.clock()
            servos = self._listeners(now)
            if isinstance(packet, CorruptPacket):
                self.stats.crc_errors += 1
                servo = servos.get(packet.id)
                if servo is not None and servo.answers(packet.instruction):
                    replies.append(
                        (servo, encode_status(servo.id, servo.error_byte(StatusError.CRC)))
                    )
            elif packet.is_status:
                return  # another device's answer; servos ignore it
            elif packet.id != BROADCAST_ID and packet.id not in servos:
                self.stats.ignored += 1
                return
            else:
                replies = self._execute(packet, servos, now)
                self._rekey()
        self._send_all(replies, received)

    def _rekey(self) -> None:
        """Follow ID changes (a write to ID, a factory reset)."""
        if all(s.id == i for i, s in self._servos.items()):
            return
        rekeyed: dict[int, EmulatedServo] = {}
        for old_id, servo in sorted(self._servos.items()):
            if servo.id in rekeyed:
                _log.error("two servos now have id %d; the one that was %d is dropped",
                           servo.id, old_id)  # fmt: skip
                continue
            rekeyed[servo.id] = servo
        self._servos = rekeyed

    def _execute(
        self, packet: Packet, servos: dict[int, EmulatedServo], now: float
    ) -> list[tuple[EmulatedServo, bytes]]:
        inst, params, pid = packet.instruction, packet.params, packet.id
        broadcast = pid == BROADCAST_ID
        targets = sorted(servos.values(), key=lambda s: s.id) if broadcast else [servos[pid]]
        out: list[tuple[EmulatedServo, bytes]] = []
        err: StatusError | None

        def status(servo: EmulatedServo, error: StatusError | None, data: bytes = b"") -> None:
            # Answered with the ID it was addressed by, even if it just changed its ID
            # (an assumption: the e-Manual does not say; dynamixel-sdk expects this).
            if servo.answers(inst):
                sid = servo.id if broadcast else pid
                out.append((servo, encode_status(sid, servo.error_byte(error), data)))

        if inst == Instruction.PING:
            for s in targets:
                s.refresh(now)
                model = s.get(Register.MODEL_NUMBER)
                fw = s.get(Register.FIRMWARE_VERSION)
                status(s, None, bytes((model & 0xFF, model >> 8, fw)))
        elif inst == Instruction.READ:
            if broadcast:
                return out
            s = targets[0]
            if len(params) != 4:
                status(s, StatusError.INSTRUCTION)
                return out
            address, length = _u16(params, 0), _u16(params, 2)
            s.refresh(now)
            err, data = s.read(address, length)
            status(s, err, data)
        elif inst in (Instruction.WRITE, Instruction.REG_WRITE):
            for s in targets:
                if len(params) < 3:
                    err = StatusError.INSTRUCTION
                elif inst == Instruction.WRITE:
                    err = s.write(_u16(params, 0), params[2:], now)
                else:
                    err = s.reg_write(_u16(params, 0), params[2:])
                if not broadcast:
                    status(s, err)
        elif inst == Instruction.ACTION:
            for s in targets:
                err = s.action(now)
                if not broadcast:
                    status(s, err)
        elif inst == Instruction.REBOOT:
            for s in targets:
                if not broadcast:
                    status(s, None)  # answered before the reboot
                s.reboot(now, self.reboot_time_s)
        elif inst == Instruction.FACTORY_RESET:
            option = params[0] if len(params) == 1 else -1
            if broadcast and option == 0xFF:
                return out  # X series fw 42+: a broadcast reset-all is not executed
            for s in targets:
                if not broadcast:
                    status(s, None if option >= 0 else StatusError.INSTRUCTION)
                if option >= 0:
                    s.factory_reset(option, now)
        elif inst == Instruction.CLEAR:
            for s in targets:
                err = s.clear_multi_turn(now) if params == _CLEAR_MULTI_TURN else (
                    StatusError.DATA_RANGE)  # fmt: skip
                if not broadcast:
                    status(s, err)
        elif inst in (Instruction.SYNC_READ, Instruction.FAST_SYNC_READ):
            if not broadcast or len(params) < 5:
                return out
            address, length = _u16(params, 0), _u16(params, 2)
            requests = [(i, address, length) for i in params[4:]]
            out = self._multi_read(requests, servos, now, fast=inst == Instruction.FAST_SYNC_READ)
        elif inst in (Instruction.BULK_READ, Instruction.FAST_BULK_READ):
            if not broadcast or len(params) % 5 or not params:
                return out
            requests = [
                (params[k], _u16(params, k + 1), _u16(params, k + 3))
                for k in range(0, len(params), 5)
            ]
            out = self._multi_read(requests, servos, now, fast=inst == Instruction.FAST_BULK_READ)
        elif inst == Instruction.SYNC_WRITE:
            if not broadcast or len(params) < 4:
                return out
            address, length = _u16(params, 0), _u16(params, 2)
            k = 4
            while length and k + 1 + length <= len(params):
                s_ = servos.get(params[k])
                if s_ is not None:
                    s_.write(address, params[k + 1 : k + 1 + length], now)
                k += 1 + length
        elif inst == Instruction.BULK_WRITE:
            if not broadcast:
                return out
            k = 0
            while k + 5 <= len(params):
                servo_id, address, length = params[k], _u16(params, k + 1), _u16(params, k + 3)
                chunk = params[k + 5 : k + 5 + length]
                s_ = servos.get(servo_id)
                if s_ is not None and len(chunk) == length:
                    s_.write(address, chunk, now)
                k += 5 + length
        else:
            if not broadcast:
                status(targets[0], StatusError.INSTRUCTION)
        return out

    def _multi_read(
        self,
        requests: list[tuple[int, int, int]],
        servos: dict[int, EmulatedServo],
        now: float,
        *,
        fast: bool,
    ) -> list[tuple[EmulatedServo, bytes]]:
        """Answers to a (fast) sync/bulk read: the listed servos, in the listed order."""
        answered: list[tuple[EmulatedServo, int, bytes]] = []
        for servo_id, address, length in requests:
            servo = servos.get(servo_id)
            if servo is None or not servo.answers(Instruction.SYNC_READ):
                if fast:
                    break  # the chain stops at the first servo that does not answer
                continue
            servo.refresh(now)
            err, data = servo.read(address, length)
            if fast and err is not None:
                data = bytes(length)
            answered.append((servo, servo.error_byte(err), data))
        if not fast:
            return [(s, encode_status(s.id, e, d)) for s, e, d in answered]
        if not answered:
            return []
        full = [(e, s.id, d) for s, e, d in answered]
        # The header announces every requested servo; if one is missing the packet
        # is cut short, which is what the host sees on a real chain.
        if len(answered) < len(requests):
            dummy = [(0, r[0], bytes(r[2])) for r in requests[len(answered) :]]
            pieces = fast_status_prefix_and_blocks(full + dummy)[: len(answered)]
        else:
            pieces = fast_status_prefix_and_blocks(full)
        return [(s, piece) for (s, _, _), piece in zip(answered, pieces, strict=True)]

    # --- the wire -----------------------------------------------------------------
    def _wire_time(self, nbytes: int) -> float:
        """Seconds `nbytes` take on the line (10 bits each), if wire time is modelled."""
        if not self.model_wire_time:
            return 0.0
        return nbytes * 10.0 / (self._host_baud() or 1_000_000)

    def _wait_until(self, deadline: float) -> None:
        """Wait for perf_counter() to reach `deadline`: sleep the bulk, spin the last
        0.2 ms (sleep overshoots by ~0.1 ms); close() cuts long waits short."""
        while not self._stop.is_set():
            left = deadline - time.perf_counter()
            if left <= 0:
                return
            if left > 0.002:
                self._stop.wait(left - 0.001)
            elif left > 0.0003:
                time.sleep(left - 0.0002)

    def _send_all(self, replies: list[tuple[EmulatedServo, bytes]], received: float) -> None:
        """One timeline: each status packet starts its servo's Return Delay Time after
        the line went quiet (the instruction, or the previous servo's packet).

        Packets already due go out in one write: the bytes on the line are the same,
        and each write to the pty is a system call that hands the GIL to whichever
        thread wants it (in the simulator, the physics loop, for its whole step)."""
        line_free = received
        due = bytearray()
        for k, (servo, data) in enumerate(replies):
            start = line_free + servo.return_delay_s + self.faults.reply_delay_s
            if k == 0:
                self.stats.last_reply_delay_s = start - received
            line_free = start + self._wire_time(len(data))
            if line_free > time.perf_counter():
                self._write(due)
                due = bytearray()
                self._wait_until(line_free)
            if self._stop.is_set():
                return
            due += self._faulted(data)
        self._write(due)
        self._line_free = max(self._line_free, line_free)

    def _faulted(self, data: bytes) -> bytes:
        """One status packet as the fault switches let it reach the host."""
        faults = self.faults
        if faults.silent or self._port is None:
            return b""
        if faults.drop_replies > 0:
            faults.drop_replies -= 1
            return b""
        out = bytearray(data)
        if faults.corrupt_replies > 0:
            faults.corrupt_replies -= 1
            k = faults.rng.randrange(7, len(out)) if len(out) > 7 else len(out) - 1
            out[k] ^= 1 << faults.rng.randrange(8)
        self.stats.replies += 1
        return bytes(garble(out, faults.drop_bytes, faults.corrupt_bytes, faults.rng))

    def _write(self, data: bytes | bytearray) -> None:
        if data and self._port is not None:
            with contextlib.suppress(OSError):
                self._port.write(data)


def _u16(data: bytes, offset: int) -> int:
    return data[offset] | data[offset + 1] << 8


__all__ = ["DynamixelEmulator", "DynamixelFaults", "EmulatedServo", "EmulatorStats"]
