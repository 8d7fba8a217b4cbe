"""Teaching grasps in the simulator, as an operator would on the real cell.

A `TaughtGrasp` is what the operator decides: which training object, the RP
joint setting (turned by hand before the grasp), the palm pose relative to the
object, and the motor command of the grip. `record_demonstration` executes it
in a running `Simulator` over the real wire, through the SDK's teaching path
(`rpgrip.planner.teaching.teach`, the scripted operator playing the person),
and records the demonstration through the real data path:

- the point cloud: the depth camera (with its noise and calibration error),
  the arm out of view, cropped to the workspace above the table; the object
  scanned on a turntable from four sides (`turntable_cloud`), as a training
  object would be, so the fingers on its far side find their contacts;
- the wrist pose h_w: the arm's measured joints through the host's Pinocchio
  forward kinematics (not the simulator's ground truth);
- h_c: the gripper's sensors through the sensor model (with their errors);
- the motor command: what the servos were told (tendon travel and current).

The operator's privileges, and only those: they see where the object is (its
ground-truth pose places the hand) and turn the RP joints by hand. After the
grip, the demonstration is checked the way a trial is (lift 10 cm, hold 2 s,
judged by ground truth), so a demonstration that would not hold is reported.

The eight grasps of `TRAINING_GRASPS` follow the paper's training grasps 1-8:
different RP settings, pinch and enveloping grips, different local shapes, on
the six training objects of sim/data/objects_train.txt.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from rpgrip.host.camera_calibration import CameraCorrection
from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import Arm
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import DEFAULT_SPEC
from rpgrip.planner.demonstration import Demonstration
from rpgrip.planner.enclosure import DEFAULT_CLEARANCE
from rpgrip.planner.execution import PREGRASP_OFFSET, capture_object_cloud, grip_command
from rpgrip.planner.teaching import Scan, teach
from rpgrip.sim.judge import lift_and_hold
from rpgrip.sim.scenes import TABLE_TOP_Z, Pose
from rpgrip.sim.simulator import Simulator

TURNTABLE_VIEWS = 4  # training clouds: the object scanned from four sides
TEACHING_VERSION = 5  # bump when the scripted operator places, grips or records differently
FINGER_LENGTH = sum(DEFAULT_SPEC.link_lengths)  # m, palm plane to fingertip, open
# m, open fingertips above the table at the lowest: the planner's clearance rule
# with 1 mm to spare, so that every taught grasp meets the rule it teaches.
TIP_CLEARANCE = DEFAULT_CLEARANCE + 0.001


@dataclass(frozen=True)
class TaughtGrasp:
    """One grasp as the operator teaches it.

    The palm pose is given in the object's yaw frame (origin at its centre of
    mass, x along the object's own x turned about world z only): the palm
    centre at (`offset_x`, `offset_y`), pointing down (palm normal along world
    -z), its thumb direction turned by `yaw_deg` about world z, and so low that
    the fingertips of the open hand reach `tip_depth` below the object's top
    (never closer than `TIP_CLEARANCE` to the table). `world_aligned`: the frame
    keeps the world's axes instead (for an object round about its vertical axis,
    where the operator takes the side facing the robot).
    """

    number: int
    object: str
    description: str
    rp_deg: tuple[float, float]
    tip_depth: float  # m below the object's top
    offset_x: float = 0.0
    offset_y: float = 0.0
    yaw_deg: float = 0.0
    effort: float = 0.4  # fraction of each tendon's current limit
    travel: float = 1.0  # fraction of each tendon's full travel
    world_aligned: bool = False
    thumb_inside: bool = False  # a rim or wall pinch: the thumb inside, the fingers out

    @property
    def name(self) -> str:
        return f"grasp{self.number}_{self.object}"

    def palm_pose(self, object_pose: np.ndarray, object_top: float) -> np.ndarray:
        """worldMpalm for an object at `object_pose` (4x4, its centre of mass)
        whose highest point is at z = `object_top`."""
        yaw = (
            0.0
            if self.world_aligned
            else Rotation.from_matrix(object_pose[:3, :3]).as_euler("ZYX")[0]
        )
        frame = Rotation.from_euler("z", yaw)
        xy = object_pose[:3, 3] + frame.apply([self.offset_x, self.offset_y, 0.0])
        tips = max(object_top - self.tip_depth, TABLE_TOP_Z + TIP_CLEARANCE)
        palm = np.eye(4)
        palm[:3, :3] = (
            frame
            * Rotation.from_euler("z", self.yaw_deg, degrees=True)
            * Rotation.from_euler("x", 180.0, degrees=True)
        ).as_matrix()
        palm[:3, 3] = (xy[0], xy[1], tips + FINGER_LENGTH)
        return palm

    @property
    def grip_type(self) -> tuple[Any, ...]:
        """What the grasp does to an object it did not learn on: the RP setting,
        the depth, the grip and the side of the thumb (grasps 4, 6 and 8, the
        three envelopes at RP 0/0, are one type)."""
        return (self.rp_deg, self.tip_depth, self.effort, self.travel, self.thumb_inside)

    def palm_pose_on(self, points: np.ndarray) -> np.ndarray:
        """worldMpalm for this grasp type on any object, placed from its true
        surface `points` (N,3, world) as the operator would place it by eye:
        seen from above, the pinch closes across the object's narrow direction
        (its smaller principal axis) with the gap's middle on the object's middle,
        or, with `thumb_inside`, on its wall (the rim, an edge), the thumb
        towards the middle; the open fingertips reach `tip_depth` below its top."""
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3 or not np.isfinite(pts).all():
            raise ValueError(f"need (N>=3, 3) finite surface points, got {pts.shape}")
        xy = pts[:, :2]
        mean = xy.mean(axis=0)
        _, axes = np.linalg.eigh(np.cov((xy - mean).T))
        narrow, wide = axes[:, 0], axes[:, 1]
        pu, pv = (xy - mean) @ narrow, (xy - mean) @ wide
        middle = mean + narrow * (pu.max() + pu.min()) / 2 + wide * (pv.max() + pv.min()) / 2
        if self.thumb_inside:
            gap = middle + narrow * ((pu.max() - pu.min()) / 2 - WALL_INSET)
            thumb = -narrow
        else:
            gap, thumb = middle, narrow
        xy_palm = gap - gap_offset(self.rp_deg) * thumb
        yaw = float(np.arctan2(thumb[1], thumb[0]))
        tips = max(float(pts[:, 2].max()) - self.tip_depth, TABLE_TOP_Z + TIP_CLEARANCE)
        palm = np.eye(4)
        palm[:3, :3] = (
            Rotation.from_euler("z", yaw) * Rotation.from_euler("x", 180.0, degrees=True)
        ).as_matrix()
        palm[:3, 3] = (xy_palm[0], xy_palm[1], tips + FINGER_LENGTH)
        return palm


# The paper's training grasps 1-8 on the six training objects (sim/data/objects_train.txt).
PINCH_CENTRE = 0.0095  # m: in a parallel pinch (RP 60/60) the gap's middle is here on palm +x
CONVERGING_CENTRE = 0.005  # m: the same at RP 30/30 (where grasp 2 centres the marker)
WALL_INSET = 0.003  # m: a rim pinch's gap middle, inside an object's outline (half a wall)


def gap_offset(rp_deg: tuple[float, float]) -> float:
    """Where the closing fingers meet the thumb, along palm +x from the palm's
    centre, for an RP setting: the middle of a pinch's gap (0 for an envelope)."""
    rp = float(np.mean(rp_deg))
    return float(np.interp(rp, (0.0, 30.0, 60.0), (0.0, CONVERGING_CENTRE, PINCH_CENTRE)))


TRAINING_GRASPS: tuple[TaughtGrasp, ...] = (
    TaughtGrasp(1, "040_large_marker", "fingertip pinch across the marker, RP 60/60",
                (60.0, 60.0), 0.02, offset_x=-PINCH_CENTRE),
    TaughtGrasp(2, "040_large_marker", "converging pinch, fingers turned in, RP 30/30",
                (30.0, 30.0), 0.02, offset_x=-0.005),
    TaughtGrasp(3, "025_mug", "rim pinch, thumb inside the mug, RP 60/60", (60.0, 60.0), 0.02,
                offset_y=0.046 + PINCH_CENTRE, yaw_deg=-90.0, thumb_inside=True),
    TaughtGrasp(4, "018_plum", "three-finger enveloping, RP 0/0", (0.0, 0.0), 0.04),
    TaughtGrasp(5, "065-a_cups", "wall pinch, thumb inside the cup, RP 30/30", (30.0, 30.0),
                0.03, offset_x=-0.0375, thumb_inside=True),
    TaughtGrasp(6, "065-a_cups", "enveloping the cup, RP 0/0", (0.0, 0.0), 0.04),
    TaughtGrasp(7, "073-a_lego_duplo", "parallel pinch on the brick's faces, RP 60/60",
                (60.0, 60.0), 0.03, offset_y=-PINCH_CENTRE, yaw_deg=90.0),
    TaughtGrasp(8, "057_racquetball", "enveloping the ball, RP 0/0", (0.0, 0.0), 0.04),
)  # fmt: skip


@dataclass
class DemonstrationRecord:
    """What recording one taught grasp gave: the file, and how the grip went."""

    grasp: str
    object: str
    path: str | None = None
    held: bool = False
    reason: str = ""
    verdict: dict[int, str] = field(default_factory=dict)
    rp_locked: dict[int, bool] = field(default_factory=dict)
    h_c_error_deg: float = float("nan")
    # estimate - truth per joint (14, deg): what the kinaesthetic optimisation
    # should correct, and so the measure of how much it does
    h_c_joint_error_deg: list[float] = field(default_factory=list)
    h_w_error_mm: float = float("nan")
    # How far the grip (and the approach) moved the object from where it was
    # scanned, by ground truth: the demonstration's cloud is that much off the
    # hand it is learned with (issue 15, point 4).
    object_moved_mm: float = float("nan")
    object_turned_deg: float = float("nan")
    # what teaching found of that motion and moved the cloud by (`follow_object`)
    followed_mm: float = 0.0
    not_followed: str = ""
    # how far the learned-from cloud's points are from the object where it was
    # held, on average (mm; the camera's own error aside)
    cloud_error_mm: float = float("nan")
    scan_error_mm: float = float("nan")  # the same of the scan as it was, not followed
    cloud_points: int = 0
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class ScriptedOperator:
    """The person of `planner.teaching.teach`, played by the simulator: the object
    scanned on a turntable, the RP joints turned by hand, the hand placed from
    the object's true pose and its top as seen from above."""

    def __init__(
        self,
        sim: Simulator,
        name: str,
        taught: TaughtGrasp,
        views: int = TURNTABLE_VIEWS,
        snapshots: str | Path | None = None,
        log: Callable[[str], None] = lambda _m: None,
        camera_correction: CameraCorrection | None = None,
    ) -> None:
        self.sim, self.name, self.taught, self.views = sim, name, taught, views
        self.snapshots, self.log = snapshots, log
        self.correction = camera_correction or CameraCorrection.identity()

    def scan(self, camera: Any, cell: Any) -> Scan:
        cloud, view_of_point, cameras = turntable_cloud(self.sim, self.name, self.views)
        # the cell's camera correction, as the host applies it to every capture
        fix = self.correction
        return Scan(fix.apply(cloud), fix.apply(cameras[0]), view_of_point, fix.apply(cameras))

    def look(self, camera: Any, cell: Any) -> np.ndarray:
        """The cell camera's view now (the hand closed on the object), corrected."""
        with self.sim.locked() as world:
            if world.camera is None:
                raise RuntimeError(f"scene {world.scene_name!r} has no camera")
            return self.correction.apply(world.camera.point_cloud())

    def set_rp_joints(self, gripper: Gripper) -> None:
        self.sim.turn_rp_joints_by_hand([float(np.radians(a)) for a in self.taught.rp_deg])

    def place_hand(self, arm: Arm, gripper: Gripper) -> None:
        # The operator sees the object's top by eye: its surface from above, not the
        # bounding box (pybullet's is up to 14 mm higher on a rotated hull).
        top = float(self.sim.object_seen_from_above(self.name)[:, 2].max())
        grasp_pose = self.taught.palm_pose(self.sim.object_pose(self.name), top)
        self.log(f"{self.taught.name}: {self.taught.description}")
        arm.approach(grasp_pose, PREGRASP_OFFSET)
        self._snapshot("before")

    def motor_command(self, gripper: Gripper) -> MotorCommand:
        return grip_command(gripper, self.taught.effort, self.taught.travel)

    def _snapshot(self, what: str) -> None:
        if self.snapshots is not None:
            path = Path(self.snapshots) / f"{self.taught.name}_{what}.png"
            self.sim.snapshot_object(path, self.name)


def record_demonstration(
    sim: Simulator,
    arm: Arm,
    gripper: Gripper,
    taught: TaughtGrasp,
    out: str | Path | None = None,
    *,
    views: int = TURNTABLE_VIEWS,
    snapshots: str | Path | None = None,
    log: Callable[[str], None] = lambda _m: None,
    camera_correction: CameraCorrection | None = None,
) -> tuple[Demonstration | None, DemonstrationRecord]:
    """Teach `taught` in `sim` through the SDK's `teach` with the scripted
    operator, check it by ground truth, and record it (saved to `out` if given;
    PNGs of the grip and the lift into the folder `snapshots` if given). The
    scan is corrected by `camera_correction` (the cell's, if it has one)."""
    t0 = time.perf_counter()
    rec = DemonstrationRecord(taught.name, taught.object)
    name = sim.object_names()[0]
    operator = ScriptedOperator(sim, name, taught, views, snapshots, log, camera_correction)
    scanned_at = sim.object_pose(name)
    demo, taught_rec = teach(arm, gripper, None, operator, object_name=taught.object)
    held_at = sim.object_pose(name)
    rec.cloud_points, rec.verdict, rec.rp_locked = (
        taught_rec.cloud_points,
        taught_rec.verdict,
        taught_rec.rp_locked,
    )
    rec.followed_mm, rec.not_followed = taught_rec.followed_mm, taught_rec.not_followed
    truth = sim.true_joint_angles()
    rec.h_c_joint_error_deg = np.degrees(demo.h_c - truth).round(3).tolist()
    rec.h_c_error_deg = float(np.abs(rec.h_c_joint_error_deg).max())
    rec.h_w_error_mm = float(np.linalg.norm(demo.h_w[:3, 3] - sim.palm_pose()[:3, 3]) * 1e3)
    rec.object_moved_mm = float(np.linalg.norm(held_at[:3, 3] - scanned_at[:3, 3]) * 1e3)
    # where the (followed) cloud's points are against where the object is: the
    # scan's points moved by the true motion and by the followed one
    truth_motion = held_at @ np.linalg.inv(scanned_at)
    followed = np.asarray(taught_rec.followed)
    before = demo.cloud @ np.linalg.inv(followed)[:3, :3].T + np.linalg.inv(followed)[:3, 3]
    true_at = before @ truth_motion[:3, :3].T + truth_motion[:3, 3]
    rec.cloud_error_mm = float(np.linalg.norm(demo.cloud - true_at, axis=1).mean() * 1e3)
    rec.scan_error_mm = float(np.linalg.norm(before - true_at, axis=1).mean() * 1e3)
    turn = Rotation.from_matrix(held_at[:3, :3] @ scanned_at[:3, :3].T)
    rec.object_turned_deg = float(np.degrees(turn.magnitude()))
    operator._snapshot("grip")
    trial = lift_and_hold(sim, arm, gripper, name)
    operator._snapshot("lifted")
    rec.held, rec.reason = trial.success, trial.reason
    gripper.open(timeout=5.0)
    if out is not None:
        rec.path = str(demo.save(out))
    rec.seconds = time.perf_counter() - t0
    log(f"   {rec.reason}; h_c estimate within {rec.h_c_error_deg:.1f} deg, "
        f"{rec.cloud_points} cloud points, the object moved {rec.object_moved_mm:.1f} mm "
        f"and turned {rec.object_turned_deg:.1f} deg in the grip, followed "
        f"{rec.followed_mm:.1f} mm {rec.not_followed}")  # fmt: skip
    return demo, rec


def turntable_cloud(
    sim: Simulator, name: str, views: int = TURNTABLE_VIEWS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The training object scanned on a turntable about its vertical axis from
    `views` sides (as a lab scans a training object), in the frame of its pose
    now: each capture is turned back by its known angle, and so is the camera
    it was seen from. Returns (points (N,3), view of each point (N,), camera per
    view (K,3)). The physics is paused throughout and the object put back
    exactly where it was. Test objects are only ever seen from the one view."""
    if views < 1:
        raise ValueError(f"views must be >= 1, got {views}")
    parts, owner, cameras = [], [], []
    with sim.locked() as world:
        if world.camera is None:
            raise RuntimeError(f"scene {world.scene_name!r} has no camera")
        home = world.pose(name)
        centre = sim.object_centre(name)
        eye = np.asarray(world.camera.calibrated_pose.position, dtype=float)
        try:
            for k in range(views):
                turn = np.eye(4)
                turn[:3, :3] = Rotation.from_euler("z", 2 * np.pi * k / views).as_matrix()
                turn[:3, 3] = centre - turn[:3, :3] @ centre  # about the vertical through c
                world.set_pose(name, Pose.from_matrix(turn @ home.matrix))
                pts = capture_object_cloud(world.camera.point_cloud())
                back = np.linalg.inv(turn)
                parts.append(pts @ back[:3, :3].T + back[:3, 3])
                owner.append(np.full(len(pts), k, dtype=np.intp))
                cameras.append(back[:3, :3] @ eye + back[:3, 3])
        finally:
            world.set_pose(name, home)
    return np.vstack(parts), np.concatenate(owner), np.array(cameras)


def taught_grasps(numbers: Sequence[int] | None = None) -> list[TaughtGrasp]:
    """The training grasps by number (all if None)."""
    if numbers is None:
        return list(TRAINING_GRASPS)
    by_number = {g.number: g for g in TRAINING_GRASPS}
    missing = [n for n in numbers if n not in by_number]
    if missing:
        raise KeyError(f"no training grasp {missing}; there are 1..{len(TRAINING_GRASPS)}")
    return [by_number[n] for n in numbers]
