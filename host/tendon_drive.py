"""TendonDrive: the three tendon servos as tendons, not registers.

One DYNAMIXEL per finger winds that finger's tendon on a drive pulley, in
current-based position mode: the goal position is how far to wind, the goal
current caps the pull (the grip effort). Tendon travel is metres of tendon
wound since the open position. A finger that closes on an object stops short of
its goal while the current sits at its cap: a *stall*, which is how a grasp
ends.

Safety lives here, in the command path: goals are clamped to the tendon's
travel, currents to its configured limit, and a lost bus during a motion turns
torque off (best effort) before the error reaches the caller.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rpgrip.host.dynamixel import (
    TICKS_PER_TURN,
    DynamixelBus,
    Register,
    rad_to_ticks,
    ticks_to_rad,
)
from rpgrip.host.dynamixel.bus import TICK_WRAP_MS
from rpgrip.host.dynamixel.protocol import OperatingMode
from rpgrip.host.errors import CommTimeout, DeviceNotConnected, RpgripError
from rpgrip.host.files import FileFormatError, read_json, write_json_atomic
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import DEFAULT_SPEC, SERVO_MODELS, GripperSpec

FILE_KIND = "rpgrip.tendon_drive"
FILE_VERSION = 1


POLL_S = 0.002  # s between the state reads of a wait
# Closing in step (`TendonDrive.command(in_step=True)`): every servo's Profile
# Velocity is this share of the slowest one's no-load speed (the thumb's
# XM540-W270: 30 rpm), a pace each keeps at a grip's current. Without it the
# fingers' XM430s wind about 1.8 times faster than the thumb at the same effort
# and touch first. Measured on the grasp benchmark (test, seed 0, with the
# demonstrations taught in step too) it did not help: the ceiling 41/60 (42
# without), the estimated models held fewer; so grasps do not close in step
# unless asked (`Gripper.grasp(in_step=True)`).
IN_STEP_SPEED_SHARE = 0.6
WALL_SLACK = 10.0  # a wait gives up when the servos' clock runs this much slower


class ServoClock:
    """Seconds of the servos' time since the first reading, from the first
    servo's Realtime Tick (the tick wraps every 32.768 s; reads come every few
    ms, so each step between two reads is taken modulo the wrap)."""

    def __init__(self) -> None:
        self._last: int | None = None
        self._ms = 0

    def seconds(self, state: Mapping[int, TendonState]) -> float:
        tick = state[min(state)].tick_ms
        if self._last is not None:
            self._ms += (tick - self._last) % TICK_WRAP_MS
        self._last = tick
        return self._ms / 1000.0


def wall_budget(timeout: float) -> float:
    """The wall-clock seconds after which a wait of `timeout` s of the servos' time
    gives up: the servos' clock has fallen `WALL_SLACK` times behind."""
    return WALL_SLACK * timeout + 5.0


class MotionTimeout(RpgripError):
    """A motion did not finish (reach its goal or stall) in time."""


class ServoClockStalled(MotionTimeout):
    """A wait ended because the servos' clock stood (nearly) still against the
    wall clock: a stalled simulator or a servo that stopped counting, not a
    tendon that kept moving."""


@dataclass(frozen=True)
class TendonConfig:
    """One tendon: which servo, how it is wound, how hard it may pull."""

    finger: int
    servo_id: int
    model: str
    open_position: int  # raw servo position (TICKS_PER_TURN a turn) with the finger open
    travel_rad: float  # servo angle from open to fully wound
    current_limit_a: float  # hard cap on the pull, written to Current Limit too
    pulley_radius_m: float = DEFAULT_SPEC.drive_pulley_radius
    direction: int = 1  # +1 if positive servo rotation winds the tendon

    def __post_init__(self) -> None:
        if self.finger not in (0, 1, 2):
            raise ValueError(f"finger must be 0, 1 or 2, got {self.finger}")
        if self.direction not in (1, -1):
            raise ValueError("direction must be +1 or -1")
        if not (0 < self.travel_rad < ticks_to_rad(10 * TICKS_PER_TURN)):
            raise ValueError(f"travel_rad {self.travel_rad} out of range (0, 10 turns)")
        if not (0 < self.current_limit_a <= 6.0):
            raise ValueError(f"current_limit_a {self.current_limit_a} out of range (0, 6] A")
        if not (0 < self.pulley_radius_m < 0.1):
            raise ValueError(f"pulley_radius_m {self.pulley_radius_m} out of range")


@dataclass(frozen=True)
class DriveConfig:
    """The drive of one gripper: a typed file, validated on load."""

    tendons: tuple[TendonConfig, ...]
    baud: int = 1_000_000

    def __post_init__(self) -> None:
        fingers = sorted(t.finger for t in self.tendons)
        if fingers != [0, 1, 2]:
            raise ValueError(f"need one tendon per finger 0, 1, 2; got fingers {fingers}")
        ids = [t.servo_id for t in self.tendons]
        if len(set(ids)) != len(ids):
            raise ValueError(f"servo ids must differ, got {ids}")

    @classmethod
    def default(cls, spec: GripperSpec = DEFAULT_SPEC) -> DriveConfig:
        """The gripper as built: ids 1..3, open at 2048, 1.5 turns of travel."""
        limits = {"XM540-W270": 2.0, "XM430-W350": 1.2}
        return cls(
            tuple(
                TendonConfig(
                    finger=s.finger,
                    servo_id=s.servo_id,
                    model=s.model,
                    open_position=2048,
                    travel_rad=3 * 3.14159,
                    current_limit_a=limits[s.model],
                    pulley_radius_m=spec.drive_pulley_radius,
                )
                for s in spec.servos
            )
        )

    def tendon(self, finger: int) -> TendonConfig:
        return next(t for t in self.tendons if t.finger == finger)

    def save(self, path: str | Path) -> Path:
        data: dict[str, Any] = {"kind": FILE_KIND, "version": FILE_VERSION, "baud": self.baud}
        data["tendons"] = [asdict(t) for t in self.tendons]
        return write_json_atomic(path, data)

    @classmethod
    def load(cls, path: str | Path) -> DriveConfig:
        data = read_json(path, FILE_KIND, FILE_VERSION)
        try:
            return cls(tuple(TendonConfig(**t) for t in data["tendons"]), baud=int(data["baud"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(f"{path}: invalid tendon drive config ({exc})") from exc


@dataclass(frozen=True)
class TendonState:
    """One tendon, from one sync read."""

    finger: int
    travel_m: float  # tendon wound since open
    motor_rad: float  # servo angle from open, in the winding direction
    velocity_rad_s: float
    current_a: float  # positive while pulling
    timestamp: float  # host time.monotonic() of the status packet
    tick_ms: int = 0  # the servo's Realtime Tick (ms, wraps at TICK_WRAP_MS)


class TendonDrive:
    """The three tendons over one DynamixelBus."""

    def __init__(self, bus: DynamixelBus, config: DriveConfig | None = None) -> None:
        self.bus = bus
        self.config = config or DriveConfig.default()
        self._ids = [t.servo_id for t in self.config.tendons]
        self._last_goal: dict[int, tuple[float, float]] = {}
        self._profiled = True  # unknown after power-up: the first command writes it

    def setup(self) -> None:
        """Put every servo in current-based position mode with its limits; torque on.

        EEPROM settings need torque off, so torque goes off first; a servo with a
        hardware error raises HardwareError (reboot it with `recover()`).
        """
        models = self.bus.scan(self._ids)
        for t in self.config.tendons:
            if t.servo_id not in models:
                raise CommTimeout(
                    f"servo {t.servo_id} (finger {t.finger}) does not answer: check its "
                    "cable, power and id (rpgrip status --servo-port ...)"
                )
            table = self.bus.table(t.servo_id)
            bus = self.bus
            bus.set_torque(t.servo_id, False)
            bus.set_return_delay(t.servo_id, 0)
            bus.set_operating_mode(t.servo_id, OperatingMode.CURRENT_BASED_POSITION)
            limit_raw = table[Register.CURRENT_LIMIT].from_si(t.current_limit_a)
            bus.set_current_limit(t.servo_id, limit_raw)
        self.bus.set_torque(self._ids, True)

    def recover(self, finger: int | None = None) -> None:
        """Reboot servos that report a hardware error (overload after a hard grasp),
        then set them up again."""
        for t in self.config.tendons:
            if finger is not None and t.finger != finger:
                continue
            if self.bus.hardware_error(t.servo_id):
                self.bus.reboot(t.servo_id)
        self.setup()

    def state(self) -> dict[int, TendonState]:
        """All tendons in one contiguous sync read (position, velocity, current)."""
        raw = self.bus.sync_read_state(self._ids)
        out = {}
        for t in self.config.tendons:
            s = raw[t.servo_id]
            ticks = (s.position - t.open_position) * t.direction
            motor = ticks_to_rad(ticks)
            out[t.finger] = TendonState(
                finger=t.finger,
                travel_m=motor * t.pulley_radius_m,
                motor_rad=motor,
                velocity_rad_s=s.velocity_rad_s * t.direction,
                current_a=s.current_a * t.direction,
                timestamp=s.timestamp,
                tick_ms=s.tick_ms,
            )
        return out

    def command(self, cmd: MotorCommand, *, in_step: bool = False) -> None:
        """Send travel goals and current caps, clamped to each tendon's limits.

        `in_step`: the commanded tendons wind at one pace (`in_step_speed`, the
        servos' Profile Velocity), so that the fingers and the thumb close
        together; otherwise each servo goes as fast as its current lets it."""
        currents: dict[int, int] = {}
        positions: dict[int, int] = {}
        if in_step or self._profiled:
            speed = self.in_step_speed() if in_step else 0.0
            profile = {}
            for finger in cmd.travel_m:
                t = self.config.tendon(finger)
                raw = self.bus.table(t.servo_id)[Register.PROFILE_VELOCITY].from_si(speed)
                profile[t.servo_id] = max(raw, 1) if in_step else 0  # 0: no limit
            self.bus.sync_write(Register.PROFILE_VELOCITY, profile)
            self._profiled = in_step
        for finger, travel in cmd.travel_m.items():
            t = self.config.tendon(finger)
            amps = min(max(float(cmd.current_a[finger]), 0.0), t.current_limit_a)
            motor = min(max(travel / t.pulley_radius_m, 0.0), t.travel_rad)
            table = self.bus.table(t.servo_id)
            currents[t.servo_id] = table[Register.GOAL_CURRENT].from_si(amps) * t.direction
            ticks = rad_to_ticks(motor)
            positions[t.servo_id] = t.open_position + ticks * t.direction
            self._last_goal[finger] = (motor, amps)
        self.bus.sync_write_goal_currents(currents)
        self.bus.sync_write_goal_positions(positions)

    def in_step_speed(self) -> float:
        """The motor speed (rad/s) all tendons keep when closing in step."""
        slowest = min(SERVO_MODELS[t.model].no_load_speed for t in self.config.tendons)
        return IN_STEP_SPEED_SHARE * slowest

    def wait_settled(
        self,
        timeout: float = 3.0,
        stall_speed: float = 0.05,
        settle_reads: int = 5,
        goal_tolerance: float = 0.02,
    ) -> dict[int, str]:
        """Wait until each commanded tendon reached its goal or stalled.

        Returns finger -> 'reached' | 'stalled': quiet (below `stall_speed`) for
        `settle_reads` reads in a row spanning at least as many poll periods of
        the servos' time. Polls the bus (a condition with a timeout, no bare
        sleep); on a lost bus, torque goes off before raising.

        `timeout` counts the servos' clock (Realtime Tick, read with the state):
        on hardware the wall clock's seconds, in a simulator its seconds, so a
        simulation slowed by a busy machine is waited for as it runs. A clock
        that falls behind the wall clock more than `WALL_SLACK` times (a stalled
        simulator) ends the wait too.
        """
        budget = wall_budget(timeout)
        give_up = time.monotonic() + budget
        servo_clock = ServoClock()
        quiet = dict.fromkeys(self._last_goal, 0)
        quiet_since: dict[int, float] = {}
        verdict: dict[int, str] = {}
        settle_s = settle_reads * POLL_S
        while True:
            try:
                state = self.state()
            except (CommTimeout, DeviceNotConnected):
                self._torque_off_best_effort()
                raise
            now = servo_clock.seconds(state)
            for finger, (goal, _amps) in self._last_goal.items():
                s = state[finger]
                if abs(s.velocity_rad_s) < stall_speed:
                    quiet[finger] += 1
                    quiet_since.setdefault(finger, now)
                else:
                    quiet[finger] = 0
                    quiet_since.pop(finger, None)
                if quiet[finger] >= settle_reads and now - quiet_since[finger] >= settle_s:
                    near = abs(s.motor_rad - goal) <= max(goal_tolerance, 0.02 * goal)
                    verdict[finger] = "reached" if near else "stalled"
                else:
                    verdict.pop(finger, None)
            if len(verdict) == len(self._last_goal):
                return dict(sorted(verdict.items()))
            if now > timeout:
                moving = sorted(set(self._last_goal) - set(verdict))
                raise MotionTimeout(f"tendons of fingers {moving} still moving after {timeout} s")
            if time.monotonic() > give_up:
                moving = sorted(set(self._last_goal) - set(verdict))
                raise ServoClockStalled(
                    f"tendons of fingers {moving} not settled: the servos' clock advanced "
                    f"{now:.2f} s while {budget:.0f} s passed (is the "
                    "simulator running?)"
                )
            time.sleep(POLL_S)  # pace the bus; the condition above is what ends the wait

    def torque_off(self) -> None:
        self.bus.set_torque(self._ids, False)

    def _torque_off_best_effort(self) -> None:
        with contextlib.suppress(Exception):
            self.torque_off()
