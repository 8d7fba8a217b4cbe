"""Arm motion: OMPL joint-space paths, Ruckig trajectories, Cartesian lines, execution.

    arm = Arm(driver, obstacles=scene_obstacles(get_scene("workcell").elements))
    arm.move_to(q_goal)                       # or a 4x4 grasp-frame pose (IK first)
    arm.approach(grasp_pose, pregrasp_offset=0.10)

The pipeline of `MotionPlanner.plan`: check start and goal (`PlanningFailed` says
which pair collides or which limit is broken), OMPL (RRTConnect by default) in
joint space with the coal checker; only an exact solution counts (OMPL's `solve`
answers "approximate" when it fails: `haveExactSolutionPath` decides); simplify
(shortcut); Ruckig from rest to rest along each straight segment with
`Synchronization.Phase`, so the trajectory stays on the checked straight lines
(community Ruckig has no offline intermediate waypoints); then the final
time-parameterised trajectory, exactly as it goes to the arm, is re-checked at
steps of at most 1 mm of any robot point and 0.5 deg of any joint. A failed
re-check plans again; after `attempts` tries `PlanningFailed`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from rpgrip.host.arm_driver import ArmDriver, ExecutionReport, JointTrajectory
from rpgrip.host.arm_model import ARM_JOINT_NAMES, N_ARM, ArmModel, IKFailed
from rpgrip.host.cell import Obstacle
from rpgrip.host.collision import CollisionChecker
from rpgrip.host.errors import RpgripError
from rpgrip.host.spec import GRASP_FRAME

FloatArray = NDArray[np.float64]

# KUKA LBR iiwa 7 R800 rated joint speeds (deg/s), the URDF's 10 rad/s is no limit.
IIWA_MAX_VELOCITY = np.radians([98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0])
DENSE_STEP = 1e-3  # m, the most any robot point moves between two re-checked samples
DENSE_ANGLE = math.radians(0.5)  # rad, the most any joint moves between them
PLANNERS = ("RRTConnect", "RRT", "KPIECE1", "BKPIECE1", "LBKPIECE1", "PRM", "RRTstar")


class PlanningFailed(RpgripError):
    """No collision-free path or trajectory was found. `reason` is one of
    'start', 'goal' (invalid: in collision or out of limits), 'no_path' (no exact
    solution in time), 'recheck' (every try cut an obstacle in the dense re-check),
    'trajectory' (Ruckig failed), 'cartesian' (the straight line is not feasible),
    'ik' (no joints reach the pose). Re-plan from elsewhere or change the goal."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class ExecutionFailed(RpgripError):
    """The arm did not finish a trajectory (stopped, aborted, timed out); `report` says how."""

    def __init__(self, message: str, report: ExecutionReport) -> None:
        super().__init__(message)
        self.report = report


@dataclass(frozen=True)
class MotionLimits:
    """Per-joint |velocity| (rad/s), |acceleration| (rad/s^2), |jerk| (rad/s^3)."""

    velocity: FloatArray = field(default_factory=lambda: 0.5 * IIWA_MAX_VELOCITY)
    acceleration: FloatArray = field(default_factory=lambda: np.full(N_ARM, 2.0))
    jerk: FloatArray = field(default_factory=lambda: np.full(N_ARM, 10.0))

    def scaled(self, factor: float) -> MotionLimits:
        return MotionLimits(self.velocity * factor, self.acceleration * factor, self.jerk * factor)


@dataclass
class MotionPlan:
    """A planned motion: the collision-checked waypoints, the trajectory for the
    arm, the Ruckig segments behind it and what it cost."""

    waypoints: FloatArray  # (K, 7) straight joint-space segments between them
    trajectory: JointTrajectory
    segments: list[Trajectory]  # per segment: Ruckig's 1-DoF profile of s in [0, 1]
    segment_starts: FloatArray  # start time of each segment in the trajectory
    timings: dict[str, float] = field(default_factory=dict)  # seconds
    dense_samples: int = 0
    dense_collisions: int = 0
    attempts: int = 1

    def exact(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Ruckig's own (position, velocity, acceleration) at time t (joint-space
        plans; a Cartesian line's trajectory is its samples)."""
        if not self.segments:
            raise ValueError("exact(): this plan has no Ruckig segments (a Cartesian line)")
        t = min(max(t, 0.0), self.trajectory.duration)
        i = int(np.searchsorted(self.segment_starts, t, side="right") - 1)
        i = min(max(i, 0), len(self.segments) - 1)
        seg = self.segments[i]
        sp, sv, sa = seg.at_time(min(t - self.segment_starts[i], seg.duration))
        a, d = self.waypoints[i], self.waypoints[i + 1] - self.waypoints[i]
        return a + sp[0] * d, sv[0] * d, sa[0] * d


# --- time parameterisation ------------------------------------------------------------


def dedupe(waypoints: ArrayLike) -> FloatArray:
    """The waypoints without consecutive repeats (segments of zero length)."""
    w = np.asarray(waypoints, dtype=float)
    keep = [0] + [i for i in range(1, len(w)) if np.abs(w[i] - w[i - 1]).max() > 1e-9]
    return w[keep]


def _ruckig_segment(
    q0: FloatArray, q1: FloatArray, limits: MotionLimits, otg: Ruckig, inp: InputParameter
) -> Trajectory:
    """The path parameter s in [0, 1] of q0 + s (q1 - q0), rest to rest, with every
    joint's limits divided by its share |q1 - q0|: exact phase synchronisation."""
    d = np.abs(q1 - q0)
    moving = d > 1e-12
    inp.current_position = [0.0]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [1.0]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [float((limits.velocity[moving] / d[moving]).min())]
    inp.max_acceleration = [float((limits.acceleration[moving] / d[moving]).min())]
    inp.max_jerk = [float((limits.jerk[moving] / d[moving]).min())]
    traj = Trajectory(1)
    result = otg.calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise PlanningFailed(f"Ruckig could not parameterise a segment ({result})", "trajectory")
    return traj


def time_parameterise(
    waypoints: ArrayLike, limits: MotionLimits | None = None, dt: float = 0.01
) -> tuple[JointTrajectory, list[Trajectory], FloatArray]:
    """Rest-to-rest jerk-limited segments between consecutive waypoints, each
    exactly on its straight line, sampled every `dt` with velocities (the arm
    interpolates a cubic Hermite spline between samples).

    Phase synchronisation is done exactly: Ruckig profiles one DoF, the segment's
    path parameter, under the tightest of the joints' limits scaled by their
    share of the segment. (Ruckig's own `Synchronization.Phase` on 7 DoFs falls
    back to time synchronisation when the limiting joint's profile cannot be
    scaled onto the others, and then leaves the line: measured 0.03 rad.)
    Returns the trajectory, the per-segment 1-DoF Ruckig profiles and their start
    times."""
    lim = limits or MotionLimits()
    w = dedupe(waypoints)
    otg = Ruckig(1)
    inp = InputParameter(1)
    inp.synchronization = Synchronization.Phase
    segments = [_ruckig_segment(w[i], w[i + 1], lim, otg, inp) for i in range(len(w) - 1)]
    times: list[float] = [0.0]
    pos: list[Any] = [w[0]]
    vel: list[Any] = [np.zeros(N_ARM)]
    starts = []
    t0 = 0.0
    for i, seg in enumerate(segments):
        starts.append(t0)
        delta = w[i + 1] - w[i]
        n = max(1, math.ceil(seg.duration / dt))
        for k in range(1, n + 1):
            tk = seg.duration * k / n
            sp, sv, _ = seg.at_time(tk)
            times.append(t0 + tk)
            pos.append(w[i] + sp[0] * delta)
            vel.append(sv[0] * delta)
        pos[-1] = w[i + 1]
        vel[-1] = np.zeros(N_ARM)
        t0 += seg.duration
    if len(times) < 2:  # already there: hold for one step
        times.append(dt)
        pos.append(w[0])
        vel.append(np.zeros(N_ARM))
    return JointTrajectory(times, pos, vel), segments, np.array(starts or [0.0])


# --- dense re-check -------------------------------------------------------------------


class Sweep:
    """The corners of every robot collision body's bounding box (grown by the
    checker's margin), in the frame of the arm joint that carries it: a body's
    points move no further than its box corners, so the largest corner
    displacement between two configurations bounds every robot point's."""

    def __init__(self, checker: CollisionChecker) -> None:
        arm = checker.arm
        model = arm.model
        self.arm = arm
        self.h_c = checker.h_c
        self.joint_ids = [model.getJointId(name) for name in ARM_JOINT_NAMES]
        last = max(self.joint_ids)
        data = model.createData()
        pin.forwardKinematics(model, data, arm.configuration(np.zeros(N_ARM), checker.h_c))
        points: dict[int, list[FloatArray]] = {j: [] for j in self.joint_ids}
        for g in checker.geometry.geometryObjects[: len(checker.robot_names)]:
            if g.parentJoint == 0:
                continue  # fixed to the world
            geom = g.geometry
            geom.computeLocalAABB()
            lo = np.asarray(geom.aabb_local.min_) - checker.margin
            hi = np.asarray(geom.aabb_local.max_) + checker.margin
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                for z in (lo[2], hi[2])])  # fmt: skip
            jmg = g.placement
            j = g.parentJoint
            if j > last:  # a gripper link: rigid on joint 7 at this h_c
                jmg = data.oMi[last].actInv(data.oMi[j]) * jmg
                j = last
            points[j].append(corners @ jmg.rotation.T + jmg.translation)
        self.points = [
            np.concatenate(points[j]) if points[j] else np.zeros((0, 3)) for j in self.joint_ids
        ]

    def joint_frames(self, qs: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World rotations (N, 7, 3, 3) and origins (N, 7, 3) of the arm joints for N
        configurations: a batched chain product when the arm is a serial chain of
        z-axis revolute joints (the iiwa), Pinocchio per configuration otherwise."""
        model = self.arm.model
        n = len(qs)
        rot = np.empty((n, len(self.joint_ids), 3, 3))
        pos = np.empty((n, len(self.joint_ids), 3))
        serial = all(
            model.joints[j].shortname() == "JointModelRZ" and model.parents[j] == prev
            for j, prev in zip(self.joint_ids, [0, *self.joint_ids[:-1]], strict=True)
        )
        if serial:
            r = np.broadcast_to(np.eye(3), (n, 3, 3))
            t = np.zeros((n, 3))
            for k, jid in enumerate(self.joint_ids):
                placement = model.jointPlacements[jid]
                t = t + r @ placement.translation
                r = r @ placement.rotation
                c, s = np.cos(qs[:, k]), np.sin(qs[:, k])
                rz = np.zeros((n, 3, 3))
                rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = c, -s, s, c
                rz[:, 2, 2] = 1.0
                r = r @ rz
                rot[:, k], pos[:, k] = r, t
            return rot, pos
        data = self.arm.data
        full = self.arm.configuration(np.zeros(N_ARM), self.h_c)
        for i, q in enumerate(qs):
            full[self.arm._arm_idx] = q
            pin.forwardKinematics(model, data, full)
            for k, jid in enumerate(self.joint_ids):
                rot[i, k] = data.oMi[jid].rotation
                pos[i, k] = data.oMi[jid].translation
        return rot, pos

    def corners(self, qs: FloatArray) -> FloatArray:
        """(N, P, 3) world corner positions for N arm configurations."""
        rot, pos = self.joint_frames(np.asarray(qs, dtype=float).reshape(-1, N_ARM))
        parts = [
            np.matmul(rot[:, j], pts.T).transpose(0, 2, 1) + pos[:, j, None, :]
            for j, pts in enumerate(self.points)
        ]
        return np.concatenate(parts, axis=1)


def trajectory_positions(traj: JointTrajectory, t: ArrayLike) -> FloatArray:
    """`traj.sample(t)[0]` for many times at once (the same cubic Hermite spline,
    or piecewise linear without velocities), vectorised."""
    x = np.asarray(t, dtype=float)
    times, q, v = traj.times, traj.positions, traj.velocities
    i = np.clip(np.searchsorted(times, x, side="right") - 1, 0, len(times) - 2)
    u = (np.maximum(x, 0.0) - times[i])[:, None]
    h = (times[i + 1] - times[i])[:, None]
    slope = (q[i + 1] - q[i]) / h
    if v is None:
        out = q[i] + u * slope
    else:
        v0, v1 = v[i], v[i + 1]
        b = (3 * slope - 2 * v0 - v1) / h
        a = (v0 + v1 - 2 * slope) / (h * h)
        out = q[i] + u * (v0 + u * (b + u * a))
    out[x >= times[-1]] = q[-1]
    return np.asarray(out, dtype=np.float64)


_eval = trajectory_positions


def dense_times(
    traj: JointTrajectory, sweep: Sweep, step: float = DENSE_STEP, angle: float = DENSE_ANGLE
) -> tuple[FloatArray, FloatArray]:
    """Times (and joint positions) along `traj` with no robot point moving more than
    `step` (bounding-box corners, chord between neighbours) and no joint more than
    `angle` between neighbouring samples."""
    t = np.linspace(0.0, traj.duration, max(2, math.ceil(traj.duration / 0.004) + 1))
    q = _eval(traj, t)
    c = sweep.corners(q)
    for _ in range(30):  # refine until every interval is within the bounds
        disp = np.linalg.norm(np.diff(c, axis=0), axis=2).max(axis=1)
        bad = (disp > step) | (np.abs(np.diff(q, axis=0)).max(axis=1) > angle)
        if not bad.any():
            break
        mids = 0.5 * (t[:-1][bad] + t[1:][bad])
        qm = _eval(traj, mids)
        order = np.argsort(np.concatenate([t, mids]), kind="stable")
        t = np.concatenate([t, mids])[order]
        q = np.concatenate([q, qm])[order]
        c = np.concatenate([c, sweep.corners(qm)])[order]
    # Thin greedily: keep a sample when the running sums since the last kept one (of
    # the largest corner chord, of the largest joint step) would pass a bound; a sum
    # of chords bounds the chord, so both bounds hold between kept samples.
    disp = np.linalg.norm(np.diff(c, axis=0), axis=2).max(axis=1).tolist()
    dq = np.abs(np.diff(q, axis=0)).max(axis=1).tolist()
    keep = [0]
    acc_d = acc_q = 0.0
    for i, (d_i, q_i) in enumerate(zip(disp, dq, strict=True)):
        if acc_d + d_i > step or acc_q + q_i > angle:
            keep.append(i)
            acc_d, acc_q = d_i, q_i
        else:
            acc_d += d_i
            acc_q += q_i
    keep.append(len(t) - 1)
    idx = np.unique(keep)
    return t[idx], q[idx]


def dense_check(
    traj: JointTrajectory, checker: CollisionChecker, sweep: Sweep | None = None
) -> tuple[int, int, float | None]:
    """Re-check `traj` densely: (samples checked, samples in collision, first collision time)."""
    ts, qs = dense_times(traj, sweep or Sweep(checker))
    valid = checker.valid_batch(qs)
    bad = int((~valid).sum())
    first = float(ts[np.flatnonzero(~valid)[0]]) if bad else None
    return len(ts), bad, first


# --- the planner ----------------------------------------------------------------------


def seed_planners(seed: int) -> None:
    """Seed OMPL's random numbers for this process, so that the same seed plans
    the same paths (RRTConnect and the path simplifier draw from them). OMPL
    takes the seed before it makes its first planner: call this first."""
    from ompl import util as ou

    ou.RNG.setSeed(int(seed) % 2_147_483_647 + 1)  # OMPL wants a positive seed


class MotionPlanner:
    """OMPL in the arm's joint space with a `CollisionChecker` as validity checker."""

    def __init__(
        self,
        checker: CollisionChecker,
        *,
        planner: str = "RRTConnect",
        limits: MotionLimits | None = None,
        resolution: float = 0.005,
        range_: float = 0.0,
    ) -> None:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_WARN)

        if planner not in PLANNERS:
            raise ValueError(f"planner {planner!r}: choose one of {', '.join(PLANNERS)}")
        self.checker = checker
        self.arm = checker.arm
        self.limits = limits or MotionLimits()
        self.planner_name = planner
        self._ob, self._og = ob, og
        space = ob.RealVectorStateSpace(N_ARM)
        bounds = ob.RealVectorBounds(N_ARM)
        for i in range(N_ARM):
            bounds.setLow(i, float(self.arm.lower[i]))
            bounds.setHigh(i, float(self.arm.upper[i]))
        space.setBounds(bounds)
        self.space = space
        self.resolution = resolution
        self.range = range_
        self.sweep = Sweep(checker)

    def _valid(self, state: Any) -> bool:
        # OMPL samples and interpolates inside the bounds (the joint limits).
        return self.checker.collision_free([state[i] for i in range(N_ARM)])

    def _setup(self) -> Any:
        ob, og = self._ob, self._og
        ss = og.SimpleSetup(self.space)
        ss.setStateValidityChecker(self._valid)
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(self.resolution)
        planner = getattr(og, self.planner_name)(si)
        if self.range > 0 and hasattr(planner, "setRange"):
            planner.setRange(self.range)
        ss.setPlanner(planner)
        return ss, ob

    def _state(self, q: FloatArray) -> Any:
        st = self.space.allocState()
        st[0:N_ARM] = [float(x) for x in q]
        return st

    def check_endpoints(
        self, q_start: ArrayLike, q_goal: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        qs = np.asarray(q_start, dtype=float)
        qg = np.asarray(q_goal, dtype=float)
        for label, q in (("start", qs), ("goal", qg)):
            if q.shape != (N_ARM,) or not np.isfinite(q).all():
                raise PlanningFailed(f"{label}: expected 7 finite joint values, got {q!r}", label)
            if not self.checker.is_valid(q):
                raise PlanningFailed(
                    f"{label} configuration is invalid: {self.checker.describe(q)}", label
                )
        return qs, qg

    def path(self, q_start: ArrayLike, q_goal: ArrayLike, timeout: float = 1.0) -> FloatArray:
        """Collision-checked, simplified waypoints (K, 7): an exact solution or PlanningFailed."""
        qs, qg = self.check_endpoints(q_start, q_goal)
        ss, _ = self._setup()
        ss.setStartAndGoalStates(self._state(qs), self._state(qg))
        ss.solve(timeout)
        if not ss.haveExactSolutionPath():  # solve() is truthy for an approximate path
            raise PlanningFailed(
                f"{self.planner_name} found no exact path in {timeout:.2f} s "
                f"(status {ss.getLastPlannerStatus()}); the goal may be unreachable",
                "no_path",
            )
        path = ss.getSolutionPath()
        simplifier = self._og.PathSimplifier(ss.getSpaceInformation())
        simplifier.reduceVertices(path)  # shortcut: drop vertices a straight motion skips
        simplifier.collapseCloseVertices(path)
        simplifier.reduceVertices(path)
        states = path.getStates()
        return np.array([[s[i] for i in range(N_ARM)] for s in states])

    def plan(
        self,
        q_start: ArrayLike,
        q_goal: ArrayLike,
        *,
        timeout: float = 1.0,
        attempts: int = 3,
        dt: float = 0.01,
    ) -> MotionPlan:
        """Path, trajectory and dense re-check, retried up to `attempts` times."""
        qs, qg = self.check_endpoints(q_start, q_goal)
        last, reason = "", "no_path"
        spent = {"plan": 0.0, "ruckig": 0.0, "recheck": 0.0}  # summed over the tries
        t_start = time.perf_counter()
        for attempt in range(1, attempts + 1):
            t0 = time.perf_counter()
            try:
                waypoints = dedupe(self.path(qs, qg, timeout))
            except PlanningFailed as exc:  # no exact path this time: a fresh tree may find one
                spent["plan"] += time.perf_counter() - t0
                last, reason = str(exc), exc.reason
                continue
            t1 = time.perf_counter()
            traj, segments, starts = time_parameterise(waypoints, self.limits, dt)
            t2 = time.perf_counter()
            n, bad, first = dense_check(traj, self.checker, self.sweep)
            t3 = time.perf_counter()
            spent["plan"] += t1 - t0
            spent["ruckig"] += t2 - t1
            spent["recheck"] += t3 - t2
            if bad == 0:
                timings = {**spent, "total": t3 - t_start}
                return MotionPlan(waypoints, traj, segments, starts, timings, n, 0, attempt)
            last = f"{bad}/{n} re-checked samples collide (first at {first:.3f} s)"
            reason = "recheck"
        raise PlanningFailed(
            f"no collision-free trajectory in {attempts} tries; last: {last}", reason
        )

    def cartesian_waypoints(
        self,
        q_start: ArrayLike,
        target: ArrayLike,
        *,
        frame: str = GRASP_FRAME,
        step: float = 0.002,
        angle_step: float = math.radians(1.0),
        max_jump: float = 0.05,
        check: bool = True,
    ) -> FloatArray:
        """The joints (K, 7) of `cartesian`'s straight line, IK at every `step`
        (each seeded with the previous), without the trajectory; `check`: every
        point collision-checked with this planner's checker (PlanningFailed
        'start' / 'cartesian'), else pure geometry (the caller checks)."""
        qs = np.asarray(q_start, dtype=float)
        if check and not self.checker.is_valid(qs):
            raise PlanningFailed(f"start is invalid: {self.checker.describe(qs)}", "start")
        m0 = pin.SE3(self.arm.frame_pose(frame, qs))
        goal = np.asarray(target, dtype=float)
        m1 = pin.SE3(goal[:3, :3].copy(), goal[:3, 3].copy())
        delta = pin.log6(m0.actInv(m1)).vector
        dist = float(np.linalg.norm(m1.translation - m0.translation))
        rot = float(np.linalg.norm(delta[3:]))
        n = max(1, math.ceil(max(dist / step, rot / angle_step)))
        q = qs.copy()
        waypoints = [qs.copy()]
        for k in range(1, n + 1):
            s = k / n
            rot_k = m0.rotation @ pin.exp3(delta[3:] * s) if rot > 0 else m0.rotation
            pose = np.eye(4)
            pose[:3, :3] = rot_k
            pose[:3, 3] = (1 - s) * m0.translation + s * m1.translation
            try:
                qn = self.arm.ik(pose, frame, seed=q, restarts=0, iters=50)
            except IKFailed as exc:
                raise PlanningFailed(
                    f"Cartesian line: no IK at {s:.0%} of the way ({exc})", "cartesian"
                ) from None
            if np.abs(qn - q).max() > max_jump:
                raise PlanningFailed(
                    f"Cartesian line: joints jump {np.abs(qn - q).max():.3f} rad at {s:.0%} "
                    "of the way (near a singularity or a limit)",
                    "cartesian",
                )
            if check and not self.checker.is_valid(qn):
                raise PlanningFailed(
                    f"Cartesian line: collision at {s:.0%} of the way: {self.checker.describe(qn)}",
                    "cartesian",
                )
            waypoints.append(qn)
            q = qn
        return np.array(waypoints)

    def cartesian(
        self,
        q_start: ArrayLike,
        target: ArrayLike,
        *,
        frame: str = GRASP_FRAME,
        step: float = 0.002,
        angle_step: float = math.radians(1.0),
        max_jump: float = 0.05,
        dt: float = 0.01,
    ) -> MotionPlan:
        """A straight line of `frame` (position linear, orientation geodesic) from
        where it is at q_start to `target`, IK at every `step`; PlanningFailed
        ('cartesian') if a step has no IK nearby, jumps, or collides."""
        t0 = time.perf_counter()
        w = self.cartesian_waypoints(
            q_start, target, frame=frame, step=step, angle_step=angle_step, max_jump=max_jump
        )
        t1 = time.perf_counter()
        traj, segments, starts = _path_trajectory(w, self.limits, dt)
        t2 = time.perf_counter()
        n_s, bad, first = dense_check(traj, self.checker, self.sweep)
        t3 = time.perf_counter()
        if bad:
            raise PlanningFailed(
                f"Cartesian line: {bad}/{n_s} re-checked samples collide (first at {first:.3f} s)",
                "cartesian",
            )
        timings = {"plan": t1 - t0, "ruckig": t2 - t1, "recheck": t3 - t2, "total": t3 - t0}
        return MotionPlan(w, traj, segments, starts, timings, n_s, 0, 1)


def _path_trajectory(
    waypoints: FloatArray, limits: MotionLimits, dt: float
) -> tuple[JointTrajectory, list[Trajectory], FloatArray]:
    """One jerk-limited profile of the path parameter along a dense polyline
    (a Cartesian line): s(t) from a 1-DoF Ruckig, q = polyline(s). The path
    speed is limited so every joint stays within half its limits (the polyline's
    corners are tiny for a straight line)."""
    seg = np.diff(waypoints, axis=0)
    lengths = np.abs(seg).max(axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(lengths)])
    total = float(s_knots[-1])
    if total <= 1e-12:
        return time_parameterise(waypoints[:1].repeat(2, axis=0), limits, dt)
    slope = np.abs(seg / np.maximum(lengths, 1e-12)[:, None]).max(axis=0)  # |dq/ds| <= 1
    slope = np.maximum(slope, 1e-9)
    otg, inp = Ruckig(1), InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [total]
    inp.max_velocity = [float((limits.velocity / slope).min())]
    inp.max_acceleration = [float((0.5 * limits.acceleration / slope).min())]
    inp.max_jerk = [float((0.5 * limits.jerk / slope).min())]
    prof = Trajectory(1)
    if otg.calculate(inp, prof) not in (Result.Working, Result.Finished):
        raise PlanningFailed("Ruckig could not parameterise the Cartesian line", "trajectory")
    n = max(2, math.ceil(prof.duration / dt) + 1)
    times = np.linspace(0.0, prof.duration, n)
    pos, vel = [], []
    for t in times:
        s, ds, _ = prof.at_time(float(t))
        i = int(min(np.searchsorted(s_knots, s[0], side="right") - 1, len(seg) - 1))
        u = (s[0] - s_knots[i]) / max(lengths[i], 1e-12)
        pos.append(waypoints[i] + u * seg[i])
        vel.append(seg[i] / max(lengths[i], 1e-12) * ds[0])
    vel[0] = vel[-1] = np.zeros(N_ARM)
    pos[-1] = waypoints[-1]
    return JointTrajectory(times, pos, vel), [], np.array([0.0])


def blended_trajectory(
    vias: ArrayLike,
    limits: MotionLimits,
    *,
    blend: float = 0.1,
    step: float = 1e-3,
    dt: float = 0.01,
) -> tuple[JointTrajectory, FloatArray]:
    """One time-parameterisation along the joint-space polyline through `vias`
    that does not stop at them (community Ruckig has no intermediate waypoints).

    Each interior corner is rounded: from `d` before the via to `d` after it the
    path is a quadratic Bezier with the via as control point, d = min(`blend`,
    0.4 x either adjacent segment's length) (rad, Euclidean in joint space); it
    passes within d/2 of the via, tangent-continuous. The path is sampled every
    `step` and its speed is the largest that every joint's velocity limit, a
    centripetal acceleration of at most half each joint's acceleration limit
    and a tangential one of at most the other half allow (forward and backward
    passes), from rest to rest: acceleration-limited, not jerk-limited. The
    rounded path leaves the polyline, so re-check it (`dense_check`). Returns
    the trajectory (samples every `dt`, with velocities) and the time at which
    it passes each via (the middle of its blend)."""
    v = dedupe(vias)
    if len(v) < 2:
        traj, _, _ = time_parameterise(v[:1].repeat(2, axis=0), limits, dt)
        return traj, np.zeros(len(v))
    seg = np.diff(v, axis=0)
    length = np.linalg.norm(seg, axis=1)
    u = seg / length[:, None]
    n = len(v)
    d = np.zeros(n)
    for i in range(1, n - 1):
        d[i] = min(blend, 0.4 * length[i - 1], 0.4 * length[i])
    points: list[FloatArray] = [v[0]]
    via_index = [0]
    for i in range(n - 1):
        a = v[i] + d[i] * u[i]
        b = v[i + 1] - d[i + 1] * u[i]
        m = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        points.extend(a + (b - a) * (k / m) for k in range(1, m + 1))
        if i + 1 < n - 1:
            c = v[i + 1] + d[i + 1] * u[i + 1]
            m = max(2, 2 * math.ceil(d[i + 1] / step))
            for k in range(1, m + 1):
                t = k / m
                points.append((1 - t) ** 2 * b + 2 * (1 - t) * t * v[i + 1] + t * t * c)
                if 2 * k == m:
                    via_index.append(len(points) - 1)
    via_index.append(len(points) - 1)
    p = np.array(points)
    ds = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], ds > 1e-12])
    remap = np.cumsum(keep) - 1
    p = p[keep]
    via_index = [int(remap[i]) for i in via_index]
    ds = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    d1 = np.abs(np.gradient(p, s, axis=0))
    d2 = np.abs(np.gradient(np.gradient(p, s, axis=0), s, axis=0))
    vel, acc = limits.velocity, limits.acceleration
    cap = np.minimum(
        (vel / np.maximum(d1, 1e-9)).min(axis=1),
        np.sqrt((0.5 * acc / np.maximum(d2, 1e-9)).min(axis=1)),
    )
    a_path = (0.5 * acc / np.maximum(d1, 1e-9)).min(axis=1)
    a_seg = np.minimum(a_path[:-1], a_path[1:]).tolist()
    sp = cap.tolist()
    sp[0] = sp[-1] = 0.0
    dsl = ds.tolist()
    for k in range(len(dsl)):  # forward: accelerate at most a
        sp[k + 1] = min(sp[k + 1], math.sqrt(sp[k] ** 2 + 2 * a_seg[k] * dsl[k]))
    for k in range(len(dsl) - 1, -1, -1):  # backward: brake at most a
        sp[k] = min(sp[k], math.sqrt(sp[k + 1] ** 2 + 2 * a_seg[k] * dsl[k]))
    speed = np.array(sp)
    dts = 2 * ds / np.maximum(speed[:-1] + speed[1:], 1e-12)
    knots = np.concatenate([[0.0], np.cumsum(dts)])
    total = float(knots[-1])
    times = np.linspace(0.0, total, max(2, math.ceil(total / dt) + 1))
    ki = np.clip(np.searchsorted(knots, times, side="right") - 1, 0, len(ds) - 1)
    tau = times - knots[ki]
    a_k = (speed[ki + 1] ** 2 - speed[ki] ** 2) / (2 * ds[ki])
    s_t = np.minimum(s[ki] + speed[ki] * tau + 0.5 * a_k * tau**2, s[ki + 1])
    v_t = np.maximum(speed[ki] + a_k * tau, 0.0)
    j = np.clip(np.searchsorted(s, s_t, side="right") - 1, 0, len(ds) - 1)
    frac = ((s_t - s[j]) / ds[j])[:, None]
    step_q = p[j + 1] - p[j]
    pos = p[j] + frac * step_q
    velo = step_q / ds[j][:, None] * v_t[:, None]
    pos[-1], velo[0], velo[-1] = p[-1], 0.0, 0.0
    return JointTrajectory(times, pos, velo), knots[via_index]


# --- the arm --------------------------------------------------------------------------


LIMIT_SLACK = 0.01  # rad


class Arm:
    """The arm as a script uses it: plan, parameterise, check and execute
    through an `ArmDriver` (the simulator's or a real arm's)."""

    def __init__(
        self,
        driver: ArmDriver,
        *,
        model: ArmModel | None = None,
        obstacles: Sequence[Obstacle] = (),
        h_c: ArrayLike | None = None,
        limits: MotionLimits | None = None,
        planner: str = "RRTConnect",
        margin: float = 0.005,
    ) -> None:
        self.driver = driver
        self.model = model or ArmModel()
        self.scene = list(obstacles)
        self.target: Obstacle | None = None
        self.margin = margin
        self.planner_name = planner
        self._h_c = None if h_c is None else np.asarray(h_c, dtype=float).copy()
        self._limits = limits
        self._build()
        self.rng = np.random.default_rng(0)

    @property
    def obstacles(self) -> list[Obstacle]:
        """What every motion avoids: the cell's bodies and the target, if one is set."""
        return self.scene + ([self.target] if self.target is not None else [])

    def _build(self) -> None:
        self.checker = CollisionChecker(self.model, self.obstacles, h_c=self._h_c,
                                        margin=self.margin)  # fmt: skip
        self.planner = MotionPlanner(self.checker, planner=self.planner_name, limits=self._limits)
        if self.target is None:
            self.target_checker, self._target_planner = self.checker, self.planner
        else:
            self.target_checker = CollisionChecker(self.model, self.scene, h_c=self._h_c,
                                                   margin=self.margin)  # fmt: skip
            self._target_planner = MotionPlanner(
                self.target_checker, planner=self.planner_name, limits=self._limits
            )

    def set_hand(self, h_c: ArrayLike) -> None:
        """The gripper's joints for the next plans (its links are checked as they are)."""
        self._h_c = np.asarray(h_c, dtype=float).copy()
        self._limits = self.planner.limits
        self._build()

    def set_target(self, target: Obstacle | None) -> None:
        """The object about to be grasped (a box round its cloud), or None. Every
        motion avoids it (the transits, the reconfiguration's moves: an arm that
        swings through it knocks it away), except those that reach into it: the
        straight line onto the grasp and the lift holding it (`move_line(...,
        into_target=True)`); `target_checker` is the checker without it (for the
        grasp pose's IK)."""
        self.target = target
        self._limits = self.planner.limits
        self._build()

    @property
    def q(self) -> FloatArray:
        """The measured joints. A joint that a trajectory ending at its limit left a
        hair beyond it (tracking error, < LIMIT_SLACK) reads as at the limit, so the
        next plan can start there; anything further out stays out (and is refused)."""
        q = np.array(self.driver.joint_state().q, dtype=float)
        lo, hi = self.model.lower, self.model.upper
        near = (q > lo - LIMIT_SLACK) & (q < hi + LIMIT_SLACK)
        return np.where(near, np.clip(q, lo, hi), q)

    def solve_ik(self, pose: ArrayLike, frame: str = GRASP_FRAME) -> FloatArray:
        """Collision-free joints for `pose`, the nearest the current joints first."""
        try:
            return self.model.ik(
                pose, frame, seed=self.q, accept=self.checker.is_valid, rng=self.rng
            )
        except IKFailed as exc:
            raise PlanningFailed(str(exc), "ik") from exc

    def plan_to(self, target: ArrayLike, *, timeout: float = 1.0) -> MotionPlan:
        """Plan from the arm's current joints to joints (7,) or a pose (4x4 grasp frame)."""
        goal = np.asarray(target, dtype=float)
        if goal.shape == (4, 4):
            goal = self.solve_ik(goal)
        return self.planner.plan(self.q, goal, timeout=timeout)

    def execute(
        self, motion: MotionPlan | JointTrajectory, timeout: float | None = None
    ) -> ExecutionReport:
        """Run a trajectory to its end, or raise ExecutionFailed with the report."""
        traj = motion.trajectory if isinstance(motion, MotionPlan) else motion
        traj.check_limits(self.driver.limits)
        report = self.driver.execute(traj, timeout=timeout or 4 * traj.duration + 5.0)
        if not report.finished:
            raise ExecutionFailed(
                f"trajectory not finished: {report.status.value} ({report.message})", report
            )
        return report

    def move_to(self, target: ArrayLike, *, timeout: float = 1.0) -> ExecutionReport:
        return self.execute(self.plan_to(target, timeout=timeout))

    def move_line(
        self, pose: ArrayLike, *, frame: str = GRASP_FRAME, into_target: bool = False
    ) -> ExecutionReport:
        """A straight Cartesian line of `frame` to `pose`; `into_target`: the target
        (`set_target`) is not an obstacle for it (the hand reaches round it)."""
        planner = self._target_planner if into_target else self.planner
        return self.execute(planner.cartesian(self.q, pose, frame=frame))

    def approach(
        self, grasp_pose: ArrayLike, pregrasp_offset: float = 0.10
    ) -> list[ExecutionReport]:
        """Plan to the pre-grasp (`pregrasp_offset` m back along the palm normal,
        the grasp frame's -z) round the target, then a straight line onto the grasp
        pose (where the hand meets the target)."""
        grasp = np.asarray(grasp_pose, dtype=float)
        pre = grasp.copy()
        pre[:3, 3] = grasp[:3, 3] - pregrasp_offset * grasp[:3, 2]
        first = self.move_to(pre)
        return [first, self.move_line(grasp, into_target=True)]


__all__ = [
    "Arm",
    "ExecutionFailed",
    "MotionLimits",
    "MotionPlan",
    "MotionPlanner",
    "PlanningFailed",
    "Sweep",
    "blended_trajectory",
    "dense_check",
    "dense_times",
    "seed_planners",
    "time_parameterise",
    "trajectory_positions",
]
