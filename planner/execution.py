"""Executing a planned grasp with the host SDK: the same code on the cell or in
the simulator (it talks only to an `Arm`, a `Gripper` and a point cloud).

The steps of one grasp (paper section V.B):

1. `capture_object_cloud`: the arm out of the camera's view (`CAPTURE_Q`), the
   single-view cloud cropped to the workspace above the table; the box round it
   (`object_obstacle`) becomes the arm's target (`Arm.set_target`), which every
   transit then avoids;
2. (planning: `rpgrip.planner.model.plan_grasps`);
3. `choose_grasp`: the first ranked candidate the arm can reach, collision-free,
   both at the grasp and at its pre-grasp, with the open hand at the grasp's
   RP setting;
4. RP reconfiguration against the fixture when the current RP angles are off
   (`rpgrip.planner.reconfiguration_executor`);
5. `approach_open` (OMPL + Ruckig to the pre-grasp, a straight line onto the
   grasp), then `grip` (the learned motor command; the RP joints must latch):
   together `approach_and_grip`;
6. `lift`: 10 cm straight up with the gripper holding (the SDK refuses to lift
   with an unlocked RP joint).

Failures raise `GraspExecutionError` with a `stage` the benchmark reports.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rpgrip.host.arm_model import IKFailed
from rpgrip.host.cell import Obstacle, Pose, default_cell
from rpgrip.host.errors import RpgripError
from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import Arm, ExecutionFailed, PlanningFailed
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import GRASP_FRAME, N_JOINTS, N_RP
from rpgrip.host.tendon_drive import MotionTimeout, ServoClockStalled
from rpgrip.planner.errors import EmptyCloudError, PlannerError

FloatArray = NDArray[np.float64]

# The default cell's (`rpgrip.host.cell`): the arm joints leaning back, out of
# the depth camera's view of the workspace; where objects can be, in the world
# frame (m): the workspace above the table top, clear of the fixture and the cage.
CAPTURE_Q: tuple[float, ...] = default_cell().arm.named("capture")
WORKSPACE_BOX: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    default_cell().workspace.box
)
MIN_OBJECT_POINTS = 50
SUPPORT_MARGIN = 0.08  # m around the object's footprint: as far as the fingers reach out
SUPPORT_SPACING = 0.005  # m
PREGRASP_OFFSET = 0.10  # m back along the palm normal
TARGET_MARGIN = 0.01  # m round the object's cloud that the arm's transits keep clear
LIFT_HEIGHT = 0.12  # m; a trial counts 10 cm, the margin covers sagging in the grip


class GraspExecutionError(RpgripError):
    """A grasp could not be executed; `stage` says where (for the failure table)."""

    def __init__(self, message: str, stage: str) -> None:
        super().__init__(message)
        self.stage = stage


def capture_object_cloud(
    points: ArrayLike,
    box: tuple[Sequence[float], Sequence[float]] = WORKSPACE_BOX,
    min_points: int = MIN_OBJECT_POINTS,
) -> FloatArray:
    """The points of a world-frame cloud inside the workspace box (the table top,
    the fixture, the cage and the robot fall outside). Non-finite points (no
    depth) are dropped; EmptyCloudError if fewer than `min_points` are left."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = np.asarray(box[0], dtype=float), np.asarray(box[1], dtype=float)
    finite = np.isfinite(pts).all(axis=1)
    inside = np.zeros(len(pts), dtype=bool)
    inside[finite] = ((pts[finite] >= lo) & (pts[finite] <= hi)).all(axis=1)
    out = pts[inside]
    if out.shape[0] < min_points:
        raise EmptyCloudError(
            f"only {out.shape[0]} cloud points inside the workspace box {lo}..{hi}: "
            "no object in view (is the arm in the way, or the camera off?)"
        )
    return out


def support_patch(
    points: ArrayLike,
    object_cloud: ArrayLike,
    *,
    margin: float = SUPPORT_MARGIN,
    spacing: float = SUPPORT_SPACING,
    band: float = 0.004,
    table_top_z: float | None = None,
) -> FloatArray:
    """The table top around an object: cloud points within `band` of the table
    plane and `margin` of the object's footprint, thinned to one per
    `spacing` cell. The planner's collision term uses it (fingers must stay out
    of the table; `table_top_z`: the cell's, default the default cell's); empty
    if the camera saw no table there."""
    z0 = default_cell().table_top_z if table_top_z is None else table_top_z
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    obj = np.asarray(object_cloud, dtype=np.float64).reshape(-1, 3)
    lo, hi = obj[:, :2].min(axis=0) - margin, obj[:, :2].max(axis=0) + margin
    ok = np.isfinite(pts).all(axis=1)
    pts = pts[ok]
    keep = (np.abs(pts[:, 2] - z0) <= band) & ((pts[:, :2] >= lo) & (pts[:, :2] <= hi)).all(axis=1)
    patch = pts[keep]
    if patch.size == 0:
        return np.zeros((0, 3))
    _, first = np.unique(np.floor(patch / spacing).astype(np.int64), axis=0, return_index=True)
    return np.asarray(patch[np.sort(first)])


def object_obstacle(
    object_cloud: ArrayLike,
    margin: float = TARGET_MARGIN,
    name: str = "target",
    table_top_z: float | None = None,
) -> Obstacle:
    """The object about to be grasped as an obstacle for the arm's transits: the
    box round its cloud, grown by `margin` (its unseen back, the cloud's noise)
    and reaching down to the table top."""
    pts = np.asarray(object_cloud, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if pts.shape[0] == 0:
        raise EmptyCloudError("no finite object points to build the target obstacle from")
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    lo[2] = min(lo[2], default_cell().table_top_z if table_top_z is None else table_top_z)
    size, mid = hi - lo, (lo + hi) / 2
    return Obstacle(
        name,
        "box",
        (float(size[0]), float(size[1]), float(size[2])),
        Pose((float(mid[0]), float(mid[1]), float(mid[2]))),
    )


def grip_command(
    gripper: Gripper, effort: float, travel: float = 1.0, *, balanced: bool = True
) -> MotorCommand:
    """Wind each tendon `travel` (0..1) of its full travel, the fingers pulling at
    `effort` (0..1) of their current limit and the thumb, `balanced`, against them
    at the RP joints' present setting (`Gripper.grip_currents`): what an operator
    sets when teaching a grip."""
    if not (0.0 < effort <= 1.0 and 0.0 < travel <= 1.0):
        raise ValueError(f"effort and travel must be in (0, 1], got {effort}, {travel}")
    tendons = gripper.drive.config.tendons
    return MotorCommand(
        travel_m={t.finger: travel * t.travel_rad * t.pulley_radius_m for t in tendons},
        current_a=gripper.grip_currents(effort, balanced=balanced),
    )


def open_hand(h_c: ArrayLike) -> FloatArray:
    """The open hand at the RP setting of `h_c`: flexion joints at zero."""
    hc = np.asarray(h_c, dtype=np.float64).reshape(-1)
    if hc.shape != (N_JOINTS,):
        raise ValueError(f"h_c must have {N_JOINTS} values, got {hc.shape}")
    out = np.zeros(N_JOINTS)
    out[:N_RP] = hc[:N_RP]
    return out


def pregrasp_pose(h_w: ArrayLike, offset: float = PREGRASP_OFFSET) -> FloatArray:
    """`offset` back along the palm normal (the palm frame's -z)."""
    pose = np.array(h_w, dtype=np.float64)
    pose[:3, 3] -= offset * pose[:3, 2]
    return pose


def lifted_pose(h_w: ArrayLike, height: float = LIFT_HEIGHT) -> FloatArray:
    """The same palm orientation, `height` straight up in the world."""
    pose = np.array(h_w, dtype=np.float64)
    pose[2, 3] += height
    return pose


@dataclass(frozen=True)
class Reachability:
    """The grasp pose to execute (raised by `lift` from the planned one, if that was
    needed to clear the table) and the arm joints for it and its pre-grasp."""

    pose: FloatArray
    lift: float
    q_pregrasp: FloatArray
    q_grasp: FloatArray


# Raise a planned grasp this much at most to clear the table with the open hand:
# the planner knows the table only from the cloud, a few millimetres off.
CLEARANCE_LIFTS = (0.0, 0.003, 0.006, 0.010, 0.015)


def reachable(arm: Arm, h_w: ArrayLike, h_c: ArrayLike) -> Reachability:
    """The grasp (raised by up to 15 mm if the open hand would touch the table)
    and its pre-grasp, reachable collision-free with the open hand at the grasp's
    RP setting; PlanningFailed (reason 'ik') if not."""
    arm.set_hand(open_hand(h_c))
    planned = np.asarray(h_w, dtype=np.float64)
    last: PlanningFailed | None = None
    for lift in CLEARANCE_LIFTS:
        pose = planned.copy()
        pose[2, 3] += lift
        try:
            q_pre = arm.solve_ik(pregrasp_pose(pose))
            q_grasp = arm.model.ik(
                pose, GRASP_FRAME, seed=q_pre, accept=arm.target_checker.is_valid, restarts=3
            )
        except PlanningFailed as exc:
            last = exc
            if _out_of_reach(exc.__cause__):
                break
            continue
        except IKFailed as exc:
            last = PlanningFailed(f"grasp pose: {exc}", "ik")
            if _out_of_reach(exc):
                break
            continue
        return Reachability(pose, lift, q_pre, q_grasp)
    assert last is not None
    raise last


def _out_of_reach(exc: BaseException | None) -> bool:
    """The IK's best position was further from the pose than any clearance lift
    moves it: a raised pose is out of reach too (the lifts clear the table, they
    do not bring a pose within reach), so trying them would only cost time
    (31 IK starts each, ~0.5 s)."""
    return isinstance(exc, IKFailed) and exc.residual > CLEARANCE_LIFTS[-1] + 0.005


def choose_grasp(arm: Arm, candidates: Sequence[object]) -> tuple[int, Reachability]:
    """Index of the first candidate (ranked best first; each with .h_w and .h_c)
    the arm can reach, and how; GraspExecutionError('no feasible grasp')."""
    reasons: list[str] = []
    for i, cand in enumerate(candidates):
        try:
            return i, reachable(arm, cand.h_w, cand.h_c)  # type: ignore[attr-defined]
        except PlanningFailed as exc:
            reasons.append(str(exc).split(";")[0])
    raise GraspExecutionError(
        f"none of the {len(candidates)} ranked grasps is reachable collision-free"
        + (f" (first: {reasons[0]})" if reasons else ""),
        "no feasible grasp",
    )


def approach_open(
    arm: Arm, h_w: ArrayLike, h_c: ArrayLike, *, offset: float = PREGRASP_OFFSET
) -> None:
    """Plan and move to the pre-grasp with the hand open at `h_c`'s RP setting,
    then the straight line onto the grasp pose `h_w`."""
    arm.set_hand(open_hand(h_c))
    try:
        arm.approach(np.asarray(h_w, dtype=float), offset)
    except (PlanningFailed, ExecutionFailed) as exc:
        raise GraspExecutionError(f"approach: {exc}", "approach failed") from exc


def grip(gripper: Gripper, motor: MotorCommand, *, timeout: float = 6.0) -> dict[int, str]:
    """Close with the learned motor command; the RP joints must latch. Returns
    the per-finger verdicts. Tendons that still move after `timeout` seconds of
    the servos' clock (fingers sliding on or round the object) are a grip that
    did not settle: an outcome of the grasp, not a device fault."""
    try:
        verdict = gripper.grasp(motor, timeout=timeout)
    except ServoClockStalled:
        raise
    except MotionTimeout as exc:
        raise GraspExecutionError(f"grip: {exc}", "grip not settled") from exc
    locked = gripper.rp_locked
    if not all(locked.values()):
        raise GraspExecutionError(
            f"RP joints not latched after the grip: {locked} (verdict {verdict})",
            "RP not locked",
        )
    return verdict


def approach_and_grip(
    arm: Arm,
    gripper: Gripper,
    h_w: ArrayLike,
    h_c: ArrayLike,
    motor: MotorCommand,
    *,
    offset: float = PREGRASP_OFFSET,
    grip_timeout: float = 6.0,
) -> dict[int, str]:
    """`approach_open`, then `grip`. Returns the per-finger verdicts."""
    approach_open(arm, h_w, h_c, offset=offset)
    return grip(gripper, motor, timeout=grip_timeout)


@contextlib.contextmanager
def lifted(arm: Arm, gripper: Gripper, height: float = LIFT_HEIGHT) -> Iterator[None]:
    """Straight up by `height` and stay there while the block runs, holding: the SDK
    refuses to lift with an unlatched RP joint and to unwind while holding."""
    pose = arm.model.frame_pose(GRASP_FRAME, arm.q)
    with gripper.holding():
        try:
            arm.move_line(lifted_pose(pose, height), into_target=True)
        except (PlanningFailed, ExecutionFailed) as exc:
            raise GraspExecutionError(f"lift: {exc}", "lift failed") from exc
        yield


__all__ = [
    "CAPTURE_Q",
    "LIFT_HEIGHT",
    "PREGRASP_OFFSET",
    "WORKSPACE_BOX",
    "GraspExecutionError",
    "PlannerError",
    "Reachability",
    "approach_and_grip",
    "approach_open",
    "capture_object_cloud",
    "choose_grasp",
    "grip",
    "grip_command",
    "lifted",
    "lifted_pose",
    "object_obstacle",
    "open_hand",
    "pregrasp_pose",
    "reachable",
    "support_patch",
]
