"""The simulator's camera endpoint: the depth camera served as `rpgrip.host.camera`
specifies (protocol `CAMERA_PROTOCOL_VERSION`; the host's `SimCamera` is the client).

Each capture renders a new image in the world as it is between two physics
steps (depth noise drawn afresh, the fixed extrinsic error applied), so the
host side gets what a camera on the cell would give, through a socket.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from typing import Any

import numpy as np

from rpgrip.host.camera import CAMERA_PROTOCOL_VERSION
from rpgrip.host.cell import Pose
from rpgrip.sim.json_server import JsonLineServer

# (points (N, 3) world frame, the simulator's clock, the extrinsics used)
Capture = Callable[[], tuple[np.ndarray, float, Pose]]


class CameraServer(JsonLineServer):
    """Serves `capture()` and the camera's `intrinsics` on a UNIX socket."""

    def __init__(
        self, capture: Capture, intrinsics: dict[str, Any], pose: Pose, path: str | None = None
    ) -> None:
        self._capture = capture
        self._intrinsics = dict(intrinsics)
        self._pose = pose
        super().__init__("camera", path)

    def close(self) -> None:
        self.close_listener()

    def __enter__(self) -> CameraServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def handle_line(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            return _error(None, "ProtocolError", f"not JSON: {exc}")
        if not isinstance(req, dict):
            return _error(None, "ProtocolError", "a request must be a JSON object")
        rid, op = req.get("id"), req.get("op")
        if op == "info":
            return {
                "id": rid,
                "ok": True,
                "protocol": CAMERA_PROTOCOL_VERSION,
                "intrinsics": self._intrinsics,
                "world_M_camera": self._pose.to_dict(),
            }
        if op == "capture":
            try:
                points, stamp, pose = self._capture()
            except Exception as exc:  # a capture that failed is the client's answer
                return _error(rid, "CaptureFailed", f"{type(exc).__name__}: {exc}")
            pts = np.ascontiguousarray(points, dtype="<f8").reshape(-1, 3)
            return {
                "id": rid,
                "ok": True,
                "points": len(pts),
                "data": base64.b64encode(pts.tobytes()).decode("ascii"),
                "stamp": float(stamp),
                "world_M_camera": pose.to_dict(),
            }
        return _error(rid, "ProtocolError", f"unknown op {op!r}")


def _error(rid: Any, kind: str, message: str) -> dict[str, Any]:
    return {"id": rid, "ok": False, "error": kind, "message": message}
