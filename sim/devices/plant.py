"""What moves behind an emulated servo: the `ServoPlant` interface and a simple plant.

The servo emulator owns the control table and the protocol; once per instruction it
hands the plant the servo's command (mode, goals, limits, torque on/off) and the
time, and reads back position, velocity and current. Everything crossing this
interface is in SI units on the output shaft (rad, rad/s, A); the emulator converts
to and from register units. The pybullet simulator will implement `ServoPlant` for
the tendon-driven fingers; `FirstOrderPlant` stands in until then.

Sign convention: positive position is the direction that winds the tendon (closes
the finger); a load torque > 0 opposes it, as tendon tension does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from rpgrip.host.dynamixel.protocol import OperatingMode
from rpgrip.host.spec import SERVO_MODELS, MotorParameters


@dataclass(frozen=True)
class PlantCommand:
    """What the servo's controller is asked to do (held until the next call)."""

    torque_enabled: bool
    mode: OperatingMode
    goal_position: float  # rad (multi-turn)
    goal_velocity: float  # rad/s
    goal_current: float  # A, signed; the current cap in current-based position mode
    current_limit: float  # A, Current Limit (38)
    goal_pwm: float = 0.0  # -1..1 of PWM Limit
    # The position modes' motion profile (velocity-based, Drive Mode bit 2 clear):
    # the setpoint runs to a new goal at most this fast (rad/s; 0: no limit)...
    profile_velocity: float = 0.0
    # ... speeding up and slowing down at most this hard (rad/s^2; 0: a step).
    profile_acceleration: float = 0.0


@dataclass(frozen=True)
class PlantState:
    position: float  # rad
    velocity: float  # rad/s
    current: float  # A, signed (what Present Current reports)


@runtime_checkable
class ServoPlant(Protocol):
    """A motor, gearbox and whatever it drives.

    `step(command, t)` advances the plant to time `t` (seconds, monotonic; never
    earlier than the previous call) with `command` held since the previous call,
    and returns the state at `t`. The first call only initialises the time.
    """

    def step(self, command: PlantCommand, t: float) -> PlantState: ...


# The datasheet figures live with the rest of the gripper's numbers.
MOTORS = SERVO_MODELS
XM430_W350_MOTOR = SERVO_MODELS["XM430-W350"]
XM540_W270_MOTOR = SERVO_MODELS["XM540-W270"]


class FirstOrderPlant:
    """A current-limited, overdamped servo: a first-order position response that
    stalls visibly against a load or a stop.

    Model (quasi-static, no inertia): the position loop asks for
    ``i = clamp(kp * (goal - x), +-i_max)`` where ``i_max`` is the Goal Current
    (capped by Current Limit) in current-based position mode and Current Limit in
    the other position modes; the shaft turns at ``v = (kt*i - load) / b``, capped at
    the no-load speed. ``b`` is chosen so a quarter of the stall torque reaches
    full speed and ``kp = b / (kt * time_constant)``, which makes the unloaded
    response first order with `time_constant`. Against a load the position settles
    short of the goal (P control) or, if the load exceeds ``kt*i_max``, is pushed
    back; at `stop_position` (an object in the fingers) it stops advancing while the
    current saturates at ``i_max``: the tendon stall the host must detect.
    In the position modes a Profile Velocity (and Acceleration) moves the setpoint
    to the goal at most that fast (a trapezoid), as the servos' velocity-based
    profile does; 0 (the default) is a step to the goal.
    Current mode applies the goal current; velocity mode tracks the goal velocity
    within Current Limit; PWM mode is treated as a current fraction of stall.
    With torque off the current is 0 and a load back-drives the shaft.

    `load_torque` (N m) and `stop_position` (rad, blocks motion in +) may be set at
    any time, from any thread.
    """

    def __init__(
        self,
        motor: MotorParameters = XM430_W350_MOTOR,
        *,
        time_constant: float = 0.05,
        position: float = 0.0,
        load_torque: float = 0.0,
        stop_position: float | None = None,
        max_substep: float = 0.001,
    ) -> None:
        if time_constant <= 0:
            raise ValueError("time_constant must be > 0")
        self.motor = motor
        self.time_constant = time_constant
        self.position = float(position)
        self.velocity = 0.0
        self.current = 0.0
        self.load_torque = float(load_torque)
        self.stop_position = stop_position
        self.max_substep = max_substep
        self.damping = 0.25 * motor.stall_torque / motor.no_load_speed  # N m s / rad
        self.kp = self.damping / (motor.torque_constant * time_constant)  # A / rad
        self._t: float | None = None
        # The motion profile's setpoint (position modes with a Profile Velocity or
        # Acceleration): where it is and how fast it moves.
        self._setpoint: float | None = None
        self._setpoint_velocity = 0.0

    @classmethod
    def for_model(cls, model_name: str, **kw: Any) -> FirstOrderPlant:
        """The plant of a known model ('XM430-W350', 'XM540-W270'); `kw` as __init__."""
        return cls(MOTORS[model_name], **kw)

    def step(self, command: PlantCommand, t: float) -> PlantState:
        if self._t is None or t <= self._t:
            if self._t is None:
                self._t = t
            self.current = self._current(command, self.position, self.velocity)
            return PlantState(self.position, self.velocity, self.current)
        elapsed = t - self._t
        self._t = t
        steps = max(1, min(2000, math.ceil(elapsed / self.max_substep)))
        self._advance(command, steps, elapsed / steps)
        return PlantState(self.position, self.velocity, self.current)

    # --- internals ----------------------------------------------------------
    def _i_max(self, command: PlantCommand) -> float:
        limit = abs(command.current_limit)
        if command.mode is OperatingMode.CURRENT_BASED_POSITION:
            return min(abs(command.goal_current), limit)
        return limit

    def _current(self, command: PlantCommand, x: float, v: float) -> float:
        if not command.torque_enabled:
            return 0.0
        limit = abs(command.current_limit)
        mode = command.mode
        kt = self.motor.torque_constant
        if mode is OperatingMode.CURRENT:
            return _clamp(command.goal_current, limit)
        if mode is OperatingMode.VELOCITY:
            return _clamp((self.damping * command.goal_velocity + self.load_torque) / kt, limit)
        if mode is OperatingMode.PWM:
            return _clamp(command.goal_pwm * self.motor.stall_current, limit)
        return _clamp(self.kp * (command.goal_position - x), self._i_max(command))

    def _advance(self, command: PlantCommand, steps: int, dt: float) -> None:
        """`steps` substeps of `dt` with `command` held: `_current`'s law, bound
        once per call (the servo emulator steps every physics step)."""
        kt, vmax = self.motor.torque_constant, self.motor.no_load_speed
        kp, load = self.kp, self.load_torque
        mode = command.mode
        i_max = self._i_max(command)
        position_law = command.torque_enabled and mode in _POSITION_MODES
        # A current that does not depend on the position (torque off, current,
        # velocity and PWM modes) is the same all through the call.
        fixed = None if position_law else self._current(command, self.position, self.velocity)
        goal = command.goal_position
        profiled = position_law and (
            command.profile_velocity > 0.0 or command.profile_acceleration > 0.0
        )
        if not profiled:
            self._setpoint = None
        elif self._setpoint is None:  # a profile starts where the shaft is
            self._setpoint, self._setpoint_velocity = self.position, 0.0
        target = goal  # a new goal mid-profile: the setpoint turns from where it is
        x_eq = goal - load / (kt * kp)
        relax = min(1.0, dt / self.time_constant)
        stop = self.stop_position
        x, velocity = self.position, self.velocity
        for _ in range(steps):
            if profiled:
                goal = self._profile_step(command, target, dt)
                x_eq = goal - load / (kt * kp)
            i = max(-i_max, min(i_max, kp * (goal - x))) if fixed is None else fixed
            if position_law and abs(i) < i_max:
                # Linear region: relax toward the equilibrium without overshooting it.
                dx = (x_eq - x) * relax
                x_new = x + max(-vmax * dt, min(vmax * dt, dx))
            else:
                v = (kt * i - load) / self.damping
                v = max(-vmax, min(vmax, v))
                x_new = x + v * dt
            if stop is not None and x_new > stop and x_new > x:
                x_new = max(x, stop)
            velocity = (x_new - x) / dt if dt > 0 else 0.0
            x = x_new
        self.position, self.velocity = x, velocity
        self.current = max(-i_max, min(i_max, kp * (goal - x))) if fixed is None else fixed

    def _profile_step(self, command: PlantCommand, goal: float, dt: float) -> float:
        """Advance the motion profile's setpoint by `dt` towards `goal`: at most
        Profile Velocity, speeding up and slowing down at Profile Acceleration
        (a trapezoid; a step where it is 0). Returns the setpoint."""
        assert self._setpoint is not None
        sp, sv = self._setpoint, self._setpoint_velocity
        err = goal - sp
        if err == 0.0:
            self._setpoint_velocity = 0.0
            return sp
        direction = 1.0 if err > 0 else -1.0
        v_cap = command.profile_velocity if command.profile_velocity > 0 else math.inf
        a = command.profile_acceleration
        if a > 0:
            # As fast as it may go and still stop on the goal.
            target = direction * min(v_cap, math.sqrt(2.0 * a * abs(err)))
            sv += max(-a * dt, min(a * dt, target - sv))
        else:
            sv = direction * min(v_cap, abs(err) / dt)
        sp += sv * dt
        if (goal - sp) * direction <= 0:  # reached (or passed) the goal
            sp, sv = goal, 0.0
        self._setpoint, self._setpoint_velocity = sp, sv
        return sp


_POSITION_MODES = (
    OperatingMode.POSITION,
    OperatingMode.EXTENDED_POSITION,
    OperatingMode.CURRENT_BASED_POSITION,
)


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


__all__ = [
    "MOTORS",
    "XM430_W350_MOTOR",
    "XM540_W270_MOTOR",
    "FirstOrderPlant",
    "MotorParameters",
    "PlantCommand",
    "PlantState",
    "ServoPlant",
]
