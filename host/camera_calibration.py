"""Checking the depth camera's extrinsics against the arm: the gripper, seen by the
camera, registered onto where the arm's kinematics put it.

    correction = calibrate_camera(cell.arm, cell.gripper, cell.camera, cell.cell)
    correction.save("camera_correction.json")
    camera = CorrectedCamera(cell.camera, CameraCorrection.load("camera_correction.json"))

Why: a cloud is taken to the world with the camera's extrinsics, and a hand-eye
calibration is only so good. 1 degree of it, at the cell's 0.64 m from the
workspace, moves every cloud 11 mm; with the 3 mm of position the simulator's
camera of seed 0 reports objects (5, 6, -8) mm from where they are. A grasp
learned in such a cloud places the hand that far off the object when the hand
comes from another side, and a kinaesthetically corrected one always does.

How: the arm knows where its hand is (its joints through the Pinocchio model, to
a fraction of a millimetre), and the hand's shape is known (the URDF's palm disc
and link boxes, from `rpgrip.host.spec`). The open hand is put at a few poses
over the workspace (`calibration_poses`), a cloud is captured at each, and the
rigid correction world_M_reported that takes the seen hand onto its model is
found by trimmed point-to-point ICP over all poses at once (`register`). Points
behind the palm's back face (the arm's flange and wrist) are left out; the back
face itself pins the hand along its axis, which the fingers and the disc's side
leave free.

`CorrectedCamera` applies the correction to every capture, its points and its
extrinsics, whatever the backend. A correction that is large (more than
`MAX_SHIFT`, `MAX_TURN`), fits badly (`MAX_RMS`) or rests on too few points
(`MIN_POINTS` per pose) is refused with `CameraCalibrationError`: the camera has
moved, or the hand was not where the arm said, and the extrinsics need a proper
calibration.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rpgrip.host.arm_model import ArmModel
from rpgrip.host.camera import CloudCapture, DepthCamera
from rpgrip.host.cell import Cell, Pose
from rpgrip.host.errors import RpgripError
from rpgrip.host.files import FileFormatError, read_json, write_json_atomic
from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import Arm, ExecutionFailed, PlanningFailed
from rpgrip.host.spec import (
    DEFAULT_SPEC,
    N_FINGERS,
    N_FLEXION,
    PALM_LINK,
    GripperSpec,
    finger_link_name,
)

FloatArray = NDArray[np.float64]

FILE_KIND = "rpgrip-camera-correction"
FILE_VERSION = 1
SURFACE_SPACING = 0.002  # m between the model's surface samples
MIN_POINTS = 200  # seen hand points per pose
MIN_POSES = 3  # reached calibration poses, one with the palm up
MAX_RMS = 0.003  # m: the seen hand's residual after the fit (depth noise ~1 mm)
MAX_SHIFT = 0.05  # m: a larger correction is a camera that moved, not a residual
MAX_TURN = np.radians(5.0)
HAND_HEIGHT = 0.25  # m, palm above the workspace centre at the calibration poses
_CROP = 0.03  # m: seen points this close to the hand's model take part (before the fit)
# m: seen points at most this far behind the palm's back face are kept (the back
# face pins the hand along its axis, the flange above it is left out)
_BEHIND_PALM = 0.003


class CameraCalibrationError(RpgripError):
    """The camera's extrinsics could not be checked, or are too far off to correct."""


class RegistrationError(RpgripError):
    """Seen points cannot be registered onto a model: too few of them lie near it."""


@dataclass(frozen=True)
class CameraCorrection:
    """world_M_reported: takes a point the camera reported in the world to where it
    is; with the fit's residual and what it rests on."""

    world_M_reported: FloatArray
    rms: float = float("nan")  # m
    points: int = 0
    poses: int = 0
    created: str = ""

    @staticmethod
    def identity() -> CameraCorrection:
        return CameraCorrection(np.eye(4))

    @property
    def shift(self) -> float:
        """m, the correction's translation."""
        return float(np.linalg.norm(self.world_M_reported[:3, 3]))

    @property
    def turn(self) -> float:
        """rad, the correction's rotation."""
        return float(Rotation.from_matrix(self.world_M_reported[:3, :3]).magnitude())

    def apply(self, points: ArrayLike) -> FloatArray:
        """Reported world points (..., 3) -> corrected."""
        p = np.asarray(points, dtype=np.float64)
        t = self.world_M_reported
        return np.asarray(p @ t[:3, :3].T + t[:3, 3])

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": FILE_KIND,
            "version": FILE_VERSION,
            "world_M_reported": self.world_M_reported.tolist(),
            "rms_m": self.rms,
            "points": self.points,
            "poses": self.poses,
            "created": self.created,
        }

    def save(self, path: str | Path) -> Path:
        return write_json_atomic(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> CameraCorrection:
        data = read_json(path, FILE_KIND, FILE_VERSION)
        try:
            t = np.array(data["world_M_reported"], dtype=np.float64)
            rms = float(data.get("rms_m", float("nan")))
            points, poses = int(data.get("points", 0)), int(data.get("poses", 0))
        except (KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(f"{path}: not a camera correction ({exc})") from exc
        _check_rigid(t, FileFormatError, f"{path}: world_M_reported")
        return cls(t, rms, points, poses, str(data.get("created", "")))


def _check_rigid(t: FloatArray, error: type[Exception], what: str) -> None:
    ok = t.shape == (4, 4) and bool(np.isfinite(t).all())
    if ok:
        r = t[:3, :3]
        ok = (
            np.abs(r.T @ r - np.eye(3)).max() < 1e-6
            and np.linalg.det(r) > 0
            and np.abs(t[3] - [0.0, 0.0, 0.0, 1.0]).max() == 0.0
        )
    if not ok:
        raise error(f"{what} is not a rigid 4x4 transform")


class CorrectedCamera:
    """A `DepthCamera` whose captures are corrected by a `CameraCorrection`."""

    def __init__(self, camera: DepthCamera, correction: CameraCorrection) -> None:
        self.camera, self.correction = camera, correction

    def capture(self) -> CloudCapture:
        shot = self.camera.capture()
        extrinsics = Pose.from_matrix(self.correction.world_M_reported @ shot.world_M_camera.matrix)
        return CloudCapture(
            self.correction.apply(shot.points), shot.stamp, extrinsics, shot.received
        )

    def close(self) -> None:
        self.camera.close()


# --- the hand's model ------------------------------------------------------------------


def _box_surface(size: ArrayLike, spacing: float) -> FloatArray:
    """Points on the faces of a box centred at the origin, (N, 3)."""
    h = np.asarray(size, dtype=np.float64) / 2
    out = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        gu = np.linspace(-h[u], h[u], max(2, int(np.ceil(2 * h[u] / spacing)) + 1))
        gv = np.linspace(-h[v], h[v], max(2, int(np.ceil(2 * h[v] / spacing)) + 1))
        mu, mv = np.meshgrid(gu, gv)
        for sign in (-1.0, 1.0):
            p = np.zeros((mu.size, 3))
            p[:, u], p[:, v], p[:, axis] = mu.ravel(), mv.ravel(), sign * h[axis]
            out.append(p)
    return np.concatenate(out)


def _disc_surface(radius: float, thickness: float, spacing: float) -> FloatArray:
    """The palm disc's side and faces (front z = 0, back z = -thickness), palm frame."""
    n = max(8, int(np.ceil(2 * np.pi * radius / spacing)))
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    z = np.linspace(-thickness, 0.0, max(2, int(np.ceil(thickness / spacing)) + 1))
    t, zz = np.meshgrid(th, z)
    side = np.c_[radius * np.cos(t.ravel()), radius * np.sin(t.ravel()), zz.ravel()]
    g = np.arange(-radius, radius + spacing, spacing)
    gx, gy = np.meshgrid(g, g)
    keep = gx**2 + gy**2 <= radius**2
    face = np.c_[gx[keep], gy[keep], np.zeros(int(keep.sum()))]
    return np.concatenate([side, face, face - [0.0, 0.0, thickness]])


def hand_surface(
    model: ArmModel,
    q: ArrayLike,
    h_c: ArrayLike,
    *,
    spec: GripperSpec = DEFAULT_SPEC,
    spacing: float = SURFACE_SPACING,
) -> FloatArray:
    """The gripper's surface (palm disc, every link box) in the world at arm joints
    q (7,) and gripper joints h_c (14,), (N, 3)."""
    poses = model.link_poses(q, h_c)
    body = spec.body
    disc = _disc_surface(body.palm_body_radius, body.palm_thickness, spacing)
    parts = [_transform(poses[PALM_LINK], disc)]
    section = (body.link_thickness, body.link_width)
    for m in range(N_FINGERS):
        for k in range(N_FLEXION + 1):
            length = spec.link_lengths[k]
            box = _box_surface((*section, length), spacing) + np.array([0.0, 0.0, length / 2])
            parts.append(_transform(poses[finger_link_name(m, k)], box))
    return np.concatenate(parts)


def _transform(t: FloatArray, p: FloatArray) -> FloatArray:
    return np.asarray(p @ t[:3, :3].T + t[:3, 3])


# --- the fit ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Registration:
    """The rigid transform taking seen points onto the model, and how well."""

    transform: FloatArray  # 4x4
    rms: float  # m, over the inliers of the last step
    inliers: int
    iterations: int


def _kabsch(a: FloatArray, b: FloatArray) -> FloatArray:
    """The rigid transform (4x4) minimising sum |T a - b|^2."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, cb - r @ ca
    return out


def register(
    seen: Sequence[FloatArray],
    models: Sequence[FloatArray],
    *,
    iterations: int = 60,
    start_gate: float = _CROP,
    min_gate: float = 0.002,
    tolerance: float = 1e-6,
) -> Registration:
    """One rigid transform taking each seen cloud (M_k, 3) onto its model (N_k, 3)
    (point to point, nearest model point): every step pairs each seen point with
    its nearest model point, keeps the pairs closer than the gate (from
    `start_gate`, then 3x the median distance, at least `min_gate`: outliers and
    other bodies drop out) and solves for the transform of all of them at once."""
    if len(seen) != len(models) or not seen:
        raise RegistrationError("register needs one model per seen cloud")
    trees = [cKDTree(m) for m in models]
    t = np.eye(4)
    gate = start_gate
    rms, inliers, steps = float("inf"), 0, 0
    for steps in range(1, iterations + 1):  # noqa: B007 (the count is reported)
        src, dst, dist = [], [], []
        for s, tree, m in zip(seen, trees, models, strict=True):
            moved = _transform(t, s)
            d, idx = tree.query(moved, distance_upper_bound=gate)
            keep = np.isfinite(d)
            src.append(moved[keep])
            dst.append(m[idx[keep]])
            dist.append(d[keep])
        a, b, d_all = np.concatenate(src), np.concatenate(dst), np.concatenate(dist)
        if a.shape[0] < 3:
            raise RegistrationError(
                f"only {a.shape[0]} seen points lie within {gate * 1e3:.0f} mm of the model"
            )
        rms, inliers = float(np.sqrt(np.mean(d_all**2))), int(a.shape[0])
        step = _kabsch(a, b)
        t = step @ t
        gate = max(min_gate, 3.0 * float(np.median(d_all)))
        if (
            np.linalg.norm(step[:3, 3]) < tolerance
            and Rotation.from_matrix(step[:3, :3]).magnitude() < tolerance
        ):
            break
    return Registration(t, rms, inliers, steps)


# --- the procedure ---------------------------------------------------------------------


def calibration_poses(cell: Cell, height: float = HAND_HEIGHT) -> list[FloatArray]:
    """Palm poses (grasp frame, world) for the check, `height` over the workspace
    centre: the open hand pointing down, and turned 60 deg about the vertical 5 cm
    aside (the camera sees the disc's side and the fingers: they pin the hand
    across its axis), and the palm turned up towards the camera, 15 deg either
    side of facing it, turned 0 and 90 deg about its normal (the palm's face and
    the finger pads: along its axis). `calibrate_camera` skips those the arm
    cannot reach."""
    cx, cy = cell.workspace.centre
    centre = np.array([cx, cy, cell.support.top_z + height])
    down = Rotation.from_euler("x", 180, degrees=True)
    out = []
    for dx, yaw in ((0.0, 0.0), (0.05, 60.0)):
        pose = np.eye(4)
        pose[:3, :3] = (Rotation.from_euler("z", yaw, degrees=True) * down).as_matrix()
        pose[:3, 3] = centre + np.array([dx, 0.0, 0.0])
        out.append(pose)
    to_camera = np.asarray(cell.camera.eye, dtype=np.float64) - centre
    level = np.array([to_camera[0], to_camera[1], 0.0]) / np.linalg.norm(to_camera[:2])
    facing = np.degrees(np.arctan2(to_camera[2], np.linalg.norm(to_camera[:2])))
    for up in (facing - 15.0, facing + 15.0):  # deg above the horizontal
        normal = np.cos(np.radians(up)) * level + [0.0, 0.0, np.sin(np.radians(up))]
        across = np.cross([0.0, 0.0, 1.0], normal)
        across /= np.linalg.norm(across)
        for roll in (0.0, 90.0):
            x = Rotation.from_rotvec(np.radians(roll) * normal).apply(across)
            pose = np.eye(4)
            pose[:3, :3] = np.column_stack([x, np.cross(normal, x), normal])
            pose[:3, 3] = centre
            out.append(pose)
    return out


def crop_to_hand(
    points: FloatArray, model: FloatArray, palm: FloatArray, spec: GripperSpec
) -> FloatArray:
    """The seen points near the hand's model, and not behind the palm's back face
    (the flange and the wrist)."""
    near = cKDTree(model).query(points, distance_upper_bound=_CROP)[0] < _CROP
    local_z = (points - palm[:3, 3]) @ palm[:3, 2]
    return np.asarray(points[near & (local_z > -spec.body.palm_thickness - _BEHIND_PALM)])


def calibrate_camera(
    arm: Arm,
    gripper: Gripper,
    camera: DepthCamera,
    cell: Cell,
    *,
    poses: Sequence[FloatArray] | None = None,
    spec: GripperSpec = DEFAULT_SPEC,
) -> CameraCorrection:
    """Put the open hand at `poses` (default `calibration_poses`), capture at each,
    and fit the correction that takes the seen hand onto its model; refused
    (CameraCalibrationError) if it is too large, fits badly or sees too little."""
    gripper.open()
    arm.set_hand(gripper.joint_state().h_c)  # the open hand the arm carries
    seen, models, facing, skipped = [], [], 0, []
    for pose in poses if poses is not None else calibration_poses(cell):
        try:
            arm.move_to(pose)
        except (PlanningFailed, ExecutionFailed) as exc:
            skipped.append(str(exc))
            continue
        facing += int(pose[2, 2] > 0)
        h_c = gripper.joint_state().h_c
        q = arm.q
        shot = camera.capture()
        model = hand_surface(arm.model, q, h_c, spec=spec)
        palm = arm.model.frame_pose(PALM_LINK, q, h_c)
        pts = crop_to_hand(shot.points, model, palm, spec)
        if pts.shape[0] < MIN_POINTS:
            raise CameraCalibrationError(
                f"the camera sees {pts.shape[0]} points of the hand at a calibration pose "
                f"(at least {MIN_POINTS} needed): is the hand in view, the camera on?"
            )
        seen.append(pts)
        models.append(model)
    if len(seen) < MIN_POSES or not facing:
        raise CameraCalibrationError(
            f"the arm reached {len(seen)} of the calibration poses, {facing} of them with the "
            f"palm up (at least {MIN_POSES}, one up, needed; " + "; ".join(skipped[:2]) + ")"
        )
    try:
        fit = register(seen, models)
    except RegistrationError as exc:
        raise CameraCalibrationError(
            f"the seen hand does not fit its model ({exc}): the hand is not where the camera "
            "looks, or the extrinsics are far off"
        ) from exc
    out = CameraCorrection(fit.transform, fit.rms, fit.inliers, len(seen),
                           time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))  # fmt: skip
    if fit.rms > MAX_RMS:
        raise CameraCalibrationError(
            f"the seen hand fits its model to {fit.rms * 1e3:.1f} mm rms (at most "
            f"{MAX_RMS * 1e3:.0f} mm): the camera's extrinsics need a full calibration"
        )
    if out.shift > MAX_SHIFT or out.turn > MAX_TURN:
        raise CameraCalibrationError(
            f"the camera is {out.shift * 1e3:.0f} mm and {np.degrees(out.turn):.1f} deg off its "
            "extrinsics: it has moved; calibrate it again"
        )
    return out


__all__ = [
    "CameraCalibrationError",
    "CameraCorrection",
    "CorrectedCamera",
    "Registration",
    "RegistrationError",
    "calibrate_camera",
    "calibration_poses",
    "hand_surface",
    "register",
]
