"""Demonstration records: what one kinaesthetic demonstration of a grasp leaves.

A `Demonstration` holds the single-view point cloud of the training object (N,3,
world frame) and the camera position, the wrist pose h_w (4x4, the palm frame in
the world), the estimated configuration h_c (14,), the motor command of the grip
(`rpgrip.host.tendon_drive.MotorCommand`: tendon travel in m and current in A per
tendon), the training object's name and the gripper spec's name.

On disk: one .npz (arrays, no pickles) with a JSON metadata string inside (kind,
format version, gripper, object, camera, motor command), written to a temporary
file next to the target, fsynced and renamed over it, so a crash never leaves a
half-written demonstration. Loading a missing, corrupt, other-kind, other-version
or other-gripper file raises `DemonstrationFileError` (or its subclass
`GripperMismatchError`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rpgrip.host.files import FileFormatError, read_npz, write_npz_atomic
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import DEFAULT_SPEC, N_JOINTS
from rpgrip.planner.errors import PlannerError

FloatArray = NDArray[np.float64]

DEMONSTRATION_KIND = "rpgrip-demonstration"
DEMONSTRATION_VERSION = 2  # 2: optional views (a cloud scanned from several sides)
READABLE_VERSIONS = (1, 2)


class DemonstrationError(PlannerError):
    """A demonstration record is invalid (shapes, non-finite values, bad pose)."""


class DemonstrationFileError(DemonstrationError):
    """A demonstration file is missing, corrupt, of another kind or version."""


class GripperMismatchError(DemonstrationFileError):
    """The demonstration was recorded with another gripper spec than the one asked for."""


def _check_motor(motor: MotorCommand) -> MotorCommand:
    try:
        travel = {int(k): float(v) for k, v in dict(motor.travel_m).items()}
        current = {int(k): float(v) for k, v in dict(motor.current_a).items()}
    except (TypeError, ValueError, AttributeError) as e:
        raise DemonstrationError(f"bad motor command {motor!r}: {e}") from e
    vals = list(travel.values()) + list(current.values())
    if not all(np.isfinite(vals)) or any(v < 0 for v in current.values()):
        raise DemonstrationError(
            "motor command travel must be finite and current finite and >= 0, got "
            f"{travel}, {current}"
        )
    return MotorCommand(travel_m=travel, current_a=current)


@dataclass(frozen=True)
class Demonstration:
    cloud: FloatArray  # (N, 3) world frame
    camera: FloatArray  # (3,)
    h_w: FloatArray  # (4, 4) palm pose in the world
    h_c: FloatArray  # (14,)
    motor: MotorCommand
    object_name: str
    gripper: str = DEFAULT_SPEC.name
    # A cloud merged from several views (a turntable scan): the view of each point
    # (N,) and each view's camera position (K, 3) in the cloud's frame, so normals
    # are oriented per view. None: one view, from `camera`.
    views: NDArray[np.intp] | None = None
    cameras: FloatArray | None = None

    def __post_init__(self) -> None:
        cloud = np.array(self.cloud, dtype=np.float64)
        cam = np.array(self.camera, dtype=np.float64).reshape(-1)
        hw = np.array(self.h_w, dtype=np.float64)
        hc = np.array(self.h_c, dtype=np.float64).reshape(-1)
        if cloud.ndim != 2 or cloud.shape[1] != 3 or cloud.shape[0] == 0:
            raise DemonstrationError(
                f"the cloud must be a non-empty (N, 3) array, got {cloud.shape}"
            )
        if not np.isfinite(cloud).all():
            raise DemonstrationError("the cloud holds NaN or infinite points")
        if cam.shape != (3,) or not np.isfinite(cam).all():
            raise DemonstrationError(f"the camera must be 3 finite numbers, got {cam.shape}")
        if hw.shape != (4, 4) or not np.isfinite(hw).all():
            raise DemonstrationError(f"h_w must be a finite 4x4 pose, got {hw.shape}")
        rot = hw[:3, :3]
        if not (
            np.allclose(rot.T @ rot, np.eye(3), atol=1e-6)
            and np.linalg.det(rot) > 0
            and np.allclose(hw[3], [0, 0, 0, 1])
        ):
            raise DemonstrationError("h_w is not a rigid transform (rotation + translation)")
        if hc.shape != (N_JOINTS,) or not np.isfinite(hc).all():
            raise DemonstrationError(f"h_c must be {N_JOINTS} finite numbers, got {hc.shape}")
        if not self.object_name or not isinstance(self.object_name, str):
            raise DemonstrationError("the training object needs a name")
        for name, arr in (("cloud", cloud), ("camera", cam), ("h_w", hw), ("h_c", hc)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if (self.views is None) != (self.cameras is None):
            raise DemonstrationError("views and cameras come together (or neither)")
        if self.views is not None and self.cameras is not None:
            raw_views = np.array(self.views).reshape(-1)
            cams = np.array(self.cameras, dtype=np.float64)
            if raw_views.shape != (cloud.shape[0],) or not np.issubdtype(
                raw_views.dtype, np.integer
            ):
                raise DemonstrationError(
                    f"views must be one integer per point, got {raw_views.shape}"
                )
            if cams.ndim != 2 or cams.shape[1] != 3 or not np.isfinite(cams).all():
                raise DemonstrationError(f"cameras must be finite (K, 3), got {cams.shape}")
            if raw_views.min() < 0 or raw_views.max() >= cams.shape[0]:
                raise DemonstrationError(f"view indices outside 0..{cams.shape[0] - 1}")
            views = raw_views.astype(np.intp)
            views.setflags(write=False)
            cams.setflags(write=False)
            object.__setattr__(self, "views", views)
            object.__setattr__(self, "cameras", cams)

    def first_views(self, n: int) -> Demonstration:
        """This demonstration with its cloud cut to its first `n` views (view 0 is
        the one the cell's camera took, as it sees a test object); one with no
        more views than that is returned as it is."""
        if n < 1:
            raise DemonstrationError(f"a demonstration keeps at least 1 view, got {n}")
        if self.views is None or self.cameras is None or n >= len(self.cameras):
            return self
        keep = self.views < n
        if not keep.any():
            raise DemonstrationError(f"the first {n} view(s) of {self.object_name} hold no point")
        return dataclasses.replace(
            self, cloud=self.cloud[keep], views=self.views[keep], cameras=self.cameras[:n]
        )

    def view_clouds(self) -> list[tuple[FloatArray, FloatArray]]:
        """(points, camera) per view: one pair for a single-view demonstration."""
        if self.views is None or self.cameras is None:
            return [(self.cloud, self.camera)]
        return [(self.cloud[self.views == k], self.cameras[k]) for k in range(len(self.cameras))
                if (self.views == k).any()]  # fmt: skip
        object.__setattr__(self, "motor", _check_motor(self.motor))

    def metadata(self) -> dict[str, Any]:
        return {
            "kind": DEMONSTRATION_KIND,
            "version": DEMONSTRATION_VERSION,
            "gripper": self.gripper,
            "object": self.object_name,
            "camera": [float(v) for v in self.camera],
            "motor": {
                "travel_m": {str(k): v for k, v in sorted(self.motor.travel_m.items())},
                "current_a": {str(k): v for k, v in sorted(self.motor.current_a.items())},
            },
        }

    def save(self, path: str | Path) -> Path:
        """Write atomically to `path` (.npz)."""
        arrays: dict[str, Any] = {"cloud": self.cloud, "h_w": self.h_w, "h_c": self.h_c}
        if self.views is not None and self.cameras is not None:
            arrays.update(views=self.views, cameras=self.cameras)
        try:
            return write_npz_atomic(path, self.metadata(), arrays)
        except OSError as e:
            raise DemonstrationFileError(f"cannot write demonstration {path}: {e}") from e

    @classmethod
    def load(cls, path: str | Path, *, gripper: str | None = DEFAULT_SPEC.name) -> Demonstration:
        """Read a file written by `save`. `gripper`: the spec name it must have been
        recorded with (None: any)."""
        p = Path(path)
        try:
            meta, data = read_npz(p, DEMONSTRATION_KIND, READABLE_VERSIONS, "demonstration",
                                  "record the demonstration again")  # fmt: skip
        except FileFormatError as e:
            raise DemonstrationFileError(str(e)) from e
        if gripper is not None and meta.get("gripper") != gripper:
            raise GripperMismatchError(
                f"{p}: recorded with gripper {meta.get('gripper')!r}, not {gripper!r}"
            )
        try:
            motor = MotorCommand(
                travel_m={int(k): float(v) for k, v in meta["motor"]["travel_m"].items()},
                current_a={int(k): float(v) for k, v in meta["motor"]["current_a"].items()},
            )
            return cls(
                cloud=data["cloud"],
                camera=np.asarray(meta["camera"], dtype=np.float64),
                h_w=data["h_w"],
                h_c=data["h_c"],
                motor=motor,
                object_name=str(meta["object"]),
                gripper=str(meta["gripper"]),
                views=data.get("views"),
                cameras=data.get("cameras"),
            )
        except DemonstrationError as e:
            raise DemonstrationFileError(f"{p}: invalid demonstration ({e})") from e
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise DemonstrationFileError(f"{p}: incomplete demonstration ({e!r})") from e
