"""Where the host connects: the endpoints file.

`rpgrip sim --endpoints e.json` and `rpgrip emulate --endpoints e.json` write one
when their devices answer; for hardware, write it by hand:

    {"sensor_port": "/dev/ttyUSB0", "servo_port": "/dev/ttyUSB1"}

    ends = Endpoints.load("e.json")
    with Gripper.from_endpoints("e.json", sensor_model=model) as g: ...

A whole cell (arm and camera too), as `rpgrip grasp` and `rpgrip teach` take it:

    {"sensor_port": "/dev/ttyUSB0", "servo_port": "/dev/ttyUSB1",
     "arm_kind": "socket", "arm_endpoint": "unix:/run/iiwa-bridge/arm.sock",
     "camera_kind": "realsense", "cell": "my_cell.json"}

Fields:
- `sensor_port`, `servo_port`: serial port paths (a pty of the simulator, a USB adapter).
- `arm_endpoint`: the arm driver's endpoint; absent without an arm. `arm_kind`
  picks the driver (`rpgrip.host.arm_driver.open_arm_driver`): "socket" (the
  default) is the arm wire protocol of `rpgrip.host.arm_driver`'s docstring,
  which `rpgrip sim` serves and a real arm's bridge process can serve too.
- `camera_kind`: "sim" (the simulator's camera at `camera_endpoint`) or
  "realsense" (`camera_endpoint`: its serial number, or absent for the only
  one); absent without a camera (`rpgrip.host.camera.open_camera`).
- `cell`: the work cell file (`rpgrip.host.cell`); absent: the default cell.
- `bus_latency_ms`: the answer latency the host allows the servo bus in its
  timeouts (`DynamixelBus(latency_ms=...)`), set by whoever runs the devices: an
  emulated bus shares the cores with the physics and other work and answers later
  than servos do. Absent (null): the adapter's own (1 ms on a tuned FTDI adapter).
  A timeout, never a delay: it does not slow a bus that answers at once.
- `sensor_max_age_ms`: how old the newest joint-sensor sample may be before the
  host refuses it as stale (`Gripper(max_sample_age=...)`), set by whoever runs
  the sensor board: an emulated board (the firmware in simavr included) shares
  the cores too. Absent (null): the SDK's 50 ms, for a real board streaming at
  100 Hz or more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rpgrip.host.files import FileFormatError, load_json_file, write_json_atomic


class EndpointsError(FileFormatError):
    """An endpoints file is missing, unreadable, or has a bad field (`field`)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


_REQUIRED = ("sensor_port", "servo_port")
_OPTIONAL = ("arm_endpoint", "arm_kind", "camera_kind", "camera_endpoint", "cell",
             "bus_latency_ms", "sensor_max_age_ms")  # fmt: skip
ARM_KINDS = ("socket", "sim")  # one driver: the arm wire protocol; "sim" says who serves it
CAMERA_KINDS = ("sim", "realsense")


@dataclass(frozen=True)
class Endpoints:
    """The device endpoints of one gripper (and arm), as the endpoints file holds them."""

    sensor_port: str
    servo_port: str
    arm_endpoint: str | None = None
    bus_latency_ms: float | None = None
    arm_kind: str = "socket"
    camera_kind: str | None = None
    camera_endpoint: str | None = None
    cell: str | None = None
    sensor_max_age_ms: float | None = None

    def __post_init__(self) -> None:
        for name in _REQUIRED:
            _check_path(name, getattr(self, name))
        for name in ("arm_endpoint", "camera_endpoint", "cell"):
            if getattr(self, name) is not None:
                _check_path(name, getattr(self, name))
        if self.arm_kind not in ARM_KINDS:
            raise EndpointsError(
                f"arm_kind {self.arm_kind!r}: use one of {', '.join(ARM_KINDS)} (a real arm "
                "serves the arm wire protocol through its bridge)",
                "arm_kind",
            )
        if self.camera_kind is not None and self.camera_kind not in CAMERA_KINDS:
            raise EndpointsError(
                f"camera_kind {self.camera_kind!r}: use one of {', '.join(CAMERA_KINDS)}",
                "camera_kind",
            )
        if self.camera_kind == "sim" and self.camera_endpoint is None:
            raise EndpointsError("camera_kind 'sim' needs a camera_endpoint", "camera_endpoint")
        for name in ("bus_latency_ms", "sensor_max_age_ms"):
            ms = getattr(self, name)
            if ms is None:
                continue
            ok = isinstance(ms, int | float) and not isinstance(ms, bool)
            if not ok or not math.isfinite(ms) or not ms > 0:
                raise EndpointsError(
                    f"{name} must be a positive number of milliseconds (or null), got {ms!r}",
                    name,
                )

    def to_dict(self) -> dict[str, Any]:
        """The file's content; optional fields that are not set are left out."""
        out: dict[str, Any] = {"sensor_port": self.sensor_port, "servo_port": self.servo_port}
        for name in ("arm_endpoint", "camera_kind", "camera_endpoint", "cell"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        if self.arm_kind != "socket":  # the default is left out
            out["arm_kind"] = self.arm_kind
        for name in ("bus_latency_ms", "sensor_max_age_ms"):
            if getattr(self, name) is not None:
                out[name] = float(getattr(self, name))
        return out

    @classmethod
    def from_dict(cls, data: object, source: str = "endpoints") -> Endpoints:
        """Validate a parsed file; EndpointsError names the bad field."""
        if not isinstance(data, dict):
            raise EndpointsError(
                f"{source}: expected a JSON object with sensor_port and servo_port, "
                f"found {type(data).__name__}"
            )
        unknown = sorted(set(data) - set(_REQUIRED) - set(_OPTIONAL))
        if unknown:
            raise EndpointsError(
                f"{source}: unknown field {unknown[0]!r} (fields: "
                f"{', '.join(_REQUIRED + _OPTIONAL)})",
                str(unknown[0]),
            )
        for name in _REQUIRED:
            if name not in data:
                raise EndpointsError(f"{source}: no {name} (the serial port path)", name)
        try:
            return cls(**{k: data[k] for k in _REQUIRED + _OPTIONAL if k in data})
        except EndpointsError as e:
            raise EndpointsError(f"{source}: {e}", e.field) from None

    @classmethod
    def load(cls, path: str | Path) -> Endpoints:
        missing = f"no such endpoints file (does `rpgrip sim --endpoints {path}` run?)"
        return cls.from_dict(load_json_file(path, EndpointsError, missing), source=str(path))

    def save(self, path: str | Path) -> Path:
        """Write atomically: a reader never sees a half-written file."""
        return write_json_atomic(path, self.to_dict())


def _check_path(name: str, value: object) -> None:
    if not isinstance(value, str) or not value.strip():
        raise EndpointsError(f"{name} must be a non-empty path string, got {value!r}", name)


__all__ = ["Endpoints", "EndpointsError"]
