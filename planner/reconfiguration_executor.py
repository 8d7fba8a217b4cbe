"""Executing an RP joint re-configuration plan open loop with the arm (paper IV.C).

    report = reconfigure(arm, gripper, np.radians([60.0, 0.0]))
    report.measured_deg, report.seconds

`execute_reconfiguration` runs a `ReconfigurationPlan`:

1. The tendons go slack (`Gripper.open`): the latches retract, the RP joints
   turn under an external force (ball-spring friction only).
2. The joint paths come planned once per cell (`CellPaths`, kept in
   `PROCESS_CACHE` per cell key: arm model, the cell's fixed obstacles, margin,
   the trajectories' waypoints): the hover pose's IK, each trajectory's whole
   push a^R as one chain of IK points (every 2 mm / 1 deg of the palm's
   straight lines, the paper's waypoints in arm configuration space), the
   approach lines carried along to a push angle (push -> standoff -> lift,
   solved back from the push chain, memoised per angle). A push from any
   angle to any other is a piece of the chain with its ends solved exactly.
   Nothing about collisions is cached: every trajectory is re-checked densely
   at execution against the cell, the grasp target and the hand as sensed.
3. Contact-free stretches run as one trajectory each, corners rounded
   (`blended_trajectory`) at the arm's full limits: OMPL's transit to the
   hover pose and on down to the first standoff; from a standoff up, over the
   hover pose and down to the next standoff (or back to the hover pose). They
   stop only at the standoffs (smaller blends, then OMPL, where a rounded
   corner would collide). The line into contact, the push and the retreat run
   rest to rest along their IK chains. A line that starts or ends at a push
   waypoint touches the post by design, so it is checked against the cell
   WITHOUT the fixture: the checker would otherwise refuse the intended
   contact.
4. The RP angles are read from the sensors and compared with the plan's
   targets; `ReconfigurationFailed` if one is off by more than the tolerance.

Pace. Every move of a plan runs at the arm's velocity limits, with
`acceleration` and `jerk` times the arm's acceleration and jerk limits (2x
and 4x by default: 4 rad/s^2 and 40 rad/s^3 on the default `MotionLimits`,
which are set for moves into and with a grasped object). Nothing here carries
an object, and time in contact costs: the unlatched RP joint that is not
pushed creeps while a finger presses on the post (pybullet's solver lets its
friction motor leak: measured 4 deg over a 60 deg push at a tenth of the
limits, stopping at each waypoint; 0.2 deg with one steady profile at half
the limits; 0.06 deg at the defaults). `rpgrip bench reconfigure` (the
default sequence, alone on a 2-core machine): 18.9 s a reconfiguration at half
the arm's limits for the contact lines and the push, 10.2 s at the defaults,
the pushed joints within 0.6 and 0.34 deg of their targets, every latch at its
target tooth.

Locking the new angles (tensioning the tendons) is the caller's next step:
the grasp closes the hand, and the latches engage at the nearest tooth.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rpgrip.host.arm_driver import JointTrajectory
from rpgrip.host.arm_model import IKFailed
from rpgrip.host.cell import Pose
from rpgrip.host.collision import CollisionChecker
from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import (
    Arm,
    MotionLimits,
    MotionPlan,
    MotionPlanner,
    PlanningFailed,
    _path_trajectory,
    blended_trajectory,
    dedupe,
    dense_check,
)
from rpgrip.host.spec import DEG, GRASP_FRAME, N_RP, GripperSpec
from rpgrip.planner.reconfiguration_plan import (
    PlannerOptions,
    ReconfigurationError,
    ReconfigurationPlan,
    ReconfigurationTrajectory,
    SegmentKind,
    default_trajectories,
    plan_reconfiguration,
    poses_close,
)

FloatArray = NDArray[np.float64]


class ReconfigurationFailed(ReconfigurationError):
    """The plan ran but an RP joint did not end where it was asked (`report`
    says which and by how much), or the latches did not release first. Re-read
    the angles and re-plan from them; check the fixture pose and the push depth."""

    def __init__(self, message: str, report: ReconfigurationReport | None = None) -> None:
        super().__init__(message)
        self.report = report


@dataclass(frozen=True)
class ExecutionOptions:
    """How fast and how strictly a plan is executed."""

    tolerance: float = 2.5 * DEG  # half a latch tooth: the latch then locks at the target tooth
    speed: float = 1.0  # of the arm's MotionLimits, for contact-free moves
    contact_speed: float = 1.0  # of the arm's MotionLimits, the lines into and out of contact
    push_speed: float = 1.0  # of the arm's MotionLimits, for the push itself
    acceleration: float = 2.0  # times the arm's acceleration limits, every move (module doc)
    jerk: float = 4.0  # times the arm's jerk limits, every move
    blend: float = 0.15  # rad, corner rounding of the contact-free runs (joint space)
    contact_obstacles: tuple[str, ...] = ("fixture",)  # what a push is meant to touch
    plan_timeout: float = 2.0  # s, OMPL for the first approach
    open_timeout: float = 3.0  # s, the tendons to unwind
    settle: float = 0.05  # s, wall time for a fresh sensor sample after the last move


@dataclass(frozen=True)
class JointResult:
    """One RP joint: planned target, sensed angle after the plan, error (rad)."""

    joint: str  # "rp1" | "rp2"
    start: float
    target: float
    measured: float

    @property
    def error(self) -> float:
        return self.measured - self.target


@dataclass(frozen=True)
class SegmentTiming:
    kind: str
    trajectory: str
    lines: int
    seconds: float  # wall time, planning and execution of the segment
    planning: float = 0.0  # of which planning (IK, checks, time parameterisation)


@dataclass(frozen=True)
class ReconfigurationReport:
    """What the execution did and reached: per joint target/measured/error, timings."""

    plan: ReconfigurationPlan
    joints: tuple[JointResult, ...]
    tolerance: float
    seconds: float  # wall time of the whole execution (open, approach, segments, read-back)
    segments: tuple[SegmentTiming, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        return all(abs(j.error) <= self.tolerance for j in self.joints)

    @property
    def measured_deg(self) -> FloatArray:
        return np.degrees([j.measured for j in self.joints])

    @property
    def error_deg(self) -> FloatArray:
        return np.degrees([j.error for j in self.joints])

    def summary(self) -> str:
        parts = [
            f"{j.joint} {math.degrees(j.start):.1f} -> {math.degrees(j.measured):.1f} deg "
            f"(target {math.degrees(j.target):.1f}, error {math.degrees(j.error):+.1f})"
            for j in self.joints
        ]
        return f"{'; '.join(parts)} in {self.seconds:.1f} s"


def _matrix(pose: Pose) -> FloatArray:
    return np.asarray(pose.matrix, dtype=float)


def _concatenate(plans: Sequence[MotionPlan]) -> JointTrajectory:
    """The lines one after the other, each from rest to rest (one execute call)."""
    times: list[FloatArray] = []
    pos: list[FloatArray] = []
    vel: list[FloatArray] = []
    t0 = 0.0
    for k, plan in enumerate(plans):
        tr = plan.trajectory
        first = 0 if k == 0 else 1  # the previous line ended at this line's start, at rest
        times.append(tr.times[first:] + t0)
        pos.append(tr.positions[first:])
        v = tr.velocities if tr.velocities is not None else np.zeros_like(tr.positions)
        vel.append(v[first:])
        t0 += tr.duration
    return JointTrajectory(np.concatenate(times), np.concatenate(pos), np.concatenate(vel))


@dataclass
class CacheStats:
    """What a `CellPaths` planned (IK chains of Cartesian lines, hover IK) and reused."""

    chains_planned: int = 0
    chains_reused: int = 0
    hover_planned: int = 0


def cell_key(arm: Arm, trajectories: Sequence[ReconfigurationTrajectory]) -> str:
    """What the planned-once joint paths depend on: the arm model (URDF, base),
    the cell's fixed obstacles (not the grasp target), the checker's margin and
    the trajectories' waypoints (the fixture geometry). A moved fixture or post,
    another cell or another hand mount is another key."""
    h = hashlib.sha256()
    h.update(str(getattr(arm.model, "urdf", "")).encode())
    h.update(np.asarray(getattr(arm.model, "base", np.eye(4)), dtype=float).tobytes())
    h.update(np.asarray(arm.model.lower, dtype=float).tobytes())
    h.update(np.asarray(arm.model.upper, dtype=float).tobytes())
    h.update(repr(sorted(repr(o) for o in arm.scene)).encode())
    h.update(repr(arm.margin).encode())
    for t in trajectories:
        h.update(repr((t.name, t.finger, t.h_begin, t.h_end, t.reconfiguration, t.approach,
                       t.rotation_weight)).encode())  # fmt: skip
    return h.hexdigest()


class CellPaths:
    """The re-configuration's joint paths for one cell, planned once (paper IV.C:
    the trajectories are waypoints in the arm's configuration space).

    - `hover`: the joints at the shared hover pose (IK once; every plan's OMPL
      transit ends there).
    - `push(t)`: the whole reconfiguration a^R of trajectory t as one chain of
      IK points (every 2 mm / 1 deg of the palm's straight lines), from the
      approach to a^R[0] started at `hover`, each point with its RP angle
      (f^int is linear along the lines), so a push from any angle to any other
      is a piece of it, its ends solved exactly (`joints_at`).
    - `carried(t, h)`: the approach carried along to the push start at angle h
      (`approach_to(h)`): the lines push(h) -> standoff(h) -> above(h) solved
      back from the push chain's joints at h, so they join it; memoised per
      angle (the rollbacks end at latch teeth: reused across plans).
    Collision checking is not cached: every trajectory built from these paths is
    re-checked densely against the cell, the grasp target and the hand as they
    are at execution (`_Runner`)."""

    def __init__(self, key: str, trajectories: Sequence[ReconfigurationTrajectory]) -> None:
        self.key = key
        self.trajectories = {t.name: t for t in trajectories}
        self.hover: FloatArray | None = None
        self._push: dict[str, tuple[FloatArray, FloatArray]] = {}
        self._carried: dict[tuple[str, float], tuple[FloatArray, FloatArray]] = {}
        self.stats = CacheStats()

    def _chain(self, planner: MotionPlanner, q: FloatArray, pose: Pose) -> FloatArray:
        self.stats.chains_planned += 1
        return planner.cartesian_waypoints(q, _matrix(pose), check=False)

    def hover_joints(self, arm: Arm, pose: Pose) -> FloatArray:
        if self.hover is None:
            self.hover = arm.solve_ik(_matrix(pose))
            self.stats.hover_planned += 1
        return self.hover

    def push(
        self, planner: MotionPlanner, t: ReconfigurationTrajectory
    ) -> tuple[FloatArray, FloatArray]:
        """(progress (K,), joints (K, 7)) along a^R: progress 0 at h_begin, 1 at h_end."""
        if t.name in self._push:
            self.stats.chains_reused += 1
            return self._push[t.name]
        assert self.hover is not None
        q = self.hover
        for pose in t.approach[1:]:
            q = self._chain(planner, q, pose)[-1]
        w = t.reconfiguration
        hs = np.linspace(0.0, 1.0, len(w))
        prog, qs = [np.zeros(1)], [q[None, :]]
        for i in range(1, len(w)):
            if poses_close(w[i - 1], w[i], 1e-12):
                continue
            chain = self._chain(planner, qs[-1][-1], w[i])[1:]
            n = len(chain)
            prog.append(hs[i - 1] + (hs[i] - hs[i - 1]) * np.arange(1, n + 1) / n)
            qs.append(chain)
        # Progress in f^int's measure: the waypoints are equally spaced in angle.
        lengths = t.cumulative_lengths()
        p = np.concatenate(prog)
        frac = np.interp(p, hs, lengths / lengths[-1])
        out = (frac, np.concatenate(qs))
        self._push[t.name] = out
        return out

    def progress(self, t: ReconfigurationTrajectory, h: float) -> float:
        return min(max((h - t.h_begin) / (t.h_end - t.h_begin), 0.0), 1.0)

    def joints_at(
        self, planner: MotionPlanner, t: ReconfigurationTrajectory, h: float
    ) -> FloatArray:
        """The joints at f^int(h): IK seeded with the push chain interpolated there."""
        frac, qs = self.push(planner, t)
        p = self.progress(t, h)
        seed = np.array([np.interp(p, frac, qs[:, j]) for j in range(qs.shape[1])])
        try:
            return planner.arm.ik(_matrix(t.interpolate(h)), GRASP_FRAME, seed=seed,
                                  restarts=0, iters=50)  # fmt: skip
        except IKFailed as exc:
            raise PlanningFailed(f"{t.name}: no IK at {h / DEG:.1f} deg ({exc})", "ik") from exc

    def push_between(
        self, planner: MotionPlanner, t: ReconfigurationTrajectory, h_from: float, h_to: float
    ) -> FloatArray:
        """Joints along the push from f^int(h_from) to f^int(h_to)."""
        frac, qs = self.push(planner, t)
        p0, p1 = self.progress(t, h_from), self.progress(t, h_to)
        lo, hi = min(p0, p1), max(p0, p1)
        inner = qs[(frac > lo + 1e-9) & (frac < hi - 1e-9)]
        if p1 < p0:
            inner = inner[::-1]
        q0, q1 = self.joints_at(planner, t, h_from), self.joints_at(planner, t, h_to)
        return np.concatenate([q0[None, :], inner, q1[None, :]])

    def carried(
        self, planner: MotionPlanner, t: ReconfigurationTrajectory, h: float
    ) -> tuple[FloatArray, FloatArray]:
        """(contact line standoff(h) -> push(h), lift above(h) -> standoff(h)) in
        joints, both as driven on the way in (reverse them on the way out)."""
        key = (t.name, round(h, 9))
        if key in self._carried:
            self.stats.chains_reused += 1
            return self._carried[key]
        way = t.approach_to(h)  # hover, above, standoff, push(h)
        q = self.joints_at(planner, t, h)
        backward = [q[None, :]]
        for pose in way[-2:0:-1]:  # standoff, above
            backward.append(self._chain(planner, backward[-1][-1], pose))
        contact = backward[1][::-1]
        lift = backward[2][::-1] if len(backward) > 2 else backward[1][:1]
        self._carried[key] = (contact, lift)
        return contact, lift


class ReconfigurationCache:
    """`CellPaths` per cell key, kept for the process (the fixture is fixed in the
    cell, so a worker's trials share them); `clear()` forgets them."""

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self._cells: OrderedDict[str, CellPaths] = OrderedDict()

    def cell(self, arm: Arm, trajectories: Sequence[ReconfigurationTrajectory]) -> CellPaths:
        key = cell_key(arm, trajectories)
        if key in self._cells:
            self._cells.move_to_end(key)
            return self._cells[key]
        paths = CellPaths(key, trajectories)
        self._cells[key] = paths
        while len(self._cells) > self.size:
            self._cells.popitem(last=False)
        return paths

    def clear(self) -> None:
        self._cells.clear()


PROCESS_CACHE = ReconfigurationCache()
"""The cache `reconfigure` uses unless given one."""


class _Runner:
    """Builds, checks and runs the trajectories of a plan from a `CellPaths`."""

    def __init__(self, arm: Arm, options: ExecutionOptions, h_c: ArrayLike) -> None:
        self.arm = arm
        self.options = options
        arm_limits = arm.planner.limits
        base = MotionLimits(
            arm_limits.velocity,
            arm_limits.acceleration * options.acceleration,
            arm_limits.jerk * options.jerk,
        )
        # Contact-free moves: the whole cell. Lines into, along and out of the post
        # contact: the cell without the fixture, which the pushed finger touches on
        # purpose (the checker would refuse the push). Only the fixture goes: during
        # those lines the palm is the fingers' length above the post top and the arm
        # further up, so nothing else can reach it. (CollisionChecker's
        # disabled_pairs covers self pairs only, not robot-obstacle pairs, so the
        # finger-fixture pairs cannot be switched off alone.)
        free = [o for o in arm.obstacles if o.name not in options.contact_obstacles]
        full = CollisionChecker(arm.model, arm.obstacles, h_c=h_c, margin=arm.margin)
        contact = CollisionChecker(arm.model, free, h_c=h_c, margin=arm.margin)
        self.free = MotionPlanner(full, limits=base.scaled(options.speed))
        self.contact = MotionPlanner(contact, limits=base.scaled(options.contact_speed))
        self.push_limits = base.scaled(options.push_speed)

    def _checked(self, traj: JointTrajectory, planner: MotionPlanner, what: str) -> None:
        n, bad, first = dense_check(traj, planner.checker, planner.sweep)
        if bad:
            raise PlanningFailed(
                f"{what}: {bad}/{n} re-checked samples collide (first at {first:.3f} s)",
                "recheck",
            )

    def line(self, q: FloatArray, path: FloatArray, planner: MotionPlanner,
             limits: MotionLimits, what: str) -> JointTrajectory:  # fmt: skip
        """Rest to rest along a dense joint path (an IK chain), from the arm's q."""
        pts = np.concatenate([q[None, :], path[1:]])
        traj, _, _ = _path_trajectory(pts, limits, 0.01)
        self._checked(traj, planner, what)
        return traj

    def free_run(self, vias: FloatArray, what: str) -> tuple[JointTrajectory, FloatArray]:
        """One blended trajectory through `vias` (joint space, contact-free), corners
        rounded; smaller blends where the rounded path collides, then OMPL."""
        last: PlanningFailed | None = None
        for blend in (self.options.blend, 0.25 * self.options.blend, 0.0):
            traj, at = blended_trajectory(vias, self.free.limits, blend=blend)
            try:
                self._checked(traj, self.free, what)
            except PlanningFailed as exc:
                last = exc
                continue
            return traj, at
        # The polyline itself collides somewhere: OMPL between consecutive vias.
        plans = [self.free.plan(a, b, timeout=self.options.plan_timeout)
                 for a, b in itertools.pairwise(vias)]  # fmt: skip
        del last
        starts = np.cumsum([0.0] + [pl.trajectory.duration for pl in plans])
        return _concatenate(plans), starts


def _sparse(chain: FloatArray) -> FloatArray:
    """A chain's end points (a contact-free Cartesian line becomes a joint-space one)."""
    return chain[[0, -1]] if len(chain) > 1 else chain


def execute_reconfiguration(
    arm: Arm,
    gripper: Gripper,
    plan: ReconfigurationPlan,
    *,
    options: ExecutionOptions | None = None,
    trajectories: Sequence[ReconfigurationTrajectory] | None = None,
    cache: ReconfigurationCache | None = None,
) -> ReconfigurationReport:
    """Run `plan` open loop (latches released first), then check the sensed RP
    angles against its targets. Raises `ReconfigurationFailed` (with the report)
    when one is off by more than `options.tolerance`; `PlanningFailed` /
    `ExecutionFailed` from the arm when a motion cannot be planned or run.

    The joint paths come from `cache` (`PROCESS_CACHE` by default) for the cell
    and `trajectories` (those the plan was made from; the default four): planned
    once, re-checked every time. Contact-free stretches run as one blended
    trajectory each (the transit to the hover pose, the approach down to the
    standoff; the way out, over the hover pose and down to the next standoff):
    they stop only at the standoffs and at the end."""
    opts = options or ExecutionOptions()
    t_start = time.perf_counter()
    timings: list[SegmentTiming] = []
    if not plan.empty:
        t0 = time.perf_counter()
        gripper.open(timeout=opts.open_timeout)
        gripper.tendons()  # refresh the host's latch tracking at the slack tension
        latched = [f for f, locked in gripper.rp_locked.items() if locked]
        if latched:
            raise ReconfigurationFailed(
                f"RP latch of finger(s) {latched} still engaged after opening: "
                "the push would fight the latch"
            )
        h_c = gripper.joint_state().h_c
        timings.append(SegmentTiming("open", "", 0, time.perf_counter() - t0))
        trajs = tuple(trajectories) if trajectories is not None else default_trajectories()
        _run_plan(arm, plan, opts, h_c, (cache or PROCESS_CACHE).cell(arm, trajs), timings)
    t0 = time.perf_counter()
    time.sleep(opts.settle)
    sensed = gripper.joint_state().h_c[:N_RP]
    joints = tuple(
        JointResult(f"rp{j + 1}", plan.current[j], plan.target[j], float(sensed[j]))
        for j in range(N_RP)
    )
    if not plan.empty:
        timings.append(SegmentTiming("read_back", "", 0, time.perf_counter() - t0))
    report = ReconfigurationReport(
        plan, joints, opts.tolerance, time.perf_counter() - t_start, tuple(timings)
    )
    if not report.ok:
        raise ReconfigurationFailed(f"RP joints off target: {report.summary()}", report)
    return report


def _run_plan(
    arm: Arm,
    plan: ReconfigurationPlan,
    opts: ExecutionOptions,
    h_c: ArrayLike,
    cell: CellPaths,
    timings: list[SegmentTiming],
) -> None:
    """Plan's trajectories per T_k: [free run to its standoff] line in, push,
    retreat; then the free run out (over the hover pose) to the next standoff or
    back to the hover pose. Timings per stage (a free run's wall time is split
    between the stages it crosses in proportion to their trajectory time)."""
    t_plan = time.perf_counter()
    run = _Runner(arm, opts, h_c)
    hover_pose = plan.segments[0].waypoints[0]
    hover = cell.hover_joints(arm, hover_pose)
    if not run.free.checker.is_valid(hover):  # the target sits there: solve afresh
        hover = arm.solve_ik(_matrix(hover_pose))
    pushes = [s for s in plan.segments if s.kind is SegmentKind.PUSH]
    names = [s.trajectory for s in pushes]
    steps: list[tuple[str, str, FloatArray | None, Any]] = []
    # Free run in: OMPL to the hover pose, then down to the first standoff.
    transit = run.free.plan(arm.q, hover, timeout=opts.plan_timeout).waypoints
    vias_in: list[FloatArray] = [transit]
    stage_in = [("plan_to", "hover", len(transit) - 1)]
    h_now = list(plan.current)
    for name in names:
        t = cell.trajectories[name]
        j = t.joint_index
        h_from, h_to = h_now[j], plan.target[j]
        contact_in, lift_in = cell.carried(run.contact, t, h_from)
        vias_in.append(_sparse(lift_in))
        stage_in.append(("approach", name, 2))
        steps.append(("free", "", np.concatenate(vias_in), stage_in))
        steps.append(("approach", name, contact_in, None))
        steps.append(("push", name, cell.push_between(run.contact, t, h_from, h_to), None))
        contact_out, lift_out = cell.carried(run.contact, t, h_to)
        steps.append(("rollback", name, contact_out[::-1], None))
        h_now[j] = h_to
        vias_in = [_sparse(lift_out[::-1]), hover[None, :]]
        stage_in = [("rollback", name, 2)]
    steps.append(("free", "", np.concatenate(vias_in), stage_in))
    timings.append(SegmentTiming("plan", "", len(steps), time.perf_counter() - t_plan,
                                 time.perf_counter() - t_plan))  # fmt: skip
    for kind, name, path, stages in steps:
        t0 = time.perf_counter()
        assert path is not None
        q = arm.q
        if kind == "free":
            vias = dedupe(np.concatenate([q[None, :], path[1:]]))
            traj, at = run.free_run(vias, f"free run {stages}")
            t1 = time.perf_counter()
            arm.execute(traj)
            wall = time.perf_counter() - t0
            # Split the wall time between the stages by the vias' passing times.
            bounds, acc = [0.0], 0
            for _, _, n in stages:
                acc += n
                bounds.append(float(at[min(acc, len(at) - 1)]))
            bounds[-1] = traj.duration
            for (st, tr, n), a, b in zip(stages, bounds[:-1], bounds[1:], strict=True):
                share = (b - a) / max(traj.duration, 1e-9)
                timings.append(SegmentTiming(st, tr, n, wall * share, (t1 - t0) * share))
            continue
        if kind == "push":
            traj = run.line(q, path, run.contact, run.push_limits, f"push {name}")
        else:
            traj = run.line(q, path, run.contact, run.contact.limits, f"{kind} {name}")
        t1 = time.perf_counter()
        arm.execute(traj)
        timings.append(SegmentTiming(kind, name, 1, time.perf_counter() - t0, t1 - t0))


def reconfigure(
    arm: Arm,
    gripper: Gripper,
    target_rp: ArrayLike,
    *,
    current: ArrayLike | None = None,
    delta: float = 2.5 * DEG,
    trajectories: Sequence[ReconfigurationTrajectory] | None = None,
    options: ExecutionOptions | None = None,
    spec: GripperSpec | None = None,
    cache: ReconfigurationCache | None = None,
) -> ReconfigurationReport:
    """Plan from the sensed RP angles (or `current`, rad) to `target_rp` (2,),
    rad, rp1 first, with `plan_reconfiguration`, and execute it."""
    spec = spec or GripperSpec()
    if current is None:
        current = gripper.joint_state().h_c[:N_RP]
    # Sensor errors can put a joint on its stop a little outside the range.
    cur = [min(max(float(v), spec.rp.lower), spec.rp.upper) for v in np.ravel(current)]
    tgt = [float(v) for v in np.ravel(target_rp)]
    trajs = default_trajectories(spec=spec) if trajectories is None else tuple(trajectories)
    plan = plan_reconfiguration(cur, tgt, trajs, PlannerOptions(delta=delta), spec)
    return execute_reconfiguration(
        arm, gripper, plan, options=options, trajectories=trajs, cache=cache
    )


__all__ = [
    "PROCESS_CACHE",
    "CacheStats",
    "CellPaths",
    "ExecutionOptions",
    "JointResult",
    "ReconfigurationCache",
    "ReconfigurationFailed",
    "ReconfigurationReport",
    "SegmentTiming",
    "cell_key",
    "execute_reconfiguration",
    "reconfigure",
]
