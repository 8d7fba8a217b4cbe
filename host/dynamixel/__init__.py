"""DYNAMIXEL servos (Protocol 2.0): control tables as data and a typed bus on dynamixel-sdk.

from rpgrip.host.dynamixel import DynamixelBus, Register
"""

from rpgrip.host.dynamixel.bus import DynamixelBus, LatencyWarning, ServoState
from rpgrip.host.dynamixel.control_table import (
    MODELS,
    TICKS_PER_TURN,
    XM430_W350,
    XM540_W270,
    Access,
    Area,
    ControlTable,
    Register,
    RegisterSpec,
    rad_to_ticks,
    table_for_model,
    ticks_to_rad,
)
from rpgrip.host.dynamixel.protocol import (
    BROADCAST_ID,
    HardwareErrorBit,
    Instruction,
    OperatingMode,
    StatusError,
    decode_hardware_error,
)

__all__ = [
    "BROADCAST_ID",
    "MODELS",
    "TICKS_PER_TURN",
    "XM430_W350",
    "XM540_W270",
    "Access",
    "Area",
    "ControlTable",
    "DynamixelBus",
    "HardwareErrorBit",
    "Instruction",
    "LatencyWarning",
    "OperatingMode",
    "Register",
    "RegisterSpec",
    "ServoState",
    "StatusError",
    "decode_hardware_error",
    "rad_to_ticks",
    "table_for_model",
    "ticks_to_rad",
]
