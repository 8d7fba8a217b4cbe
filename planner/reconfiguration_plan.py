"""Planning for RP joint re-configuration (paper section IV.C, eq. 9 and 10).

The RP joints have no motor: the arm turns one by pushing a finger against the
fixture post, with the tendon slack (latch retracted). Everything here is pure
geometry on wrist (palm frame) poses in the world frame; executing the
waypoints is the arm's job (`rpgrip.host.motion`).

- `ReconfigurationTrajectory` is the paper's tuple T = (h_begin, h_end,
  reconfiguration waypoints a^R, approach waypoints a^A), with
  a^A[-1] == a^R[0] (eq. 10).
- `ReconfigurationTrajectory.interpolate` is f^int (eq. 9): the waypoint a* for
  a target angle, linear in the distance travelled along a^R, exact at both
  ends (f^int(h_begin) = a^R[0], f^int(h_end) = a^R[-1]).
- `default_trajectories` builds the four trajectories (increase / decrease for
  rp1 and rp2) from `FixtureGeometry`, one dataclass of named parameters,
  relative to the fixture pose of the work cell (`rpgrip.host.cell`).
- `plan_reconfiguration` selects at most two trajectories (tolerance delta),
  orders them, runs each push from f^int(current) to f^int(target), leads the
  approach to f^int(current) (the pre-contact waypoints carried along, so the
  finger comes in from the free side whatever the present angle), retreats
  from the post along the contact normal and rolls the approach back, and
  shortens the approach waypoints that consecutive trajectories share. Its
  output, `ReconfigurationPlan.segments`, is the ordered list of waypoint
  sequences to execute open loop (`rpgrip.planner.reconfiguration_executor`), each marked
  approach / push / rollback, every one starting where the previous one ended
  (paper Fig. 12).

Push model. Finger m's RP joint turns the finger about its own long axis (+z
of the finger frame, `rpgrip.host.spec`). The straight finger touches the
vertical post with a side face (+-y of the finger frame, along the flexion
axis, so the push does not flex the finger) near its distal link, `lever_arm`
off the finger axis. The finger axis is tilted `tilt` from vertical about that
face normal (the face stays parallel to the post's tangent plane; see
`FixtureGeometry` for why). Rotating the palm about that finger's axis while
the post holds the finger still changes the RP angle one to one, so the palm
pose is an exact function of the RP angle: the palm centre moves on a circle
of radius `palm_radius` and the orientation turns at the same rate, hence the
paper's linear assumption holds exactly.

Rollback. The paper reverses the push. Here that would turn the joint back:
turning back, the palm takes the unlatched finger with it (friction), and the
finger's section spinning in place (corners 12.8 mm off its axis) sweeps
through the post, whose surface is 11.4 mm from that axis with the defaults,
so the post drags the finger back. The plan first retreats along the contact
normal (the pre-contact waypoint at the target angle), then lifts and returns
to the hover pose.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from rpgrip.host.cell import Cell, Pose, default_cell
from rpgrip.host.spec import DEG, N_RP, GripperSpec, rp_direction
from rpgrip.planner.errors import PlannerError

# --- Errors ------------------------------------------------------------------------------


class ReconfigurationError(PlannerError):
    """An RP joint re-configuration cannot be planned as asked."""


class RPTargetOutOfRange(ReconfigurationError):
    """A target (or current) RP angle is outside the joint's range (0..90 deg) or
    not finite: clip the grasp's configuration to the range, or re-estimate the
    current angles."""


class TrajectoryError(ReconfigurationError):
    """A reconfiguration trajectory is malformed (too few waypoints, the approach
    does not end where the push starts, zero length, h_begin == h_end)."""


class NoTrajectoryError(ReconfigurationError):
    """No trajectory moves this RP joint in the needed direction over the needed
    range: add one (see `default_trajectories`)."""


# --- Poses -------------------------------------------------------------------------------


def pose_distance(a: Pose, b: Pose, rotation_weight: float) -> float:
    """Euclidean distance in position plus `rotation_weight` (m/rad) times the
    rotation angle between the two orientations."""
    dp = float(np.linalg.norm(np.subtract(a.position, b.position)))
    ra, rb = Rotation.from_quat(a.quaternion), Rotation.from_quat(b.quaternion)
    return dp + rotation_weight * float((ra.inv() * rb).magnitude())


def _lerp_pose(a: Pose, b: Pose, t: float) -> Pose:
    pos = (1.0 - t) * np.asarray(a.position) + t * np.asarray(b.position)
    slerp = Slerp([0.0, 1.0], Rotation.from_quat([a.quaternion, b.quaternion]))
    q = slerp([t]).as_quat()[0]
    return Pose(
        (float(pos[0]), float(pos[1]), float(pos[2])),
        (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
    )


def poses_close(a: Pose, b: Pose, tol: float = 1e-9) -> bool:
    """Same position within `tol` m and same rotation within `tol` rad."""
    return pose_distance(a, b, 1.0) <= tol


# --- The trajectory tuple (eq. 10) and its interpolator (eq. 9) ---------------------------


@dataclass(frozen=True)
class ReconfigurationTrajectory:
    """T = (h_begin, h_end, a^R, a^A) for one RP joint (`finger` 1 or 2).

    Executing the whole of `reconfiguration` brings the RP joint from any angle
    between h_begin and h_end to h_end; `approach` leads collision-free to its
    first waypoint (approach[-1] == reconfiguration[0]). Angles in radians."""

    name: str
    finger: int
    h_begin: float
    h_end: float
    reconfiguration: tuple[Pose, ...]
    approach: tuple[Pose, ...]
    rotation_weight: float = 0.05  # m/rad, for distances along the trajectory

    def __post_init__(self) -> None:
        if self.finger not in (1, 2):
            raise TrajectoryError(f"{self.name}: finger {self.finger} has no RP joint (1 or 2)")
        if (
            not (math.isfinite(self.h_begin) and math.isfinite(self.h_end))
            or self.h_begin == self.h_end
        ):
            raise TrajectoryError(f"{self.name}: h_begin and h_end must be finite and differ")
        if len(self.reconfiguration) < 2:
            raise TrajectoryError(f"{self.name}: a reconfiguration needs at least 2 waypoints")
        if len(self.approach) < 1:
            raise TrajectoryError(f"{self.name}: an approach needs at least 1 waypoint")
        if not poses_close(self.approach[-1], self.reconfiguration[0], 1e-6):
            raise TrajectoryError(
                f"{self.name}: the approach must end at the first reconfiguration waypoint"
            )
        if self.cumulative_lengths()[-1] <= 0.0:
            raise TrajectoryError(f"{self.name}: the reconfiguration waypoints do not move")

    @property
    def increasing(self) -> bool:
        return self.h_end > self.h_begin

    @property
    def joint_index(self) -> int:
        """Index of this RP joint in the RP angle vector (and in h_c)."""
        return self.finger - 1

    def covers(self, h: float) -> bool:
        lo, hi = sorted((self.h_begin, self.h_end))
        return lo - 1e-12 <= h <= hi + 1e-12

    def cumulative_lengths(self) -> NDArray[np.float64]:
        w = self.reconfiguration
        steps = [pose_distance(w[i], w[i + 1], self.rotation_weight) for i in range(len(w) - 1)]
        return np.concatenate([[0.0], np.cumsum(steps)])

    def _locate(self, h: float) -> tuple[int, float]:
        """Segment i and fraction t in it where the angle h is reached."""
        if not self.covers(h):
            raise RPTargetOutOfRange(
                f"{self.name}: {h / DEG:.2f} deg is outside its range "
                f"{self.h_begin / DEG:.1f}..{self.h_end / DEG:.1f} deg"
            )
        s = (h - self.h_begin) / (self.h_end - self.h_begin)
        lengths = self.cumulative_lengths()
        target = min(max(s, 0.0), 1.0) * lengths[-1]
        i = int(np.searchsorted(lengths, target, side="right")) - 1
        i = min(max(i, 0), len(lengths) - 2)
        seg = lengths[i + 1] - lengths[i]
        t = 0.0 if seg <= 0.0 else (target - lengths[i]) / seg
        return i, min(max(t, 0.0), 1.0)

    def interpolate(self, h: float) -> Pose:
        """f^int (eq. 9): the waypoint a* at which the joint reaches h."""
        i, t = self._locate(h)
        w = self.reconfiguration
        if t <= 0.0:
            return w[i]
        if t >= 1.0:
            return w[i + 1]
        return _lerp_pose(w[i], w[i + 1], t)

    def reconfiguration_between(self, h_from: float, h_to: float) -> tuple[Pose, ...]:
        """The push from f^int(h_from) to f^int(h_to), through the waypoints
        between: a push starts where the joint is now, not at a^R[0] (there the
        finger would be put into the post when h_from != h_begin)."""
        i0, t0 = self._locate(h_from)
        i1, t1 = self._locate(h_to)
        if self.increasing != (h_to > h_from) and h_to != h_from:
            raise RPTargetOutOfRange(
                f"{self.name}: turns the joint from {self.h_begin / DEG:.0f} towards "
                f"{self.h_end / DEG:.0f} deg, not from {h_from / DEG:.1f} to {h_to / DEG:.1f}"
            )
        w = self.reconfiguration
        start, end = self.interpolate(h_from), self.interpolate(h_to)
        first = i0 + 1 if t0 < 1.0 else i0 + 2
        last = i1 if t1 > 0.0 else i1 - 1
        out = [start, *w[first : last + 1], end]
        pruned = [out[0]]
        for pose in out[1:]:
            if not poses_close(pose, pruned[-1], 1e-12):
                pruned.append(pose)
        return tuple(pruned) if len(pruned) > 1 else (start, start)

    def approach_to(self, h: float) -> tuple[Pose, ...]:
        """The approach to f^int(h): the first waypoint (shared between
        trajectories) as it is, every later one carried along with the push
        start (the same world displacement from f^int(h) as from a^R[0]), so
        the last step moves into contact from the free side at the joint's
        present angle."""
        end = self.interpolate(h)
        if len(self.approach) == 1:
            return (end,)
        ref = _mat(self.reconfiguration[0])
        moved = [Pose.from_matrix(_mat(a) @ np.linalg.inv(ref) @ _mat(end))
                 for a in self.approach[1:-1]]  # fmt: skip
        return (self.approach[0], *moved, end)

    def reconfiguration_to(self, h: float) -> tuple[Pose, ...]:
        """The reconfiguration waypoints cut at f^int(h): a^R[0], ..., a*."""
        i, t = self._locate(h)
        w = self.reconfiguration
        head = w[: i + 1]
        end = self.interpolate(h)
        if t <= 0.0:
            return head if len(head) > 1 else (w[0], w[0])
        return (*head, end)


# --- The four default trajectories, from named parameters ---------------------------------


@dataclass(frozen=True)
class FixtureGeometry:
    """Where and how the fingers are pushed against the fixture post.

    Defaults are the default cell's (`FixtureGeometry.of(cell)` for another). Yaws are the world
    angle of the pushed finger's frame +x (before the tilt) while it touches
    the post; they pick which side of the post the palm stays on and were
    chosen so the palm stays between the post and the arm base.

    `tilt`: the post stands 0.39 m from the iiwa's base and only 0.16 m high;
    with the palm straight down just above it the wrist would sit closer to the
    shoulder than the elbow's 120 deg limit allows (IK finds no solution for
    any push pose). Tilting the finger axis about the contact normal (finger
    y) keeps the finger's side face parallel to the post's tangent plane, so
    the contact is the same face-on-cylinder line, and leans the palm normal
    towards the arm base, which puts the wrist out of the elbow's way."""

    fixture_xy: tuple[float, float] = default_cell().fixture.position
    fixture_radius: float = default_cell().fixture.radius
    fixture_top_z: float = default_cell().table_top_z + default_cell().fixture.height
    tilt: float = 30.0 * DEG  # finger axis from vertical, about the contact normal
    contact_along: float = 0.125  # m, from the finger base along its axis (distal link)
    contact_depth: float = 0.010  # m, that contact point below the post top
    lever_arm: float = 0.008  # m, contact off the finger axis, along finger -x (outer half)
    push_overlap: float = 0.0  # m, the post this much inside the touching distance: presses
    standoff: float = 0.020  # m, pre-contact waypoint backed off along the contact normal
    clearance: float = 0.040  # m, every fingertip this far above the post top above the contact
    # m, the shared hover pose's palm above the post top; None: as low as keeps
    # every open fingertip `clearance` above the post top (at any RP angle), the
    # level of the approaches' lift waypoints, so the way from the hover pose to
    # them neither climbs nor dives
    hover_height: float | None = None
    finger_yaw: dict[str, float] = field(
        default_factory=lambda: {
            "rp1_increase": 180.0 * DEG,
            "rp1_decrease": 180.0 * DEG,
            "rp2_increase": 180.0 * DEG,
            "rp2_decrease": 180.0 * DEG,
        }
    )
    step: float = 5.0 * DEG  # spacing of the reconfiguration waypoints
    rotation_weight: float = 0.05  # m/rad, distances along trajectories

    @classmethod
    def of(cls, cell: Cell, **overrides: Any) -> FixtureGeometry:
        """The geometry of `cell`'s fixture (other fields as given, or default)."""
        f = cell.fixture
        return cls(fixture_xy=f.position, fixture_radius=f.radius,
                   fixture_top_z=cell.table_top_z + f.height, **overrides)  # fmt: skip


def _mat(pose: Pose) -> NDArray[np.float64]:
    return np.asarray(pose.matrix, dtype=float)


def _rz(a: float) -> NDArray[np.float64]:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("z", a).as_matrix()
    return m


def _ry(a: float) -> NDArray[np.float64]:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("y", a).as_matrix()
    return m


def _trans(x: float, y: float, z: float) -> NDArray[np.float64]:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


_PALM_DOWN = np.diag([1.0, -1.0, -1.0, 1.0])  # rotation by pi about x: +z points down


def finger_in_palm(spec: GripperSpec, finger: int, h: float) -> NDArray[np.float64]:
    """palm_M_finger-base at RP angle h (as the URDF: mount, yaw phi + pi, turn about +z)."""
    phi = spec.finger_angles[finger]
    mount = _trans(spec.palm_radius * math.cos(phi), spec.palm_radius * math.sin(phi), 0.0)
    return mount @ _rz(phi + math.pi) @ _rz(rp_direction(finger) * h)


def contact_side(finger: int, increasing: bool) -> int:
    """Which side face (+1: finger +y, -1: finger -y) touches the post: the
    same one both ways (`contact_x` picks the half of it).

    The finger is held when the palm's turn w about the finger axis presses the
    contact (x, side * touch) into the post: w * x * side > 0. The held finger
    turns by -w relative to the palm, dh = -rp_direction * w, so an increase
    needs w = -rp_direction: x * side < 0 (x = -lever_arm, side = rp_direction),
    a decrease x * side > 0 (x = +lever_arm, the same face). Same face both
    ways: the post sits on the same side of the hand, which keeps the other RP
    finger clear of it (with the other face it hangs in the way, measured)."""
    return int(rp_direction(finger))


def contact_x(geom: FixtureGeometry, increasing: bool) -> float:
    """Finger x of the contact: -lever_arm (back half of the face) to increase,
    +lever_arm (pad half) to decrease; see `contact_side`."""
    return -geom.lever_arm if increasing else geom.lever_arm


def post_in_finger(
    geom: FixtureGeometry, spec: GripperSpec, side: int, increasing: bool = True
) -> NDArray[np.float64]:
    """The point of the post's axis the finger frame is placed by: beside the
    side face at the touching distance, `lever_arm` off the axis, `contact_along`
    down the finger (homogeneous, finger frame)."""
    touch = spec.body.link_width / 2 + geom.fixture_radius - geom.push_overlap
    return np.array([contact_x(geom, increasing), side * touch, geom.contact_along, 1.0])


def pushed_finger_pose(
    geom: FixtureGeometry, spec: GripperSpec, finger: int, increasing: bool, yaw: float
) -> NDArray[np.float64]:
    """World pose of the pushed finger's frame while it touches the post: it
    does not move during a push (the post holds it), whatever the RP angle."""
    rot = _rz(yaw) @ _PALM_DOWN @ _ry(geom.tilt)
    c = rot @ post_in_finger(geom, spec, contact_side(finger, increasing), increasing)
    target = np.array([*geom.fixture_xy, geom.fixture_top_z - geom.contact_depth])
    rot[:3, 3] = target - c[:3]
    return rot


def _push_pose(
    geom: FixtureGeometry, spec: GripperSpec, finger: int, increasing: bool, yaw: float, h: float
) -> Pose:
    """Palm pose in the world with the finger at RP angle h touching the post."""
    world_finger = pushed_finger_pose(geom, spec, finger, increasing, yaw)
    return Pose.from_matrix(world_finger @ np.linalg.inv(finger_in_palm(spec, finger, h)))


def _shifted(pose: Pose, d: NDArray[np.float64]) -> Pose:
    p = np.asarray(pose.position) + d
    return Pose((float(p[0]), float(p[1]), float(p[2])), pose.quaternion)


def _lowest_fingertip(spec: GripperSpec, palm: Pose) -> float:
    """World z below which no straight fingertip reaches, at any RP angle: the
    lowest tip centre less the link section's half diagonal."""
    length = sum(spec.link_lengths)
    radius = math.hypot(spec.body.link_thickness, spec.body.link_width) / 2
    m = _mat(palm)
    r = spec.palm_radius
    tips = [
        m @ np.array([r * math.cos(a), r * math.sin(a), length, 1.0]) for a in spec.finger_angles
    ]
    return float(min(t[2] for t in tips) - radius)


def hover_pose(geom: FixtureGeometry, spec: GripperSpec | None = None) -> Pose:
    """The approach waypoint all four trajectories share: `hover_height` above
    the post top (None: its lowest fingertip `clearance` above it), over the
    middle of the pushes, oriented as their mean (so the lines from it to every
    push are short rotations)."""
    spec = spec or GripperSpec()
    rp = spec.rp
    poses = []
    for finger in (1, 2):
        for inc in (True, False):
            yaw = geom.finger_yaw[f"rp{finger}_{'increase' if inc else 'decrease'}"]
            poses += [_push_pose(geom, spec, finger, inc, yaw, h) for h in (rp.lower, rp.upper)]
    rot = Rotation.from_quat([p.quaternion for p in poses]).mean()
    xy = np.mean([p.position[:2] for p in poses], axis=0)
    m = np.eye(4)
    m[:3, :3] = rot.as_matrix()
    m[:3, 3] = (xy[0], xy[1], geom.fixture_top_z)
    if geom.hover_height is not None:
        m[2, 3] += geom.hover_height
    else:  # lift the palm until its lowest fingertip is `clearance` above the post top
        m[2, 3] += geom.clearance - (_lowest_fingertip(spec, Pose.from_matrix(m)) - m[2, 3])
    return Pose.from_matrix(m)


def make_trajectory(
    geom: FixtureGeometry, spec: GripperSpec, finger: int, increasing: bool, name: str | None = None
) -> ReconfigurationTrajectory:
    """One T_k: push finger `finger` over its whole range, up or down."""
    rp = spec.rp
    name = name or f"rp{finger}_{'increase' if increasing else 'decrease'}"
    yaw = geom.finger_yaw[name]
    h_begin, h_end = (rp.lower, rp.upper) if increasing else (rp.upper, rp.lower)
    n = max(1, math.ceil(abs(h_end - h_begin) / geom.step - 1e-9))
    angles = np.linspace(h_begin, h_end, n + 1)
    push = tuple(_push_pose(geom, spec, finger, increasing, yaw, float(h)) for h in angles)
    # Back off along the contact normal (finger side * y, in the world) for the pre-contact.
    side = contact_side(finger, increasing)
    normal = side * pushed_finger_pose(geom, spec, finger, increasing, yaw)[:3, 1]
    standoff = _shifted(push[0], -geom.standoff * normal)
    # Straight up until every fingertip clears the post top, at any push angle
    # (approach_to moves this waypoint with the push start).
    lowest = min(_lowest_fingertip(spec, w) for w in push)
    lift = max(0.0, geom.fixture_top_z + geom.clearance - lowest)
    above = _shifted(standoff, np.array([0.0, 0.0, lift]))
    approach = (hover_pose(geom, spec), above, standoff, push[0])
    return ReconfigurationTrajectory(
        name, finger, h_begin, h_end, push, approach, geom.rotation_weight
    )


def default_trajectories(
    geom: FixtureGeometry | None = None, spec: GripperSpec | None = None
) -> tuple[ReconfigurationTrajectory, ...]:
    """The four trajectories: rp1 increase / decrease, rp2 increase / decrease."""
    geom = geom or FixtureGeometry()
    spec = spec or GripperSpec()
    return tuple(make_trajectory(geom, spec, f, inc) for f in (1, 2) for inc in (True, False))


# --- Selection (eq. 10 and the text after it) ----------------------------------------------


class SegmentKind(StrEnum):
    APPROACH = "approach"
    PUSH = "push"
    ROLLBACK = "rollback"


@dataclass(frozen=True)
class Segment:
    """One arm trajectory of the plan: palm poses in the world, in order."""

    kind: SegmentKind
    trajectory: str  # the T_k it comes from
    waypoints: tuple[Pose, ...]
    description: str = ""


@dataclass(frozen=True)
class ReconfigurationPlan:
    current: tuple[float, ...]  # RP angles (rad), rp1 first
    target: tuple[float, ...]  # as planned (snapped to the latch teeth if asked)
    selected: tuple[str, ...]  # names of the chosen T_k, in execution order
    segments: tuple[Segment, ...]

    @property
    def empty(self) -> bool:
        return not self.segments

    def waypoint_sequences(self) -> list[list[Pose]]:
        return [list(s.waypoints) for s in self.segments]


@dataclass(frozen=True)
class PlannerOptions:
    delta: float = 2.5 * DEG  # no move when |current - target| <= delta (half a latch tooth)
    snap_to_teeth: bool = True  # the latch locks at multiples of the tooth pitch
    range_tolerance: float = 1.0 * DEG  # current angles this far outside the range are clipped


def _check_angles(
    what: str, values: Sequence[float], spec: GripperSpec, tol: float
) -> tuple[float, ...]:
    vals = tuple(float(v) for v in values)
    if len(vals) != N_RP:
        raise RPTargetOutOfRange(f"{what}: expected {N_RP} RP angles (rp1, rp2), got {len(vals)}")
    lo, hi = spec.rp.lower, spec.rp.upper
    out = []
    for i, v in enumerate(vals):
        if not math.isfinite(v) or v < lo - tol or v > hi + tol:
            raise RPTargetOutOfRange(
                f"{what}: rp{i + 1} = {v / DEG:.2f} deg is outside "
                f"{lo / DEG:.0f}..{hi / DEG:.0f} deg (angles are in radians)"
            )
        out.append(min(max(v, lo), hi))
    return tuple(out)


def _common_prefix(a: Sequence[Pose], b: Sequence[Pose]) -> int:
    n = 0
    for pa, pb in zip(a, b, strict=False):
        if not poses_close(pa, pb, 1e-6):
            break
        n += 1
    return n


def _path_length(segments: Sequence[Segment], w: float) -> float:
    total = 0.0
    for s in segments:
        p = s.waypoints
        total += sum(pose_distance(p[i], p[i + 1], w) for i in range(len(p) - 1))
    return total


def _sequence(chosen: Sequence[tuple[ReconfigurationTrajectory, float, float]]) -> list[Segment]:
    """Per trajectory: approach, push, retreat, rollback of the approach; the
    approach waypoints consecutive trajectories share are not repeated.

    The push runs from f^int(current) to f^int(target) and the approach leads
    to its start (`approach_to`). The rollback does not reverse the push (see
    the module docstring): it is the approach at the target angle, reversed
    (retreat along the contact normal, lift, hover)."""
    segs: list[Segment] = []
    for j, (t, h_from, h_to) in enumerate(chosen):
        push = t.reconfiguration_between(h_from, h_to)
        approach = t.approach_to(h_from)
        leave = t.approach_to(h_to)[::-1]  # f^int(h_to), standoff, ..., hover
        prev = chosen[j - 1] if j > 0 else None
        nxt = chosen[j + 1] if j + 1 < len(chosen) else None
        # Approach: from the last waypoint shared with the previous trajectory's way out.
        shared = 0 if prev is None else _common_prefix(prev[0].approach_to(prev[2]), approach)
        app = approach[max(shared - 1, 0) :]
        if len(app) >= 2:
            segs.append(Segment(SegmentKind.APPROACH, t.name, app, f"approach {t.name}"))
        segs.append(
            Segment(SegmentKind.PUSH, t.name, push, f"push {t.name} to {h_to / DEG:.1f} deg")
        )
        if len(leave) < 2:  # no approach to retreat along: the paper's reversed push
            segs.append(
                Segment(SegmentKind.ROLLBACK, t.name, push[::-1], f"rollback push {t.name}")
            )
            continue
        segs.append(
            Segment(SegmentKind.ROLLBACK, t.name, leave[:2], f"retreat {t.name} from the post")
        )
        # Then back up the approach, down to the waypoint shared with the next one's.
        keep = 0 if nxt is None else _common_prefix(t.approach_to(h_to), nxt[0].approach_to(nxt[1]))
        back = leave[1 : len(leave) - max(keep - 1, 0)]
        if len(back) >= 2:
            segs.append(Segment(SegmentKind.ROLLBACK, t.name, back, f"rollback approach {t.name}"))
    return segs


def plan_reconfiguration(
    current: Sequence[float],
    target: Sequence[float],
    trajectories: Sequence[ReconfigurationTrajectory] | None = None,
    options: PlannerOptions | None = None,
    spec: GripperSpec | None = None,
) -> ReconfigurationPlan:
    """The ordered arm trajectories that bring the RP joints from `current` to
    `target` (radians, rp1 first): at most two T_k, each approach to
    f^int(current) (shortened where shared), push from f^int(current) to
    f^int(target), retreat from the post, then the approach rolled back.
    Empty when every joint is within delta of its target."""
    spec = spec or GripperSpec()
    options = options or PlannerOptions()
    trajectories = default_trajectories(spec=spec) if trajectories is None else tuple(trajectories)
    cur = _check_angles("current", current, spec, options.range_tolerance)
    tgt = _check_angles("target", target, spec, 0.0)
    if options.snap_to_teeth:
        pitch = spec.rp.tooth_pitch
        tgt = tuple(min(max(round(v / pitch) * pitch, spec.rp.lower), spec.rp.upper) for v in tgt)
    chosen: list[tuple[ReconfigurationTrajectory, float, float]] = []
    for j in range(N_RP):
        diff = tgt[j] - cur[j]
        if abs(diff) <= options.delta:
            continue
        fits = [
            t
            for t in trajectories
            if t.joint_index == j
            and t.increasing == (diff > 0)
            and t.covers(cur[j])
            and t.covers(tgt[j])
        ]
        if not fits:
            raise NoTrajectoryError(
                f"no trajectory turns rp{j + 1} from {cur[j] / DEG:.1f} to {tgt[j] / DEG:.1f} deg"
            )
        chosen.append((fits[0], cur[j], tgt[j]))
    if len(chosen) == 2:
        w = chosen[0][0].rotation_weight
        flipped = chosen[::-1]
        if _path_length(_sequence(flipped), w) < _path_length(_sequence(chosen), w) - 1e-9:
            chosen = flipped
    segs = _sequence(chosen)
    return ReconfigurationPlan(cur, tgt, tuple(t.name for t, _, _ in chosen), tuple(segs))
