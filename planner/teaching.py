"""Teaching a grasp by demonstration on a cell: the path from the operator's grip
to a demonstration file that `rpgrip learn` takes.

    with WorkCell.open("e.json", sensor_model=model) as cell:
        demo, record = teach(cell.arm, cell.gripper, cell.camera,
                             ConsoleOperator(effort=0.6, rp_deg=(30, 30)), cell=cell.cell)
        demo.save("demo.npz")

The steps (paper section V.A):

1. the arm to the cell's `capture` pose, out of the camera's view; the
   operator's scan of the object (`Operator.scan`: one view from the cell's
   camera, or more where the operator can turn the object on a turntable);
2. the hand opened; the operator sets the RP joints (`Operator.set_rp_joints`:
   by hand, as the joints turn freely while the tendons are slack);
3. the operator places the open hand round the object (`Operator.place_hand`:
   hand-guiding or jogging the arm);
4. the hand closes with the operator's motor command (`Operator.motor_command`);
5. recorded: h_c from the gripper's sensors through the sensor model, h_w from
   the arm's measured joints through the kinematics, the cloud, the command;
6. where the object was held: the grip moves a light object (by ground truth in
   the simulator the training marker 7-16 mm, the cups 3-4 mm), and a cloud
   scanned before the grip is then that far off the hand it is learned with.
   The camera looks again with the hand closed (`Operator.look`); the points
   that are not the hand (`rpgrip.host.camera_calibration.hand_surface`) are
   registered to the scan, and the scan is moved by what that finds
   (`follow_object`). A registration that sees too little of the object, fits
   badly or moves it implausibly far keeps the scan as it was (the record says
   why).

An `Operator` is the person. `ConsoleOperator` asks one at the terminal
(`rpgrip teach`); in the simulator a scripted operator plays the person through
this same function (`rpgrip record`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rpgrip.host.camera import CameraUnavailable, DepthCamera
from rpgrip.host.camera_calibration import RegistrationError, hand_surface, register
from rpgrip.host.cell import Cell, default_cell
from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import Arm
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import GRASP_FRAME
from rpgrip.planner.demonstration import Demonstration
from rpgrip.planner.errors import PlannerError
from rpgrip.planner.execution import capture_object_cloud, grip_command

FloatArray = NDArray[np.float64]

GRIP_TIMEOUT = 6.0  # s of the servos' clock for the taught grip to settle
RP_TOLERANCE_DEG = 5.0  # how close the RP joints an operator turned must read to what was asked
RP_TRIES = 3


class TeachingError(PlannerError):
    """A demonstration cannot be taught as given (RP joints not where asked)."""


OPEN_TIMEOUT = 5.0


@dataclass(frozen=True)
class Scan:
    """The operator's view(s) of the object: points (N, 3) world frame; with
    several views, the view of each point (N,) and each view's camera (K, 3)."""

    cloud: FloatArray
    camera: FloatArray
    views: NDArray[np.intp] | None = None
    cameras: FloatArray | None = None


class Operator(Protocol):
    """The person teaching: what they see, set and do."""

    def scan(self, camera: DepthCamera | None, cell: Cell) -> Scan: ...

    def set_rp_joints(self, gripper: Gripper) -> None: ...

    def place_hand(self, arm: Arm, gripper: Gripper) -> None: ...

    def motor_command(self, gripper: Gripper) -> MotorCommand: ...

    def look(self, camera: DepthCamera | None, cell: Cell) -> FloatArray | None:
        """One view of the workspace now (world frame), or None without a camera."""
        ...


def single_view(camera: DepthCamera | None, cell: Cell) -> Scan:
    """One capture of the cell's camera, cropped to the workspace."""
    if camera is None:
        raise CameraUnavailable("teaching needs the cell's camera: name it in the endpoints "
                                "(camera_kind)")  # fmt: skip
    shot = camera.capture()
    return Scan(capture_object_cloud(shot.points, cell.workspace.box), shot.camera_position)


@dataclass
class TeachingRecord:
    """How the taught grip went: each finger's verdict and each RP latch."""

    verdict: dict[int, str] = field(default_factory=dict)  # finger -> reached | stalled
    rp_locked: dict[int, bool] = field(default_factory=dict)
    cloud_points: int = 0
    # `follow_object`: how far the scan was moved to where the object was held
    # (its points on average, mm; its turn, deg; the motion, world frame), on how
    # many seen points, and why not if it was not
    followed_mm: float = 0.0
    followed_deg: float = 0.0
    followed: list[list[float]] = field(default_factory=lambda: np.eye(4).tolist())  # 4x4
    followed_points: int = 0
    followed_rms_mm: float = float("nan")
    not_followed: str = ""

    @property
    def touching(self) -> list[int]:
        """The fingers that stalled on something (empty: the hand closed on air)."""
        return sorted(f for f, v in self.verdict.items() if v == "stalled")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def teach(
    arm: Arm,
    gripper: Gripper,
    camera: DepthCamera | None,
    operator: Operator,
    *,
    cell: Cell | None = None,
    object_name: str = "",
) -> tuple[Demonstration, TeachingRecord]:
    """Record one demonstration as the module docstring says. The hand stays
    closed on the object when it returns (the caller lifts or opens it)."""
    cell = cell or default_cell()
    record = TeachingRecord()
    arm.move_to(np.asarray(cell.arm.named("capture")))
    scan = operator.scan(camera, cell)
    record.cloud_points = int(scan.cloud.shape[0])
    gripper.open(timeout=OPEN_TIMEOUT)
    operator.set_rp_joints(gripper)
    arm.set_hand(gripper.joint_state().h_c)  # the open hand the arm now carries
    operator.place_hand(arm, gripper)
    command = operator.motor_command(gripper)
    record.verdict = gripper.grasp(command, timeout=GRIP_TIMEOUT)
    record.rp_locked = dict(gripper.rp_locked)
    state = gripper.joint_state()
    q = arm.q
    h_w = arm.model.frame_pose(GRASP_FRAME, q, state.h_c)
    view = operator.look(camera, cell)
    if view is None:
        record.not_followed = "no camera to look again"
    else:
        view = capture_object_cloud(view, cell.workspace.box, min_points=0)
        scan = follow_object(scan, view, hand_surface(arm.model, q, state.h_c), record)
    demo = Demonstration(
        cloud=scan.cloud,
        camera=scan.camera if scan.cameras is None else scan.cameras[0],
        views=scan.views,
        cameras=scan.cameras,
        h_w=rigid(h_w),
        h_c=state.h_c,
        motor=command,
        object_name=object_name,
    )
    return demo, record


FOLLOW_MARGIN = 0.03  # m round the scan's box: where the held object can be seen
FOLLOW_GATE = 0.03  # m: the registration's first pairing distance
FOLLOW_HAND_CLEARANCE = 0.006  # m: seen points this close to the hand are the hand
FOLLOW_MIN_POINTS = 100
FOLLOW_MAX_RMS = 0.002  # m
FOLLOW_MAX_SHIFT = 0.03  # m, the scan's points on average: farther, it was pushed, not held


def follow_object(scan: Scan, view: FloatArray, hand: FloatArray, record: TeachingRecord) -> Scan:
    """The scan moved to where the object is in `view` (world points cropped to
    the workspace, the hand closed on it), found by registering the view's
    points that are near the scan and not the hand (`hand`: its surface, world)
    onto the scan; the scan as it was if that sees too little, fits badly or
    moves it too far (`record` says which, and how far it moved)."""
    pts = np.asarray(view, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo = scan.cloud.min(axis=0) - FOLLOW_MARGIN
    hi = scan.cloud.max(axis=0) + FOLLOW_MARGIN
    pts = pts[((pts >= lo) & (pts <= hi)).all(axis=1)]
    if pts.shape[0]:
        clear = cKDTree(hand).query(pts, distance_upper_bound=FOLLOW_HAND_CLEARANCE)[0]
        pts = pts[~np.isfinite(clear)]
    record.followed_points = int(pts.shape[0])
    if pts.shape[0] < FOLLOW_MIN_POINTS:
        record.not_followed = f"{pts.shape[0]} points of the held object seen"
        return scan
    try:
        fit = register([pts], [scan.cloud], start_gate=FOLLOW_GATE)
    except RegistrationError as exc:
        record.not_followed = str(exc)
        return scan
    back = np.linalg.inv(fit.transform)  # the scan onto the view: the object's motion
    # How far the scan's points move (a turn about an axis of symmetry, which no
    # view can see, moves them little).
    shift = float(np.linalg.norm(scan.cloud @ (back[:3, :3] - np.eye(3)).T + back[:3, 3],
                                 axis=1).mean())  # fmt: skip
    turn = float(Rotation.from_matrix(back[:3, :3]).magnitude())
    record.followed_rms_mm = fit.rms * 1e3
    if fit.rms > FOLLOW_MAX_RMS or shift > FOLLOW_MAX_SHIFT:
        record.not_followed = (
            f"the view fits the scan to {fit.rms * 1e3:.1f} mm rms, its points moved "
            f"{shift * 1e3:.0f} mm on average"
        )
        return scan
    record.followed_mm, record.followed_deg = shift * 1e3, float(np.degrees(turn))
    record.followed = back.tolist()

    def move(p: FloatArray) -> FloatArray:
        return np.asarray(p @ back[:3, :3].T + back[:3, 3])

    cameras = None if scan.cameras is None else move(scan.cameras)
    return Scan(move(scan.cloud), move(scan.camera), scan.views, cameras)


def rigid(t: FloatArray) -> FloatArray:
    """Re-orthonormalise a pose computed in floating point (FK products drift ~1e-12)."""
    out = np.array(t, dtype=float)
    u, _, vt = np.linalg.svd(out[:3, :3])
    out[:3, :3] = u @ vt
    out[3] = (0, 0, 0, 1)
    return out


def _say(line: str) -> None:
    print(line, flush=True)


class ConsoleOperator:
    """A person at the terminal: asked to set the RP joints and place the hand,
    each confirmed with Enter (`ask`); the grip is `effort` and `travel` of each
    tendon's limit (`execution.grip_command`)."""

    def __init__(
        self,
        effort: float,
        travel: float = 1.0,
        rp_deg: tuple[float, float] | None = None,
        ask: Callable[[str], str] = input,
        say: Callable[[str], None] = _say,
    ) -> None:
        self.effort, self.travel, self.rp_deg = effort, travel, rp_deg
        self.ask, self.say = ask, say

    def scan(self, camera: DepthCamera | None, cell: Cell) -> Scan:
        self._confirm("the object in the workspace, nothing else in view?")
        scan = single_view(camera, cell)
        self.say(f"rpgrip teach: {len(scan.cloud)} points of the object")
        return scan

    def look(self, camera: DepthCamera | None, cell: Cell) -> FloatArray | None:
        return None if camera is None else camera.capture().points

    def set_rp_joints(self, gripper: Gripper) -> None:
        want = "" if self.rp_deg is None else f" to {self.rp_deg[0]:g}, {self.rp_deg[1]:g} deg"
        for _ in range(RP_TRIES):
            self._confirm(f"turn the RP joints{want} by hand")
            rp = np.degrees(gripper.joint_state().h_c[:2])
            self.say(f"rpgrip teach: RP joints read {rp[0]:.1f}, {rp[1]:.1f} deg")
            if self.rp_deg is None or np.abs(rp - self.rp_deg).max() <= RP_TOLERANCE_DEG:
                return
            self.say(f"rpgrip teach: that is more than {RP_TOLERANCE_DEG:g} deg off{want}")
        raise TeachingError(f"the RP joints read {rp[0]:.1f}, {rp[1]:.1f} deg, not{want} "
                            f"after {RP_TRIES} tries")  # fmt: skip

    def place_hand(self, arm: Arm, gripper: Gripper) -> None:
        self._confirm("place the open hand round the object (hand-guide or jog the arm)")

    def _confirm(self, what: str) -> None:
        """Say what to do on its own line (a script reading the output sees it whole),
        then wait for Enter."""
        self.say(f"rpgrip teach: {what} [Enter]")
        self.ask("")

    def motor_command(self, gripper: Gripper) -> MotorCommand:
        self.say(f"rpgrip teach: closing at effort {self.effort:g}, travel {self.travel:g}")
        return grip_command(gripper, self.effort, self.travel)


__all__ = [
    "ConsoleOperator",
    "Operator",
    "Scan",
    "TeachingError",
    "TeachingRecord",
    "rigid",
    "single_view",
    "teach",
]
