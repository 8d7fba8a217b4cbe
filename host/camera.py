"""The depth-camera seam: a world-frame point cloud, its time stamp and extrinsics.

    with open_camera(endpoints, cell) as camera:
        shot = camera.capture()          # CloudCapture: points (N, 3) world frame, m
        shot.points, shot.stamp, shot.world_M_camera

Backends (the endpoints file's `camera_kind` picks one):

- "sim": the simulator's camera, served on the endpoint `rpgrip sim` writes
  (`camera_endpoint`, 'unix:/path/camera.sock'), with its depth noise and
  extrinsic (hand-eye) error. Wire: newline-delimited JSON (`json_channel`),
  protocol `CAMERA_PROTOCOL_VERSION`:

      {"op": "info"}    -> {"protocol": 1, "intrinsics": {...}, "world_M_camera": pose}
      {"op": "capture"} -> {"points": N, "data": base64 of N x 3 little-endian
                            float64 (C order), "stamp": s (the simulator's clock),
                            "world_M_camera": pose}

  Each capture is a new image; failures are typed replies
  (`{"ok": false, "error": "CaptureFailed", "message": ...}`).
- "realsense": an Intel RealSense depth camera through `pyrealsense2`
  (`pip install pyrealsense2`); points are taken to the world with the cell
  file's camera extrinsics. Without the package or a camera, opening it raises
  `CameraUnavailable` saying what to install or connect.

Every capture is fresh: a camera that cannot give a new image raises, it never
hands back the last one. Non-finite points (no depth) are dropped.
"""

from __future__ import annotations

import base64
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from rpgrip.host.cell import Cell, Pose
from rpgrip.host.errors import DeviceNotConnected, ProtocolError, RpgripError, VersionMismatch
from rpgrip.host.json_channel import JsonChannel, parse_endpoint

FloatArray = NDArray[np.float64]

CAMERA_PROTOCOL_VERSION = 1
CAMERA_LABEL = "camera endpoint"
CAMERA_KINDS = ("sim", "realsense")


class CameraError(RpgripError):
    """The camera gave no usable image (a capture failed, a bad reply)."""


class CameraUnavailable(CameraError, DeviceNotConnected):
    """No camera to open: a package is missing or no device is connected; the
    message says which and what to do."""


@dataclass(frozen=True)
class CloudCapture:
    """One depth image as a world-frame cloud: `points` (N, 3) float64, finite;
    `stamp` the camera's clock at the capture (s); `world_M_camera` the
    extrinsics the points were taken to the world with; `received` the host's
    monotonic clock when the cloud arrived."""

    points: FloatArray
    stamp: float
    world_M_camera: Pose
    received: float

    @property
    def camera_position(self) -> FloatArray:
        return np.asarray(self.world_M_camera.position, dtype=np.float64)


class DepthCamera(Protocol):
    """What the grasp sequence needs of a camera."""

    def capture(self) -> CloudCapture: ...

    def close(self) -> None: ...


def _pose(d: Any) -> Pose:
    p, q = d["position"], d["quaternion"]
    return Pose((float(p[0]), float(p[1]), float(p[2])),
                (float(q[0]), float(q[1]), float(q[2]), float(q[3])))  # fmt: skip


class SimCamera:
    """The simulator's camera over its endpoint ('unix:/path/camera.sock')."""

    def __init__(self, endpoint: str, *, timeout: float = 30.0) -> None:
        self.endpoint = endpoint
        self.timeout = timeout
        self._channel = JsonChannel.open(
            parse_endpoint(endpoint, CAMERA_LABEL), timeout, CAMERA_LABEL
        )
        try:
            info = self._request("info")
            if info.get("protocol") != CAMERA_PROTOCOL_VERSION:
                raise VersionMismatch(
                    f"camera endpoint speaks protocol {info.get('protocol')!r}, "
                    f"this SDK {CAMERA_PROTOCOL_VERSION}"
                )
            self.intrinsics: dict[str, Any] = dict(info["intrinsics"])
            self.world_M_camera = _pose(info["world_M_camera"])
        except (KeyError, TypeError, ValueError) as exc:
            self.close()
            raise ProtocolError(f"camera endpoint: bad info reply ({exc!r})") from None
        except BaseException:
            self.close()
            raise

    def _request(self, op: str) -> dict[str, Any]:
        reply = self._channel.request({"op": op}, self.timeout)
        if reply.get("ok") is not True:
            kind = str(reply.get("error", "ProtocolError"))
            message = f"camera endpoint: {reply.get('message', 'no message')}"
            raise CameraError(message) if kind == "CaptureFailed" else ProtocolError(message)
        return reply

    def capture(self) -> CloudCapture:
        reply = self._request("capture")
        try:
            n = int(reply["points"])
            raw = base64.b64decode(reply["data"], validate=True)
            pts = np.frombuffer(raw, dtype="<f8").astype(np.float64)
            if pts.size != 3 * n:
                raise ValueError(f"{pts.size} values for {n} points")
            pose = _pose(reply["world_M_camera"])
            stamp = float(reply["stamp"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"camera endpoint: bad capture reply ({exc!r})") from None
        pts = pts.reshape(n, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        return CloudCapture(np.ascontiguousarray(pts), stamp, pose, time.monotonic())

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> SimCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RealSenseCamera:
    """An Intel RealSense depth camera (pyrealsense2), its cloud taken to the world
    with the cell's extrinsics. `serial` picks one camera of several."""

    def __init__(self, cell: Cell, serial: str | None = None, *, timeout: float = 5.0) -> None:
        try:
            import pyrealsense2 as rs  # type: ignore[import-not-found,unused-ignore]
        except ImportError:
            raise CameraUnavailable(
                "the RealSense backend needs pyrealsense2: `pip install pyrealsense2` "
                "(Intel's wheel for x86-64 and arm64 Linux), then connect the camera by USB 3"
            ) from None
        self._rs = rs
        devices = list(rs.context().query_devices())
        if not devices:
            raise CameraUnavailable(
                "no RealSense camera found: connect it to a USB 3 port (check `rs-enumerate-"
                "devices` or `lsusb` for 8086:0b3a / 0b07), or set camera_kind in the "
                "endpoints file to the camera you have"
            )
        self.world_M_camera = cell.camera.pose
        self.timeout = timeout
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.depth, rs.format.z16, 30)
        self._pipeline = rs.pipeline()
        try:
            self._pipeline.start(config)
        except RuntimeError as exc:
            raise CameraUnavailable(f"RealSense camera would not start: {exc}") from None
        self._pc = rs.pointcloud()

    def capture(self) -> CloudCapture:
        try:
            frames = self._pipeline.wait_for_frames(int(self.timeout * 1000))
        except RuntimeError as exc:
            raise CameraError(f"RealSense: no new frame within {self.timeout} s ({exc})") from None
        depth = frames.get_depth_frame()
        if not depth:
            raise CameraError("RealSense: the frame set has no depth image")
        verts = np.asanyarray(self._pc.calculate(depth).get_vertices())
        pts = verts.view(np.float32).reshape(-1, 3).astype(np.float64)
        pts = pts[np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)]  # z = 0: no depth there
        m = self.world_M_camera.matrix
        world = pts @ m[:3, :3].T + m[:3, 3]
        stamp = float(depth.get_timestamp()) / 1000.0  # the camera's clock, ms
        return CloudCapture(np.ascontiguousarray(world), stamp, self.world_M_camera,
                            time.monotonic())  # fmt: skip

    def close(self) -> None:
        self._pipeline.stop()

    def __enter__(self) -> RealSenseCamera:
        return self

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def open_camera(kind: str, endpoint: str | None, cell: Cell) -> DepthCamera:
    """The camera an endpoints file names: `kind` "sim" (at `endpoint`) or
    "realsense" (`endpoint`: its serial number, or None for the only one)."""
    if kind == "sim":
        if not endpoint:
            raise CameraUnavailable(
                "camera_kind 'sim' needs a camera_endpoint (does `rpgrip sim --endpoints` "
                "run with a scene that has the camera?)"
            )
        return SimCamera(endpoint)
    if kind == "realsense":
        return RealSenseCamera(cell, serial=endpoint or None)
    raise CameraUnavailable(f"no camera backend {kind!r}: use one of {', '.join(CAMERA_KINDS)}")


__all__ = [
    "CAMERA_KINDS",
    "CAMERA_PROTOCOL_VERSION",
    "CameraError",
    "CameraUnavailable",
    "CloudCapture",
    "DepthCamera",
    "RealSenseCamera",
    "SimCamera",
    "open_camera",
]
