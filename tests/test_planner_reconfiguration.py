"""RP joint re-configuration planning (paper eq. 9, 10): pure geometry, no simulator."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from rpgrip.host.spec import DEG, GRASP_FRAME, GripperSpec
from rpgrip.planner.errors import PlannerError
from rpgrip.planner.reconfiguration_plan import (
    FixtureGeometry,
    PlannerOptions,
    ReconfigurationTrajectory,
    RPTargetOutOfRange,
    SegmentKind,
    TrajectoryError,
    default_trajectories,
    finger_in_palm,
    plan_reconfiguration,
    pose_distance,
    poses_close,
)
from rpgrip.sim.scenes import Pose

SPEC = GripperSpec()


def _line(n: int, z: float = 0.0) -> tuple[Pose, ...]:
    return tuple(Pose((0.01 * i, 0.0, z)) for i in range(n))


def _traj(
    name: str, finger: int, inc: bool, approach: tuple[Pose, ...], push: tuple[Pose, ...]
) -> ReconfigurationTrajectory:
    lo, hi = SPEC.rp.lower, SPEC.rp.upper
    hb, he = (lo, hi) if inc else (hi, lo)
    return ReconfigurationTrajectory(name, finger, hb, he, push, approach)


def _shared_four() -> list[ReconfigurationTrajectory]:
    """Four trajectories sharing one approach (as in the paper's Fig. 12)."""
    start = Pose((0.0, 0.0, 0.0))
    app = (Pose((0.0, 0.0, 0.3)), Pose((0.0, 0.0, 0.1)), start)
    out = []
    for k, (f, inc) in enumerate([(1, True), (1, False), (2, True), (2, False)]):
        d = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]][k], dtype=float)
        push = tuple(Pose(tuple(float(v) for v in 0.01 * i * d)) for i in range(10))  # type: ignore[misc]
        out.append(_traj(f"rp{f}_{'increase' if inc else 'decrease'}", f, inc, app, push))
    return out


def test_interpolator_exact_at_ends_and_linear_between() -> None:
    for t in default_trajectories():
        assert poses_close(t.interpolate(t.h_begin), t.reconfiguration[0])
        assert poses_close(t.interpolate(t.h_end), t.reconfiguration[-1])
        total = t.cumulative_lengths()[-1]
        for s in (0.1, 0.37, 0.5, 0.83):
            h = t.h_begin + s * (t.h_end - t.h_begin)
            cut = t.reconfiguration_to(h)
            assert poses_close(cut[-1], t.interpolate(h))
            travelled = sum(
                pose_distance(cut[i], cut[i + 1], t.rotation_weight) for i in range(len(cut) - 1)
            )
            assert travelled == pytest.approx(s * total, rel=1e-6)


def test_interpolator_linear_on_uneven_waypoints() -> None:
    push = (Pose((0, 0, 0)), Pose((0.01, 0, 0)), Pose((0.04, 0, 0)))
    t = _traj("rp1_increase", 1, True, (Pose((0, 0, 0.1)), push[0]), push)
    for s in (0.0, 0.2, 0.25, 0.6, 1.0):
        p = t.interpolate(s * math.pi / 2)
        assert p.position[0] == pytest.approx(0.04 * s)


def test_push_holds_the_finger_still_against_the_post() -> None:
    """Along a push the pushed finger's frame stays put in the world (the post
    holds it) while the palm turns: the RP angle is the palm's rotation."""
    geom = FixtureGeometry()
    for t in default_trajectories(geom):
        hs = np.linspace(t.h_begin, t.h_end, len(t.reconfiguration))
        frames = [
            w.matrix @ finger_in_palm(SPEC, t.finger, float(h))
            for w, h in zip(t.reconfiguration, hs, strict=True)
        ]
        for f in frames[1:]:
            np.testing.assert_allclose(f, frames[0], atol=1e-9)
        # The post's axis, at the contact height, is beside the finger face at the
        # touching distance, lever_arm off the finger axis (back half to increase,
        # pad half to decrease), contact_along down the finger.
        post = np.array([*geom.fixture_xy, geom.fixture_top_z - geom.contact_depth, 1.0])
        local = np.linalg.inv(frames[0]) @ post
        touch = SPEC.body.link_width / 2 + geom.fixture_radius - geom.push_overlap
        assert abs(local[1]) == pytest.approx(touch)
        assert local[0] == pytest.approx(-geom.lever_arm if t.increasing else geom.lever_arm)
        assert local[2] == pytest.approx(geom.contact_along)
        # The post stays in the plane of the face: the finger is tilted about the
        # face normal only, so the whole post axis keeps the touching distance.
        up = np.linalg.inv(frames[0])[:3, :3] @ np.array([0.0, 0.0, 1.0])
        assert up[1] == pytest.approx(0.0, abs=1e-12)
        # Fingers pointing down, tilted by `tilt`; the palm above the post top.
        assert frames[0][2, 2] == pytest.approx(-math.cos(geom.tilt))
        assert t.reconfiguration[0].position[2] > geom.fixture_top_z


def test_no_trajectory_within_delta() -> None:
    plan = plan_reconfiguration(
        [10 * DEG, 40 * DEG],
        [11 * DEG, 39 * DEG],
        _shared_four(),
        PlannerOptions(snap_to_teeth=False),
    )
    assert plan.empty and plan.selected == ()


def test_one_joint_one_trajectory_and_rollback() -> None:
    plan = plan_reconfiguration([0.0, 30 * DEG], [45 * DEG, 30 * DEG])
    assert plan.selected == ("rp1_increase",)
    kinds = [s.kind for s in plan.segments]
    assert kinds == [
        SegmentKind.APPROACH,
        SegmentKind.PUSH,
        SegmentKind.ROLLBACK,
        SegmentKind.ROLLBACK,
    ]
    app, push, retreat, app_back = (s.waypoints for s in plan.segments)
    t = default_trajectories()[0]
    assert poses_close(push[-1], t.interpolate(45 * DEG))
    # The way out is the approach at the target angle, reversed: first off the post
    # along the contact normal (a pure translation), then up and back to the hover.
    out = t.approach_to(45 * DEG)
    assert retreat == (out[-1], out[-2])
    assert retreat[0].quaternion == pytest.approx(retreat[1].quaternion)
    assert app_back == out[:-1][::-1]
    assert poses_close(app_back[-1], app[0])
    # Decrease picks the decreasing trajectory.
    plan = plan_reconfiguration([0.0, 80 * DEG], [0.0, 20 * DEG])
    assert plan.selected == ("rp2_decrease",)


def test_push_starts_at_the_current_angle_from_the_free_side() -> None:
    """The push starts at f^int(current), not at a^R[0] (which would put the
    finger into the post when current != h_begin), and the approach comes in
    along the contact normal by `standoff` at that angle."""
    geom = FixtureGeometry()
    trajs = default_trajectories(geom)
    for current, target, name in (
        ([42 * DEG, 0.0], [75 * DEG, 0.0], "rp1_increase"),
        ([0.0, 63 * DEG], [0.0, 20 * DEG], "rp2_decrease"),
    ):
        plan = plan_reconfiguration(current, target, trajs)
        t = next(x for x in trajs if x.name == name)
        j = t.joint_index
        app, push = plan.segments[0].waypoints, plan.segments[1].waypoints
        assert poses_close(push[0], t.interpolate(current[j]))
        assert poses_close(push[-1], t.interpolate(target[j]))
        assert poses_close(app[-1], push[0])
        # Every push waypoint lies on the trajectory between the two angles.
        lo, hi = sorted((current[j], target[j]))
        sign = 1 if t.increasing else -1
        hs = [t.h_begin + sign * k * geom.step for k in range(len(t.reconfiguration))]
        inner = [w for w, h in zip(t.reconfiguration, hs, strict=True) if lo + 1e-9 < h < hi - 1e-9]
        assert list(push[1:-1]) == inner
        # Last approach step: a translation by `standoff` along the contact normal.
        d = np.subtract(app[-1].position, app[-2].position)
        assert np.linalg.norm(d) == pytest.approx(geom.standoff)
        assert app[-2].quaternion == pytest.approx(app[-1].quaternion)
        finger = app[-1].matrix @ finger_in_palm(SPEC, t.finger, current[j])
        normal = finger[:3, 1] * (1 if t.finger == 1 else -1)  # contact_side
        assert d @ normal == pytest.approx(geom.standoff)
        # The push start moves with the angle: the same f^int as the old a^R[0]
        # only when current == h_begin.
        assert not poses_close(push[0], t.reconfiguration[0], 1e-3)


def test_segments_are_continuous() -> None:
    for trajs in (None, _shared_four()):
        plan = plan_reconfiguration([0.0, 0.0], [90 * DEG, 90 * DEG], trajs)
        segs = plan.segments
        for a, b in itertools.pairwise(segs):
            assert poses_close(a.waypoints[-1], b.waypoints[0], 1e-9)
        assert poses_close(segs[0].waypoints[0], segs[-1].waypoints[-1], 1e-9)


def test_both_joints_fig12_with_shared_approach() -> None:
    """Fig. 12 with a retreat instead of the reversed push: the second approach
    starts from the waypoint the two trajectories share (the hover)."""
    plan = plan_reconfiguration([0.0, 0.0], [90 * DEG, 90 * DEG], _shared_four())
    assert plan.selected == ("rp1_increase", "rp2_increase")
    got = [(s.kind, s.trajectory) for s in plan.segments]
    assert got == [
        (SegmentKind.APPROACH, "rp1_increase"),
        (SegmentKind.PUSH, "rp1_increase"),
        (SegmentKind.ROLLBACK, "rp1_increase"),
        (SegmentKind.ROLLBACK, "rp1_increase"),
        (SegmentKind.APPROACH, "rp2_increase"),
        (SegmentKind.PUSH, "rp2_increase"),
        (SegmentKind.ROLLBACK, "rp2_increase"),
        (SegmentKind.ROLLBACK, "rp2_increase"),
    ]
    hover = _shared_four()[0].approach[0]
    assert poses_close(plan.segments[3].waypoints[-1], hover)
    assert poses_close(plan.segments[4].waypoints[0], hover)


def test_both_joints_default_approaches_shortened_at_shared_hover() -> None:
    trajs = default_trajectories()
    plan = plan_reconfiguration([0.0, 90 * DEG], [90 * DEG, 0.0], trajs)
    assert len(plan.selected) == 2 and set(plan.selected) == {"rp1_increase", "rp2_decrease"}
    kinds = [s.kind.value for s in plan.segments]
    assert kinds == [
        "approach",
        "push",
        "rollback",
        "rollback",
        "approach",
        "push",
        "rollback",
        "rollback",
    ]
    hover = trajs[0].approach[0]
    # Between the two pushes the arm goes back only to the shared hover, not beyond.
    assert poses_close(plan.segments[3].waypoints[-1], hover)
    assert poses_close(plan.segments[4].waypoints[0], hover)
    # Each approach in full, each way back up from the retreat (one shorter).
    full = sum(2 * len(t.approach) - 1 for t in trajs if t.name in plan.selected)
    assert (
        sum(
            len(s.waypoints)
            for s in plan.segments
            if s.description.startswith(("approach", "rollback approach"))
        )
        == full
    )


def test_order_prefers_the_shorter_sequence() -> None:
    four = _shared_four()
    # Make rp2's approach end far away: then doing rp1 first or second changes nothing
    # in the shared part, but both orders are valid; the chosen one is not longer.
    plan = plan_reconfiguration([90 * DEG, 90 * DEG], [0.0, 0.0], four)
    assert set(plan.selected) == {"rp1_decrease", "rp2_decrease"}
    assert len(plan.segments) == 8
    flipped = plan_reconfiguration([90 * DEG, 90 * DEG], [0.0, 0.0], four[::-1])
    length = sum(
        pose_distance(w[i], w[i + 1], 0.05)
        for s in plan.segments
        for w in [s.waypoints]
        for i in range(len(w) - 1)
    )
    other = sum(
        pose_distance(w[i], w[i + 1], 0.05)
        for s in flipped.segments
        for w in [s.waypoints]
        for i in range(len(w) - 1)
    )
    assert length <= other + 1e-9


def test_snap_to_latch_teeth() -> None:
    plan = plan_reconfiguration([0.0, 0.0], [37 * DEG, 0.0])
    assert plan.target[0] == pytest.approx(35 * DEG)
    plan = plan_reconfiguration(
        [0.0, 0.0], [37 * DEG, 0.0], options=PlannerOptions(snap_to_teeth=False)
    )
    assert plan.target[0] == pytest.approx(37 * DEG)


@pytest.mark.parametrize(
    "current,target",
    [
        ([0.0, 0.0], [100 * DEG, 0.0]),
        ([0.0, 0.0], [-5 * DEG, 0.0]),
        ([0.0, 0.0], [float("nan"), 0.0]),
        ([0.0, 0.0], [0.0]),
        ([120 * DEG, 0.0], [0.0, 0.0]),
    ],
)
def test_out_of_range_is_a_typed_error(current: list[float], target: list[float]) -> None:
    with pytest.raises(RPTargetOutOfRange) as info:
        plan_reconfiguration(current, target)
    assert isinstance(info.value, PlannerError)


def test_malformed_trajectory_is_a_typed_error() -> None:
    push = _line(3)
    with pytest.raises(TrajectoryError):
        # The approach does not end at a^R[0].
        _traj("rp1_increase", 1, True, (Pose((0, 0, 1.0)),), push)
    with pytest.raises(TrajectoryError):
        _traj("rp1_increase", 1, True, (push[0],), (push[0], push[0]))  # zero length
    with pytest.raises(TrajectoryError):
        _traj("rp0", 0, True, (push[0],), push)  # the thumb has no RP joint
    with pytest.raises(RPTargetOutOfRange):
        default_trajectories()[0].interpolate(95 * DEG)


# --- The joint paths planned once per cell (rpgrip.planner.reconfiguration_executor) ---


def _cell_arm(fixture_shift: float = 0.0):  # type: ignore[no-untyped-def]
    """What `cell_key` and `CellPaths` read of an `Arm` (model, the cell's
    obstacles, margin), without a driver; a planner for the IK chains."""
    from types import SimpleNamespace

    from rpgrip.host.arm_model import ArmModel
    from rpgrip.host.collision import CollisionChecker
    from rpgrip.host.motion import MotionPlanner
    from rpgrip.sim.scenes import get_scene, scene_obstacles

    model = ArmModel()
    scene = scene_obstacles(get_scene("workcell").elements)
    if fixture_shift:
        scene = [
            o._replace(pose=Pose((o.pose.position[0] + fixture_shift, *o.pose.position[1:])))
            if o.name == "fixture" else o
            for o in scene
        ]  # fmt: skip
    arm = SimpleNamespace(model=model, scene=scene, margin=0.005)
    planner = MotionPlanner(CollisionChecker(model, [], margin=0.005))
    return arm, planner


def _fresh_cell(trajs):  # type: ignore[no-untyped-def]
    from rpgrip.planner.reconfiguration_executor import CellPaths, cell_key
    from rpgrip.planner.reconfiguration_plan import hover_pose

    arm, planner = _cell_arm()
    cell = CellPaths(cell_key(arm, trajs), trajs)  # type: ignore[arg-type]
    hover = np.asarray(hover_pose(FixtureGeometry()).matrix)
    cell.hover = arm.model.ik(hover, seed=np.array([0.0, 0.5, 0.0, -1.2, 0.0, 1.0, 0.0]),
                              rng=np.random.default_rng(0))  # fmt: skip
    return cell, planner


def test_cached_push_is_the_fresh_cartesian_lines() -> None:
    """The push cut from the cell's planned-once chain ends where f^int says and
    follows the Cartesian lines a fresh plan (`MotionPlanner.cartesian`, IK every
    2 mm / 1 deg from the push start) drives, point for point."""
    trajs = default_trajectories()
    cell, planner = _fresh_cell(trajs)
    t = trajs[0]  # rp1_increase
    h0, h1 = 12.3 * DEG, 60.0 * DEG
    cached = cell.push_between(planner, t, h0, h1)
    q = cached[0]
    fresh = [q[None, :]]
    for pose in t.reconfiguration_between(h0, h1)[1:]:
        fresh.append(planner.cartesian(q, np.asarray(pose.matrix)).waypoints[1:])
        q = fresh[-1][-1]
    fresh_q = np.concatenate(fresh)
    frame = GRASP_FRAME
    model = planner.arm
    end = model.frame_pose(frame, cached[-1])
    np.testing.assert_allclose(end, np.asarray(t.interpolate(h1).matrix), atol=2e-4)
    np.testing.assert_allclose(model.frame_pose(frame, fresh_q[-1]), end, atol=2e-4)
    # The same path: every fresh point lies on the cached polyline (within IK tolerance).
    pos_c = np.array([model.frame_pose(frame, x)[:3, 3] for x in cached])
    pos_f = np.array([model.frame_pose(frame, x)[:3, 3] for x in fresh_q])
    gaps = [np.linalg.norm(pos_c - p, axis=1).min() for p in pos_f]
    assert max(gaps) < 2e-3, max(gaps)  # points 2 mm apart at most on either
    assert np.abs(cached[-1] - fresh_q[-1]).max() < 1e-2


def test_a_second_plan_does_not_plan_again() -> None:
    trajs = default_trajectories()
    cell, planner = _fresh_cell(trajs)
    t = trajs[0]
    first = cell.push_between(planner, t, 0.0, 45.0 * DEG)
    carried = cell.carried(planner, t, 45.0 * DEG)
    planned = cell.stats.chains_planned
    assert planned > 0
    again = cell.push_between(planner, t, 0.0, 45.0 * DEG)
    carried_again = cell.carried(planner, t, 45.0 * DEG)
    assert cell.stats.chains_planned == planned  # all reused
    assert cell.stats.chains_reused >= 2
    np.testing.assert_array_equal(first, again)
    for a, b in zip(carried, carried_again, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_changed_fixture_or_cell_is_another_cache_entry() -> None:
    from rpgrip.planner.reconfiguration_executor import ReconfigurationCache

    cache = ReconfigurationCache()
    arm, _ = _cell_arm()
    trajs = default_trajectories()
    a = cache.cell(arm, trajs)  # type: ignore[arg-type]
    assert cache.cell(arm, trajs) is a  # type: ignore[arg-type]
    moved = default_trajectories(FixtureGeometry(fixture_xy=(-0.19, 0.25)))
    assert cache.cell(arm, moved) is not a  # type: ignore[arg-type]
    other_cell, _ = _cell_arm(fixture_shift=0.01)
    assert cache.cell(other_cell, trajs) is not a  # type: ignore[arg-type]
    assert cache.cell(arm, trajs) is a  # type: ignore[arg-type]
    cache.clear()
    assert cache.cell(arm, trajs) is not a  # type: ignore[arg-type]
