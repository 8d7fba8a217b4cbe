"""DYNAMIXEL X-series control tables as data: one definition for host and emulator.

Call sites name registers (`Register.GOAL_POSITION`); addresses, sizes, signedness,
ranges and units live here only. Values are raw register units; `RegisterSpec.scale`
and `RegisterSpec.si_scale` convert them.

Source: ROBOTIS e-Manual control tables of the XM430-W350 (model 1020) and
XM540-W270 (model 1120), protocol 2.0. What is left out: Model Information,
indirect addresses/data (168..661), external ports and Startup Configuration of
the XM540, Backup Ready; the emulator answers an access error for them.
Notes on the manual: its XM430 page prints "110 ~ 300" as the voltage-limit
range next to a default of 95; the XM430 is a 10..14.8 V motor, so both models
use the XM540's 95..160 (0.1 V) here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

from rpgrip.host.dynamixel.protocol import OperatingMode, StatusError


class Access(Enum):
    R = "R"
    RW = "RW"


class Area(Enum):
    EEPROM = "EEPROM"  # writable only while Torque Enable is 0
    RAM = "RAM"


class Register(Enum):
    """Control-table items of the X series that rpgrip uses (no addresses here)."""

    MODEL_NUMBER = "Model Number"
    FIRMWARE_VERSION = "Firmware Version"
    ID = "ID"
    BAUD_RATE = "Baud Rate"
    RETURN_DELAY_TIME = "Return Delay Time"
    DRIVE_MODE = "Drive Mode"
    OPERATING_MODE = "Operating Mode"
    SECONDARY_ID = "Secondary(Shadow) ID"
    PROTOCOL_TYPE = "Protocol Type"
    HOMING_OFFSET = "Homing Offset"
    MOVING_THRESHOLD = "Moving Threshold"
    TEMPERATURE_LIMIT = "Temperature Limit"
    MAX_VOLTAGE_LIMIT = "Max Voltage Limit"
    MIN_VOLTAGE_LIMIT = "Min Voltage Limit"
    PWM_LIMIT = "PWM Limit"
    CURRENT_LIMIT = "Current Limit"
    VELOCITY_LIMIT = "Velocity Limit"
    MAX_POSITION_LIMIT = "Max Position Limit"
    MIN_POSITION_LIMIT = "Min Position Limit"
    SHUTDOWN = "Shutdown"
    TORQUE_ENABLE = "Torque Enable"
    LED = "LED"
    STATUS_RETURN_LEVEL = "Status Return Level"
    REGISTERED_INSTRUCTION = "Registered Instruction"
    HARDWARE_ERROR_STATUS = "Hardware Error Status"
    VELOCITY_I_GAIN = "Velocity I Gain"
    VELOCITY_P_GAIN = "Velocity P Gain"
    POSITION_D_GAIN = "Position D Gain"
    POSITION_I_GAIN = "Position I Gain"
    POSITION_P_GAIN = "Position P Gain"
    FEEDFORWARD_2ND_GAIN = "Feedforward 2nd Gain"
    FEEDFORWARD_1ST_GAIN = "Feedforward 1st Gain"
    BUS_WATCHDOG = "Bus Watchdog"
    GOAL_PWM = "Goal PWM"
    GOAL_CURRENT = "Goal Current"
    GOAL_VELOCITY = "Goal Velocity"
    PROFILE_ACCELERATION = "Profile Acceleration"
    PROFILE_VELOCITY = "Profile Velocity"
    GOAL_POSITION = "Goal Position"
    REALTIME_TICK = "Realtime Tick"
    MOVING = "Moving"
    MOVING_STATUS = "Moving Status"
    PRESENT_PWM = "Present PWM"
    PRESENT_CURRENT = "Present Current"
    PRESENT_VELOCITY = "Present Velocity"
    PRESENT_POSITION = "Present Position"
    VELOCITY_TRAJECTORY = "Velocity Trajectory"
    POSITION_TRAJECTORY = "Position Trajectory"
    PRESENT_INPUT_VOLTAGE = "Present Input Voltage"
    PRESENT_TEMPERATURE = "Present Temperature"


@dataclass(frozen=True)
class Limit:
    """A range set by other registers: [low, high], or [-high, high] when `low` is None.

    `modes`: the limit applies only in these operating modes (None: always).
    """

    high: Register
    low: Register | None = None
    modes: frozenset[OperatingMode] | None = None


@dataclass(frozen=True)
class RegisterSpec:
    register: Register
    address: int
    size: int  # bytes: 1, 2 or 4, little endian
    access: Access
    area: Area
    signed: bool = False
    minimum: int | None = None  # static range (data range error outside it)
    maximum: int | None = None
    default: int = 0  # value after power-on / factory reset
    unit: str = ""  # the e-Manual's unit; physical = raw * scale [unit]
    scale: float = 1.0
    si_unit: str = ""  # SI unit; physical = raw * si_scale [si_unit]
    si_scale: float | None = None
    allowed: frozenset[int] | None = None  # the only values accepted (e.g. operating modes)
    limit: Limit | None = None  # a dynamic range (data limit error outside it)

    @property
    def end(self) -> int:
        return self.address + self.size

    @property
    def writable(self) -> bool:
        return self.access is Access.RW

    @property
    def raw_bounds(self) -> tuple[int, int]:
        """The values the register's bytes can hold."""
        bits = 8 * self.size
        if self.signed:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1

    def encode(self, value: int) -> bytes:
        lo, hi = self.raw_bounds
        if not lo <= value <= hi:
            raise ValueError(f"{self.register.value}: {value} does not fit {self.size} byte(s)")
        return int(value).to_bytes(self.size, "little", signed=self.signed)

    def decode(self, data: bytes | bytearray | memoryview) -> int:
        if len(data) != self.size:
            raise ValueError(f"{self.register.value}: need {self.size} bytes, got {len(data)}")
        return int.from_bytes(bytes(data), "little", signed=self.signed)

    def range_error(self, value: int) -> StatusError | None:
        """DATA_RANGE if `value` is outside the static range or the allowed set."""
        lo, hi = self.raw_bounds
        if not lo <= value <= hi:
            return StatusError.DATA_RANGE
        if self.minimum is not None and value < self.minimum:
            return StatusError.DATA_RANGE
        if self.maximum is not None and value > self.maximum:
            return StatusError.DATA_RANGE
        if self.allowed is not None and value not in self.allowed:
            return StatusError.DATA_RANGE
        return None

    def to_si(self, raw: int) -> float:
        if self.si_scale is None:
            raise ValueError(f"{self.register.value} has no SI unit")
        return raw * self.si_scale

    def from_si(self, value: float) -> int:
        if self.si_scale is None:
            raise ValueError(f"{self.register.value} has no SI unit")
        if not math.isfinite(value):
            raise ValueError(f"{self.register.value}: {value} is not a finite number")
        return round(value / self.si_scale)


@dataclass(frozen=True)
class ControlTable:
    """The control table of one servo model."""

    model_name: str
    model_number: int
    specs: tuple[RegisterSpec, ...]
    _by_register: dict[Register, RegisterSpec] = field(init=False, repr=False, compare=False)
    _by_address: dict[int, RegisterSpec] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_register = {s.register: s for s in self.specs}
        if len(by_register) != len(self.specs):
            raise ValueError(f"{self.model_name}: a register is defined twice")
        by_address: dict[int, RegisterSpec] = {}
        for spec in sorted(self.specs, key=lambda s: s.address):
            for a in range(spec.address, spec.end):
                if a in by_address:
                    raise ValueError(f"{self.model_name}: {spec.register} overlaps at {a}")
                by_address[a] = spec
        object.__setattr__(self, "_by_register", by_register)
        object.__setattr__(self, "_by_address", by_address)

    def __getitem__(self, register: Register) -> RegisterSpec:
        try:
            return self._by_register[register]
        except KeyError:
            raise KeyError(f"{self.model_name} has no register {register.value!r}") from None

    def __contains__(self, register: object) -> bool:
        return register in self._by_register

    def __iter__(self) -> Iterator[RegisterSpec]:
        return iter(sorted(self.specs, key=lambda s: s.address))

    @property
    def size(self) -> int:
        """One past the highest defined address."""
        return max(s.end for s in self.specs)

    def spec_at(self, address: int) -> RegisterSpec | None:
        """The register covering `address`, or None for a gap."""
        return self._by_address.get(address)

    def span(self, first: Register, last: Register) -> tuple[int, int]:
        """(start address, length) of the contiguous block first..last inclusive."""
        a, b = self[first], self[last]
        if b.end <= a.address:
            raise ValueError(f"{last.value} comes before {first.value}")
        return a.address, b.end - a.address

    def defaults(self) -> bytearray:
        """The memory image after power-on (gaps read as 0)."""
        image = bytearray(self.size)
        for spec in self.specs:
            image[spec.address : spec.end] = spec.encode(spec.default)
        return image

    def limit_range(
        self, register: Register, lookup: Callable[[Register], int]
    ) -> tuple[int, int] | None:
        """The dynamic range of `register` given the other registers' values, if any."""
        rule = self[register].limit
        if rule is None:
            return None
        if rule.modes is not None and OperatingMode(lookup(Register.OPERATING_MODE)) not in (
            rule.modes
        ):
            return None
        high = lookup(rule.high)
        low = -high if rule.low is None else lookup(rule.low)
        return low, high

    def check_value(
        self, register: Register, value: int, lookup: Callable[[Register], int] | None = None
    ) -> StatusError | None:
        """The status error a servo would answer for writing `value`, or None if fine."""
        spec = self[register]
        if not spec.writable:
            return StatusError.ACCESS
        err = spec.range_error(value)
        if err is not None or lookup is None:
            return err
        bounds = self.limit_range(register, lookup)
        if bounds is not None and not bounds[0] <= value <= bounds[1]:
            return StatusError.DATA_LIMIT
        return None

    def with_overrides(
        self, model_name: str, model_number: int, **changes: dict[str, Any]
    ) -> ControlTable:
        """A table for a sibling model: {register name: {field: value}} replaced."""
        unknown = set(changes) - {s.register.name for s in self.specs}
        if unknown:
            raise KeyError(f"{self.model_name} has no registers {sorted(unknown)}")
        specs = []
        for spec in self.specs:
            change = changes.get(spec.register.name)
            specs.append(replace(spec, **change) if change else spec)
        return ControlTable(model_name, model_number, tuple(specs))


# --- the X-series table -------------------------------------------------------

_TWO_PI = 2.0 * math.pi
TICKS_PER_TURN = 4096  # position pulses per output revolution (X series)
RAD_PER_TICK = _TWO_PI / TICKS_PER_TURN


def ticks_to_rad(ticks: float) -> float:
    """A position in pulses (ticks) as radians of the output shaft."""
    return ticks * RAD_PER_TICK


def rad_to_ticks(rad: float) -> int:
    """Radians of the output shaft as the nearest whole number of pulses."""
    return round(rad / RAD_PER_TICK)


_RPM_UNIT = 0.229  # rev/min per unit
_RPM_RAD_S = _RPM_UNIT * _TWO_PI / 60.0
_ACCEL_UNIT = 214.577  # rev/min^2 per unit (Profile Acceleration)
_CURRENT_MA = 2.69  # mA per unit
_E, _R = Area.EEPROM, Area.RAM
_RO, _RW = Access.R, Access.RW
_ALL_MODES = frozenset(int(m) for m in OperatingMode)


def _spec(
    register: Register,
    address: int,
    size: int,
    access: Access,
    area: Area,
    minimum: int | None = None,
    maximum: int | None = None,
    default: int = 0,
    **kw: Any,
) -> RegisterSpec:
    return RegisterSpec(
        register,
        address,
        size,
        access,
        area,
        minimum=minimum,
        maximum=maximum,
        default=default,
        **kw,
    )


_Units = dict[str, Any]
_position: _Units = {"unit": "pulse", "scale": 1.0, "si_unit": "rad", "si_scale": RAD_PER_TICK}
_velocity: _Units = {"unit": "rev/min", "scale": _RPM_UNIT, "si_unit": "rad/s",
                     "si_scale": _RPM_RAD_S}  # fmt: skip
_current: _Units = {"unit": "mA", "scale": _CURRENT_MA, "si_unit": "A",
                    "si_scale": _CURRENT_MA / 1000}  # fmt: skip
_voltage: _Units = {"unit": "V", "scale": 0.1, "si_unit": "V", "si_scale": 0.1}
_temperature: _Units = {"unit": "degC", "scale": 1.0, "si_unit": "degC", "si_scale": 1.0}
_pwm: _Units = {"unit": "%", "scale": 0.113}
_delay: _Units = {"unit": "us", "scale": 2.0, "si_unit": "s", "si_scale": 2e-6}
_watchdog: _Units = {"unit": "ms", "scale": 20.0, "si_unit": "s", "si_scale": 0.02}
_tick: _Units = {"unit": "ms", "scale": 1.0, "si_unit": "s", "si_scale": 1e-3}
_accel: _Units = {"unit": "rev/min^2", "scale": _ACCEL_UNIT, "si_unit": "rad/s^2",
                  "si_scale": _ACCEL_UNIT * _TWO_PI / 3600.0}  # fmt: skip
_signed: _Units = {"signed": True}
_goal_pwm: _Units = {**_pwm, **_signed, "limit": Limit(Register.PWM_LIMIT)}
_goal_current: _Units = {**_current, **_signed, "limit": Limit(Register.CURRENT_LIMIT)}
_goal_velocity: _Units = {**_velocity, **_signed, "limit": Limit(Register.VELOCITY_LIMIT)}
_goal_position: _Units = {
    **_position,
    **_signed,
    "limit": Limit(
        Register.MAX_POSITION_LIMIT,
        Register.MIN_POSITION_LIMIT,
        frozenset({OperatingMode.POSITION}),
    ),
}
_WIDE = 1_048_575  # Goal Position: +-256 rev in extended / current-based position mode
_HOMING = 1_044_479

# fmt: off
_X_SERIES = (
    # EEPROM area                       addr size access area  min     max     default
    _spec(Register.MODEL_NUMBER,           0, 2, _RO, _E),
    _spec(Register.FIRMWARE_VERSION,       6, 1, _RO, _E, default=46),
    _spec(Register.ID,                     7, 1, _RW, _E, 0,       252,    1),
    _spec(Register.BAUD_RATE,              8, 1, _RW, _E, 0,       7,      1),
    _spec(Register.RETURN_DELAY_TIME,      9, 1, _RW, _E, 0,       254,    250, **_delay),
    _spec(Register.DRIVE_MODE,            10, 1, _RW, _E, 0,       13,     0),
    _spec(Register.OPERATING_MODE,        11, 1, _RW, _E, 0,       16,     3, allowed=_ALL_MODES),
    _spec(Register.SECONDARY_ID,          12, 1, _RW, _E, 0,       255,    255),
    _spec(Register.PROTOCOL_TYPE,         13, 1, _RW, _E, 1,       2,      2),
    _spec(Register.HOMING_OFFSET,         20, 4, _RW, _E, -_HOMING, _HOMING, 0, **_position,
          **_signed),
    _spec(Register.MOVING_THRESHOLD,      24, 4, _RW, _E, 0,       1023,   10, **_velocity),
    _spec(Register.TEMPERATURE_LIMIT,     31, 1, _RW, _E, 0,       100,    80, **_temperature),
    _spec(Register.MAX_VOLTAGE_LIMIT,     32, 2, _RW, _E, 95,      160,    160, **_voltage),
    _spec(Register.MIN_VOLTAGE_LIMIT,     34, 2, _RW, _E, 95,      160,    95, **_voltage),
    _spec(Register.PWM_LIMIT,             36, 2, _RW, _E, 0,       885,    885, **_pwm),
    _spec(Register.CURRENT_LIMIT,         38, 2, _RW, _E, 0,       1193,   1193, **_current),
    _spec(Register.VELOCITY_LIMIT,        44, 4, _RW, _E, 0,       1023,   200, **_velocity),
    _spec(Register.MAX_POSITION_LIMIT,    48, 4, _RW, _E, 0,       4095,   4095, **_position),
    _spec(Register.MIN_POSITION_LIMIT,    52, 4, _RW, _E, 0,       4095,   0, **_position),
    _spec(Register.SHUTDOWN,              63, 1, _RW, _E, 0,       255,    52),  # heat|shock|load
    # RAM area
    _spec(Register.TORQUE_ENABLE,         64, 1, _RW, _R, 0,       1,      0),
    _spec(Register.LED,                   65, 1, _RW, _R, 0,       1,      0),
    _spec(Register.STATUS_RETURN_LEVEL,   68, 1, _RW, _R, 0,       2,      2),
    _spec(Register.REGISTERED_INSTRUCTION, 69, 1, _RO, _R, 0,      1,      0),
    _spec(Register.HARDWARE_ERROR_STATUS, 70, 1, _RO, _R),
    _spec(Register.VELOCITY_I_GAIN,       76, 2, _RW, _R, 0,       16383,  1920),
    _spec(Register.VELOCITY_P_GAIN,       78, 2, _RW, _R, 0,       16383,  100),
    _spec(Register.POSITION_D_GAIN,       80, 2, _RW, _R, 0,       16383,  0),
    _spec(Register.POSITION_I_GAIN,       82, 2, _RW, _R, 0,       16383,  0),
    _spec(Register.POSITION_P_GAIN,       84, 2, _RW, _R, 0,       16383,  800),
    _spec(Register.FEEDFORWARD_2ND_GAIN,  88, 2, _RW, _R, 0,       16383,  0),
    _spec(Register.FEEDFORWARD_1ST_GAIN,  90, 2, _RW, _R, 0,       16383,  0),
    _spec(Register.BUS_WATCHDOG,          98, 1, _RW, _R, 0,       127,    0, **_watchdog),
    _spec(Register.GOAL_PWM,             100, 2, _RW, _R, -885,    885,    0, **_goal_pwm),
    _spec(Register.GOAL_CURRENT,         102, 2, _RW, _R, -1193,   1193,   0, **_goal_current),
    _spec(Register.GOAL_VELOCITY,        104, 4, _RW, _R, -1023,   1023,   0, **_goal_velocity),
    _spec(Register.PROFILE_ACCELERATION, 108, 4, _RW, _R, 0,       32767,  0, **_accel),
    _spec(Register.PROFILE_VELOCITY,     112, 4, _RW, _R, 0,       32767,  0, **_velocity),
    _spec(Register.GOAL_POSITION,        116, 4, _RW, _R, -_WIDE,  _WIDE,  0, **_goal_position),
    _spec(Register.REALTIME_TICK,        120, 2, _RO, _R, 0,       32767,  0, **_tick),
    _spec(Register.MOVING,               122, 1, _RO, _R, 0,       1,      0),
    _spec(Register.MOVING_STATUS,        123, 1, _RO, _R),
    _spec(Register.PRESENT_PWM,          124, 2, _RO, _R, **_pwm, **_signed),
    _spec(Register.PRESENT_CURRENT,      126, 2, _RO, _R, **_current, **_signed),
    _spec(Register.PRESENT_VELOCITY,     128, 4, _RO, _R, **_velocity, **_signed),
    _spec(Register.PRESENT_POSITION,     132, 4, _RO, _R, **_position, **_signed),
    _spec(Register.VELOCITY_TRAJECTORY,  136, 4, _RO, _R, **_velocity, **_signed),
    _spec(Register.POSITION_TRAJECTORY,  140, 4, _RO, _R, **_position, **_signed),
    _spec(Register.PRESENT_INPUT_VOLTAGE, 144, 2, _RO, _R, default=120, **_voltage),
    _spec(Register.PRESENT_TEMPERATURE,  146, 1, _RO, _R, default=30, **_temperature),
)
# fmt: on

XM430_W350 = ControlTable(
    "XM430-W350",
    1020,
    tuple(
        replace(s, default=1020) if s.register is Register.MODEL_NUMBER else s for s in _X_SERIES
    ),
)
"""Finger servos (ids 2, 3): 4.1 N m stall at 12 V, Current Limit 1193 (3.2 A)."""

XM540_W270 = XM430_W350.with_overrides(
    "XM540-W270",
    1120,
    MODEL_NUMBER={"default": 1120},
    CURRENT_LIMIT={"maximum": 2047, "default": 2047},
    GOAL_CURRENT={"minimum": -2047, "maximum": 2047},
    VELOCITY_LIMIT={"default": 128},
)
"""Thumb servo (id 1): 10.6 N m stall at 12 V, Current Limit 2047 (5.5 A)."""

MODELS: Mapping[int, ControlTable] = {t.model_number: t for t in (XM430_W350, XM540_W270)}
"""Known tables by model number (what Ping answers)."""
TABLES_BY_NAME: Mapping[str, ControlTable] = {t.model_name: t for t in MODELS.values()}
"""The same by model name (`ServoSpec.model` in host/spec.py)."""


def table_for_model(model_number: int) -> ControlTable:
    """The control table of a model number; KeyError names the known models."""
    try:
        return MODELS[model_number]
    except KeyError:
        known = ", ".join(f"{t.model_name} ({n})" for n, t in MODELS.items())
        raise KeyError(f"unknown DYNAMIXEL model number {model_number}; known: {known}") from None


__all__ = [
    "MODELS",
    "RAD_PER_TICK",
    "TABLES_BY_NAME",
    "TICKS_PER_TURN",
    "XM430_W350",
    "XM540_W270",
    "Access",
    "Area",
    "ControlTable",
    "Limit",
    "Register",
    "RegisterSpec",
    "rad_to_ticks",
    "table_for_model",
    "ticks_to_rad",
]
