"""The grasp sequence as one SDK call: capture, plan, choose, reconfigure,
approach, grip, verify the latches, lift (paper section V.B).

    with WorkCell.open("e.json", sensor_model=model) as cell:
        attempt = grasp_object(cell.arm, cell.gripper, cell.camera, GraspModel.load("m.npz"),
                               cell=cell.cell, rng=np.random.default_rng(0))
        attempt.lifted, attempt.reason, attempt.seconds

It talks only to the SDK's seams (an `Arm`, a `Gripper`, a `DepthCamera`, the
`Cell`), so it runs the same on the real cell and on `rpgrip sim`. A failure is
an outcome, not an exception: `attempt.reason` names the stage ("no feasible
grasp", "approach failed", "grip not settled", "RP not locked", ...), and
`attempt.message` says why. Device faults (a port gone, a servo error) raise.
Planning runs a second, broader search (`SEARCHES`) when the first gives no
grasp the arm can take; `attempt.searches` says how many ran.

`observer` (a `GraspObserver`) is told at each step; the benchmark uses it to
judge by the simulator's ground truth (where the object was pushed, whether it
stays up while held), and the sequence itself does nothing different for it.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rpgrip.host.camera import CloudCapture, DepthCamera
from rpgrip.host.cell import Cell, default_cell
from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import Arm, ExecutionFailed, PlanningFailed
from rpgrip.host.tendon_drive import MotionTimeout, ServoClockStalled
from rpgrip.planner.errors import PlannerError
from rpgrip.planner.execution import (
    GraspExecutionError,
    Reachability,
    approach_open,
    capture_object_cloud,
    choose_grasp,
    grip,
    lifted,
    object_obstacle,
    support_patch,
)
from rpgrip.planner.grasp_optimisation import GraspCandidate, NoFeasibleGraspError
from rpgrip.planner.model import GraspModel, plan_grasps
from rpgrip.planner.reconfiguration_executor import reconfigure
from rpgrip.planner.reconfiguration_plan import ReconfigurationError

FloatArray = NDArray[np.float64]

RP_TOLERANCE_DEG = 4.0  # RP angles this close to the grasp's need no reconfiguration
# The hand's own verdict after the lift: a finger holds if it stalled in the grip
# and has not wound on since by SLIP_RAD of its servo (a finger that loses the
# object closes on); the object is held by MIN_HOLDING_FINGERS such fingers at
# least (two opposed contacts). A stall alone says nothing: a finger closing on
# nothing stalls too, at its joint limits.
MIN_HOLDING_FINGERS = 2
SLIP_RAD = 0.25
STAGES = ("capture", "plan", "choose", "reconfigure", "approach_grip", "lift_hold")
# The searches tried in turn until one gives a grasp the arm can take. The first
# screens its seeds (`generate_grasps`' seed_pool): the annealing goes to the
# best-matching starts, which is what finds the grasps' peaks on a novel object.
# When a grasp's best-matching starts all sit too shallow for its enclosure rule,
# or the arm reaches none of the peaks found, the second search draws its seeds
# unscreened, spread over every kernel of the query densities (seed_pool 0).
SEARCHES: tuple[dict[str, Any], ...] = ({}, {"seed_pool": 0})


class GraspObserver:
    """Hooks at each step of `grasp_object` (all do nothing here)."""

    def captured(self, capture: CloudCapture, cloud: FloatArray) -> None:
        """The cloud was taken and cropped to the object."""

    def planned(self, attempt: GraspAttempt) -> None:
        """The ranked candidates are in `attempt.ranked` (none reachable yet)."""

    def decided(self, attempt: GraspAttempt) -> None:
        """Planning and choosing are over (a grasp chosen, or none), before any motion."""

    def approaching(self, attempt: GraspAttempt) -> None:
        """The RP joints are set; the arm goes for the object now."""

    def at_grasp(self, attempt: GraspAttempt) -> None:
        """The open hand is at the grasp pose; the grip comes next."""

    def gripped(self, attempt: GraspAttempt) -> None:
        """The hand closed and the RP joints latched."""

    def holding(self, attempt: GraspAttempt) -> None:
        """The object is lifted and held while this runs."""


@dataclass
class GraspAttempt:
    """What one `grasp_object` call did. `lifted`: the sequence ran to the end
    (the grip settled, the latches held, the arm lifted). `holding`: the hand's
    own verdict after the lift, from its tendons alone: at least
    MIN_HOLDING_FINGERS fingers (`held_by`) that stalled in the grip and have
    not wound on since (see SLIP_RAD). It is what the SDK can tell without eyes; a
    camera, a person or the simulator's truth has the last word (the benchmark
    reports how often the two agree)."""

    lifted: bool = False
    holding: bool = False
    held_by: list[int] = field(default_factory=list)
    wound_on_deg: dict[int, float] = field(default_factory=dict)  # servo, grip to after lift
    reason: str = ""  # the failed stage's reason; "" when lifted
    message: str = ""
    seconds: dict[str, float] = field(default_factory=dict)
    candidates: int = 0
    searches: int = 0  # the SEARCHES run (a second when the first gave no feasible grasp)
    rank: int | None = None  # the chosen candidate's rank
    grasp: int | None = None  # the trained grasp it came from
    grasp_name: str = ""
    enclosure_mm: float | None = None  # its open fingertips past the object's middle
    intrusion_mm: float | None = None  # its open fingers' sweep into the seen surface
    clearance_mm: float | None = None  # its open hand over the table, as planned
    raised_mm: float = 0.0  # the grasp raised to clear the table with the open hand
    rp_target_deg: list[float] = field(default_factory=list)
    rp_before_deg: list[float] = field(default_factory=list)
    reconfigured: bool = False
    verdict: dict[int, str] = field(default_factory=dict)  # finger -> reached | stalled
    capture_stamp: float | None = None  # the camera's clock at the capture
    # Not in to_dict(): for a caller that wants to look closer.
    cloud: FloatArray | None = field(default=None, repr=False)
    ranked: list[GraspCandidate] = field(default_factory=list, repr=False)
    reach: Reachability | None = field(default=None, repr=False)

    @property
    def chosen(self) -> GraspCandidate | None:
        return None if self.rank is None else self.ranked[self.rank]

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for k in ("cloud", "ranked", "reach"):
            out.pop(k)
        out["verdict"] = {str(k): v for k, v in self.verdict.items()}
        out["wound_on_deg"] = {str(k): v for k, v in self.wound_on_deg.items()}
        return out


@contextlib.contextmanager
def timed(seconds: dict[str, float], name: str) -> Iterator[None]:
    """Add the wall time of the block to seconds[name] (a stage's seconds)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        seconds[name] = round(seconds.get(name, 0.0) + time.perf_counter() - t0, 3)


def _mm(value: float) -> float | None:
    return round(value * 1000, 1) if np.isfinite(value) else None


CAPTURE_TOLERANCE = 0.01  # rad: an arm this close to the capture pose is not moved


def _out_of_view(arm: Arm, cell: Cell) -> None:
    """The arm to the cell's `capture` pose, out of the camera's view (if not there)."""
    capture = np.asarray(cell.arm.named("capture"), dtype=np.float64)
    if np.abs(arm.q - capture).max() > CAPTURE_TOLERANCE:
        arm.move_to(capture)


def grasp_object(
    arm: Arm,
    gripper: Gripper,
    camera: DepthCamera,
    model: GraspModel,
    *,
    rng: np.random.Generator,
    cell: Cell | None = None,
    top_k: int = 10,
    observer: GraspObserver | None = None,
    rp_tolerance_deg: float = RP_TOLERANCE_DEG,
) -> GraspAttempt:
    """Grasp the object in the cell's workspace with `model` and lift it (see the
    module docstring). The arm first goes to the cell's `capture` pose, out of
    the camera's view, unless it is there."""
    cell = cell or default_cell()
    obs = observer or GraspObserver()
    att = GraspAttempt()
    decided = False
    try:
        with timed(att.seconds, "capture"):
            _out_of_view(arm, cell)
            shot = camera.capture()
            cloud = capture_object_cloud(shot.points, cell.workspace.box)
            table = support_patch(shot.points, cloud, table_top_z=cell.table_top_z)
            arm.set_target(object_obstacle(cloud, table_top_z=cell.table_top_z))
        att.cloud, att.capture_stamp = cloud, shot.stamp
        obs.captured(shot, cloud)
        for n, search in enumerate(SEARCHES, start=1):
            att.searches, last = n, n == len(SEARCHES)
            try:
                with timed(att.seconds, "plan"):
                    att.ranked = plan_grasps(model, cloud, camera=shot.camera_position,
                                             support=table, rng=rng, top_k=top_k,
                                             **search)  # fmt: skip
                att.candidates = len(att.ranked)
                obs.planned(att)
                with timed(att.seconds, "choose"):
                    att.rank, att.reach = choose_grasp(arm, att.ranked)
                break
            except NoFeasibleGraspError:
                if last:
                    raise
            except GraspExecutionError as exc:
                if last or exc.stage != "no feasible grasp":
                    raise
            att.ranked, att.candidates = [], 0
        assert att.rank is not None and att.reach is not None
        chosen = att.ranked[att.rank]
        att.grasp, att.grasp_name = int(chosen.grasp), chosen.name
        att.enclosure_mm = _mm(chosen.enclosure)
        att.intrusion_mm = _mm(chosen.intrusion)
        att.clearance_mm = _mm(chosen.clearance)
        att.raised_mm = round(att.reach.lift * 1000, 1)
        decided = True
        obs.decided(att)
        rp_now = gripper.joint_state().h_c[:2]
        att.rp_before_deg = [round(float(v), 1) for v in np.degrees(rp_now)]
        att.rp_target_deg = [round(float(v), 1) for v in np.degrees(chosen.h_c[:2])]
        if np.degrees(np.abs(chosen.h_c[:2] - rp_now)).max() > rp_tolerance_deg:
            with timed(att.seconds, "reconfigure"):
                att.reconfigured = True
                try:
                    reconfigure(arm, gripper, chosen.h_c[:2])
                except (ReconfigurationError, PlanningFailed, ExecutionFailed) as exc:
                    raise GraspExecutionError(
                        f"{type(exc).__name__}: {exc}", "reconfiguration failed"
                    ) from exc
        obs.approaching(att)
        with timed(att.seconds, "approach_grip"):
            approach_open(arm, att.reach.pose, chosen.h_c)
            obs.at_grasp(att)
            att.verdict = grip(gripper, chosen.motor)
        gripped_at = {f: t.motor_rad for f, t in gripper.tendons().items()}
        obs.gripped(att)
        with timed(att.seconds, "lift_hold"), lifted(arm, gripper):
            att.lifted = True
            obs.holding(att)
            try:
                gripper.settled_verdict()
            except ServoClockStalled:
                raise  # a device fault, not an outcome
            except MotionTimeout:
                pass  # still winding on: losing it (wound_on_deg says how far)
            now = gripper.tendons()
            att.wound_on_deg = {f: round(float(np.degrees(now[f].motor_rad - gripped_at[f])), 1)
                                for f in gripped_at}  # fmt: skip
            att.held_by = sorted(
                f for f, v in att.verdict.items()
                if v == "stalled" and att.wound_on_deg[f] < np.degrees(SLIP_RAD)
            )  # fmt: skip
            att.holding = len(att.held_by) >= MIN_HOLDING_FINGERS
    except NoFeasibleGraspError as exc:
        att.reason, att.message = "no feasible grasp", str(exc)
    except GraspExecutionError as exc:
        att.reason, att.message = exc.stage, str(exc)
    except (PlanningFailed, ExecutionFailed) as exc:
        att.reason, att.message = "arm motion failed", f"{type(exc).__name__}: {exc}"
    except PlannerError as exc:
        att.reason, att.message = "planning failed", f"{type(exc).__name__}: {exc}"
    finally:
        if not decided:
            obs.decided(att)
    return att


__all__ = ["SEARCHES", "STAGES", "GraspAttempt", "GraspObserver", "grasp_object", "timed"]
