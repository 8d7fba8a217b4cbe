"""Gripper: the device a researcher scripts, composed of the sensor board and the
tendon drive.

    with Gripper(sensor_port, servo_port) as g:      # or Gripper.from_endpoints("e.json")
        g.close(effort=0.6)
        with g.holding():          # refuses if an RP joint is not locked
            arm.lift(0.10)         # commands that would unlock raise UnsafeCommand
        g.open()

`joint_state()` is the 14-D h_c of the paper: 8 sensed joints and 3 motor
positions through the sensor model (eq. 1), with the age of both readings.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rpgrip.host.dynamixel import DynamixelBus
from rpgrip.host.endpoints import Endpoints
from rpgrip.host.errors import RpgripError
from rpgrip.host.finger_kinematics import thumb_balance
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.rp_lock import RPLock, rp_locks, tendon_tension
from rpgrip.host.sensor_board import SensorBoard, SensorConfig
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import DEFAULT_SPEC, GripperSpec, rp_index
from rpgrip.host.tendon_drive import DriveConfig, TendonDrive, TendonState

log = logging.getLogger(__name__)

# A motion's wait beyond the time its servos need at no-load speed: the last
# millimetres of a first-order approach, the stall detection's quiet reads, a bus
# shared with other work.
MOTION_MARGIN_S = 3.0
# How long `connect` waits for the sensor board's first sample after starting it.
FIRST_SAMPLE_TIMEOUT_S = 5.0


class UnsafeCommand(RpgripError):
    """Refused: the command would drop an object or unlock an RP joint mid-lift."""


class RPNotLocked(UnsafeCommand):
    """An RP joint is not locked: tension the tendons before lifting."""


@dataclass(frozen=True)
class JointState:
    """h_c with where it came from and how old it is."""

    h_c: np.ndarray  # (14,) rad, order in rpgrip.host.spec
    sensor_t_us: int  # board time of the sensor sample
    sensor_received: float  # host monotonic time the sample arrived
    motor_timestamp: float  # host monotonic time of the motor read
    tendons: dict[int, TendonState]
    rp_locked: dict[int, bool]


class Gripper:
    """The RP-joint gripper over two serial ports (hardware or the simulator)."""

    def __init__(
        self,
        sensor_port: str,
        servo_port: str,
        *,
        drive: DriveConfig | None = None,
        sensor_model: SensorModel | None = None,
        spec: GripperSpec = DEFAULT_SPEC,
        sensor_config: SensorConfig | None = None,
        max_sample_age: float = 0.05,
        bus_latency_ms: float | None = None,
    ) -> None:
        """`bus_latency_ms` overrides the servo bus's answer latency used in its
        timeouts (None: detect; 1 ms on a tuned FTDI adapter or a pty). A
        simulator sharing two cores with other work answers later than real servos."""
        self.spec = spec
        self.sensors = SensorBoard(sensor_port, config=sensor_config or SensorConfig(200, 20.0))
        self.bus = DynamixelBus(latency_ms=bus_latency_ms)
        self._servo_port = servo_port
        self._drive_config = drive or DriveConfig.default(spec)
        self.drive = TendonDrive(self.bus, self._drive_config)
        if sensor_model is None:
            log.warning("no sensor model given: using the nominal one (run rpgrip calibrate)")
        self.sensor_model = sensor_model or SensorModel.nominal(spec)
        self.max_sample_age = max_sample_age
        self._locks: dict[int, RPLock] = rp_locks(spec)
        self._holding = False

    @classmethod
    def from_endpoints(cls, endpoints: str | Path | Endpoints, **kwargs: Any) -> Gripper:
        """A gripper on the ports of an endpoints file (`rpgrip sim`, `rpgrip emulate`,
        or one written for the hardware), with the servo-bus latency and the sensor
        samples' age limit the file gives; `kwargs` as for `Gripper()`
        (sensor_model=..., drive=...)."""
        ends = endpoints if isinstance(endpoints, Endpoints) else Endpoints.load(endpoints)
        if ends.sensor_max_age_ms is not None:
            kwargs.setdefault("max_sample_age", ends.sensor_max_age_ms / 1000.0)
        return cls(ends.sensor_port, ends.servo_port, bus_latency_ms=ends.bus_latency_ms, **kwargs)

    # --- connection -------------------------------------------------------
    def connect(self) -> Gripper:
        """Open both ports, set the servos up and start the sensor stream; returns
        once the first sample is in, so that the state is readable at once."""
        self.sensors.connect()
        try:
            self.bus.connect(self._servo_port, self._drive_config.baud)
            self.drive.setup()
            started = time.monotonic()
            self.sensors.start()
            self.sensors.wait_for_stream(started, FIRST_SAMPLE_TIMEOUT_S)
        except Exception:
            self.disconnect()
            raise
        return self

    def disconnect(self) -> None:
        """Torque off and release both ports (`close()` closes the fingers)."""
        with contextlib.suppress(Exception):
            if self.bus.is_connected:
                self.drive.torque_off()
        self.bus.close()
        self.sensors.close()

    def __enter__(self) -> Gripper:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # --- state ------------------------------------------------------------
    def tendons(self) -> dict[int, TendonState]:
        """Fresh tendon state; also updates the RP lock tracking."""
        state = self.drive.state()
        h_c = self._rp_angles()
        for finger, lock in self._locks.items():
            t = self._drive_config.tendon(finger)
            servo = next(s for s in self.spec.servos if s.finger == finger)
            tension = tendon_tension(state[finger].current_a, servo.torque_per_amp,
                                     t.pulley_radius_m)  # fmt: skip
            lock.update(tension, h_c.get(finger, 0.0))
        return state

    def _rp_angles(self) -> dict[int, float]:
        try:
            sample = self.sensors.latest(self.max_sample_age)
        except RpgripError:
            return {}
        g, o = self.sensor_model.gain, self.sensor_model.offset
        return {f: float(g[rp_index(f)] * sample.counts[rp_index(f)] + o[rp_index(f)])
                for f in (1, 2)}  # fmt: skip

    @property
    def rp_locked(self) -> dict[int, bool]:
        """Finger -> whether its RP joint is latched, as of the last tendon read."""
        return {f: lock.locked for f, lock in self._locks.items()}

    def joint_state(self) -> JointState:
        """h_c from a fresh sensor sample and a fresh motor read (CommTimeout if
        either is older than max_sample_age)."""
        tendons = self.tendons()
        sample = self.sensors.latest(self.max_sample_age)
        motor = np.array([tendons[f].motor_rad for f in range(3)])
        current = np.array([tendons[f].current_a for f in range(3)])
        h_c = self.sensor_model.estimate(np.array(sample.counts, dtype=float), motor, current)
        return JointState(
            h_c=h_c,
            sensor_t_us=sample.t_us,
            sensor_received=sample.received,
            motor_timestamp=min(t.timestamp for t in tendons.values()),
            tendons=tendons,
            rp_locked=self.rp_locked,
        )

    # --- motion -----------------------------------------------------------
    def motion_timeout(self, command: MotorCommand, *, in_step: bool = False) -> float:
        """How long `command` may take to settle: MOTION_MARGIN_S plus 1.5 x the
        time the slowest commanded servo needs to wind from where it is to its goal
        at its no-load speed, or in step at the drive's in-step pace (a free thumb
        winds its full travel in ~3 s, ~5 s in step)."""
        now = self.drive.state()
        worst = 0.0
        for finger, travel in command.travel_m.items():
            t = self._drive_config.tendon(finger)
            servo = next(s for s in self.spec.servos if s.finger == finger)
            turn = abs(travel - now[finger].travel_m) / t.pulley_radius_m
            speed = servo.motor.no_load_speed
            if in_step:
                speed = min(speed, self.drive.in_step_speed())
            worst = max(worst, turn / speed)
        return MOTION_MARGIN_S + 1.5 * worst

    def grasp(
        self, command: MotorCommand, timeout: float | None = None, *, in_step: bool = False
    ) -> dict[int, str]:
        """Wind the tendons as `command` says; returns finger -> 'reached' | 'stalled'.

        `in_step`: the tendons wind at one pace (`TendonDrive.command`), so that
        fingers and thumb reach the object together instead of the faster
        fingers first (off by default: on the grasp benchmark it held fewer,
        see `IN_STEP_SPEED_SHARE`). Waits until every tendon reached its goal or
        stalled; `timeout` (None: as long as the servos need, `motion_timeout`)
        raises MotionTimeout."""
        self._refuse_if_unlocking(command)
        if timeout is None:
            timeout = self.motion_timeout(command, in_step=in_step)
        self.drive.command(command, in_step=in_step)
        verdict = self.drive.wait_settled(timeout)
        self.tendons()  # refresh the lock state at the final tension
        return verdict

    def settled_verdict(self, timeout: float = 3.0) -> dict[int, str]:
        """The tendons' verdicts under the last command once they are quiet again
        (finger -> 'reached' | 'stalled'): after a lift, a finger that was stalled
        on the object and now reached its goal has lost it."""
        verdict = self.drive.wait_settled(timeout)
        self.tendons()
        return verdict

    def close(self, effort: float = 0.5, timeout: float | None = None) -> dict[int, str]:
        """Close all fingers fully at `effort` (`grip_currents`, balanced); fingers
        that meet the object stall on it."""
        tendons = self._drive_config.tendons
        cmd = MotorCommand(
            travel_m={t.finger: t.travel_rad * t.pulley_radius_m for t in tendons},
            current_a=self.grip_currents(effort),
        )
        return self.grasp(cmd, timeout)

    def grip_currents(
        self,
        effort: float,
        *,
        balanced: bool = True,
        rp_rad: tuple[float, float] | None = None,
    ) -> dict[int, float]:
        """Finger -> goal current for a grip at `effort` (0..1): each RP finger pulls
        `effort` of its tendon's current limit.

        `balanced`: the thumb pulls what makes the contact forces cancel along its
        closing line at the RP setting (`finger_kinematics.thumb_balance`: 1x a
        finger's tension at RP 0/0, 2x at 60/60), read from the sensors unless
        `rp_rad` gives it. Otherwise the thumb too pulls `effort` of its limit, and
        its XM540 then pulls 2.25x a finger's XM430 at any setting: at RP 0 it
        shoves the object into the fingers, whose servos give way."""
        if not 0.0 < effort <= 1.0:
            raise ValueError(f"effort must be in (0, 1], got {effort}")
        tendons = {t.finger: t for t in self._drive_config.tendons}
        currents = {f: effort * t.current_limit_a for f, t in tendons.items()}
        if not balanced:
            return currents
        if rp_rad is None:
            h_c = self.joint_state().h_c
            rp_rad = (float(h_c[rp_index(1)]), float(h_c[rp_index(2)]))
        servos = {s.finger: s for s in self.spec.servos}
        finger_pull = np.mean([
            tendon_tension(currents[f], servos[f].torque_per_amp, tendons[f].pulley_radius_m)
            for f in (1, 2)
        ])  # fmt: skip
        thumb_pull = thumb_balance(rp_rad, self.spec) * float(finger_pull)
        thumb = tendons[0]
        amps = thumb_pull * thumb.pulley_radius_m / servos[0].torque_per_amp
        currents[0] = min(amps, thumb.current_limit_a)
        return currents

    def open(self, timeout: float | None = None) -> dict[int, str]:
        """Unwind every tendon to the open position (this unlocks the RP joints)."""
        tendons = self._drive_config.tendons
        cmd = MotorCommand(
            travel_m={t.finger: 0.0 for t in tendons},
            current_a={t.finger: 0.3 * t.current_limit_a for t in tendons},
        )
        return self.grasp(cmd, timeout)

    release = open

    # --- lifting ----------------------------------------------------------
    @contextlib.contextmanager
    def holding(self) -> Iterator[None]:
        """While lifting: RP joints must be locked, and nothing may unlock them."""
        self.tendons()
        unlocked = [f for f, locked in self.rp_locked.items() if not locked]
        if unlocked:
            raise RPNotLocked(
                f"RP joint of finger(s) {unlocked} not locked: close with more effort "
                "before lifting"
            )
        self._holding = True
        try:
            yield
        finally:
            self._holding = False

    def _refuse_if_unlocking(self, command: MotorCommand) -> None:
        """While holding, an RP finger's tendon may neither unwind (the object
        would slip and the latch open) nor pull below the latch's release tension."""
        if not self._holding:
            return
        rp = self.spec.rp
        now = self.drive.state()
        for finger in (1, 2):
            if finger not in command.travel_m:
                continue
            servo = next(s for s in self.spec.servos if s.finger == finger)
            t = self._drive_config.tendon(finger)
            amps = command.current_a[finger]
            weak = (
                tendon_tension(amps, servo.torque_per_amp, t.pulley_radius_m) <= rp.unlock_tension
            )
            unwinds = command.travel_m[finger] < now[finger].travel_m - 1e-4
            if weak or unwinds:
                raise UnsafeCommand(
                    f"finger {finger}: that command would unlock its RP joint while lifting; "
                    "put the object down first"
                )
