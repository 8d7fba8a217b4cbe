"""The enclosure depth of a hand pose (how far the open fingertips pass the middle
of the object part between them) and the planner's rule built on it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from planner_objects import CAMERA, ellipsoid_cloud
from scipy.spatial.transform import Rotation

from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import DEFAULT_SPEC
from rpgrip.planner.enclosure import (
    DEFAULT_TOLERANCE,
    EnclosureCheck,
    EnclosureError,
    demonstration_enclosure,
    demonstration_inside,
    open_reach,
)
from rpgrip.planner.features import compute_features
from rpgrip.planner.grasp_optimisation import (
    NoFeasibleGraspError,
    OptimisationReport,
    generate_grasps,
    learn_grasp,
)
from rpgrip.planner.hand import HandModel

TABLE = ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
EYE = np.array([0.40, 0.20, 0.45])  # the cell's camera: looking down at about 43 deg
MOTOR = MotorCommand(travel_m={1: 0.012, 2: 0.010, 3: 0.010}, current_a={1: 0.6, 2: 0.4, 3: 0.4})
FAST = dict(n_samples=400, stages=3, steps=10, query_kernels=1500)


def _seen(p: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """Points facing the camera and above the table crop (5 mm), as a single view."""
    keep = (np.einsum("ij,ij->i", outward, EYE - p) > 0) & (p[:, 2] > 0.005)
    return p[keep]


def _sphere(radius: float = 0.033, n: int = 20000) -> np.ndarray:
    d = np.random.default_rng(0).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return _seen(np.array([0.0, 0.0, radius]) + radius * d, d)


def _box(size: tuple[float, float, float] = (0.08, 0.06, 0.03), step: float = 0.002) -> np.ndarray:
    """The faces of a box standing on the table, centred on the z axis."""
    h = np.asarray(size) / 2
    pts, nrm = [], []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        gu, gv = np.meshgrid(np.arange(-h[u], h[u], step), np.arange(-h[v], h[v], step))
        for sign in (-1.0, 1.0):
            p = np.zeros((gu.size, 3))
            p[:, u], p[:, v], p[:, axis] = gu.ravel(), gv.ravel(), sign * h[axis]
            n = np.zeros_like(p)
            n[:, axis] = sign
            pts.append(p)
            nrm.append(n)
    p = np.concatenate(pts) + np.array([0.0, 0.0, h[2]])
    return _seen(p, np.concatenate(nrm))


def _cup(radius: float = 0.035, height: float = 0.08, step: float = 0.002) -> np.ndarray:
    """An open cylinder's wall (no floor: the crop may take a thin one), as seen."""
    th = np.arange(0.0, 2 * np.pi, step / radius)
    z = np.arange(0.0, height, step)
    t, zz = np.meshgrid(th, z)
    ring = np.c_[np.cos(t.ravel()), np.sin(t.ravel())]
    p = np.c_[radius * ring, zz.ravel()]
    outer = _seen(p, np.c_[ring, np.zeros(len(ring))])
    inner = _seen(p * [0.95, 0.95, 1.0], np.c_[-ring, np.zeros(len(ring))])
    return np.concatenate([outer, inner])


def _top_down(point: np.ndarray, depth: float, tilt_deg: float = 0.0) -> np.ndarray:
    """The palm looking down (+z world -z) with `point` `depth` along its axis,
    tilted about world x by `tilt_deg`."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("x", 180.0 + tilt_deg, degrees=True).as_matrix()
    pose[:3, 3] = point - depth * pose[:3, 2]
    return pose


def test_open_reach_is_the_straight_finger() -> None:
    assert open_reach() == pytest.approx(sum(DEFAULT_SPEC.link_lengths), abs=1e-9)


def test_sphere_depth_is_how_far_the_tips_pass_its_centre() -> None:
    """A single view of a ball on the table: the plane stands in for its unseen
    lower half, so the middle is the centre; 10 mm higher is 10 mm less."""
    check = EnclosureCheck(_sphere(), plane=TABLE)
    centre = np.array([0.0, 0.0, 0.033])
    reach = open_reach()
    for d in (0.120, 0.135, 0.150):
        assert check.depth(_top_down(centre, d)) == pytest.approx(reach - d, abs=0.003)
    # Tilted, the axis meets the table far beyond the ball: its width stands in.
    assert check.depth(_top_down(centre, 0.135, tilt_deg=40.0)) == pytest.approx(
        reach - 0.135, abs=0.006
    )
    batch = np.stack([_top_down(centre, d) for d in (0.120, 0.130)])
    depths = check.depth(batch)
    assert depths.shape == (2,) and depths[0] - depths[1] == pytest.approx(0.010, abs=0.002)


def test_flat_box_middle_is_half_its_height() -> None:
    """Fingertips level with a 30 mm box's top stop 15 mm short of its middle."""
    check = EnclosureCheck(_box(), plane=TABLE)
    top = np.array([0.0, 0.0, 0.030])
    reach = open_reach()
    assert check.depth(_top_down(top, reach)) == pytest.approx(-0.015, abs=0.002)
    assert check.depth(_top_down(top, reach - 0.020)) == pytest.approx(0.005, abs=0.002)


def test_nothing_between_the_fingers_is_minus_infinity() -> None:
    check = EnclosureCheck(_sphere(), plane=TABLE)
    assert check.depth(_top_down(np.array([0.2, 0.0, 0.033]), 0.13)) == -np.inf
    # Behind the palm does not count either.
    assert check.depth(_top_down(np.array([0.0, 0.0, 0.033]), -0.05)) == -np.inf


def test_bad_input_is_refused() -> None:
    with pytest.raises(EnclosureError):
        EnclosureCheck(np.zeros((0, 3)))
    with pytest.raises(EnclosureError):
        EnclosureCheck(np.array([[0.0, 0.0, np.nan]]))
    with pytest.raises(EnclosureError):
        EnclosureCheck(_sphere(), plane=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))


def test_big_clouds_are_thinned() -> None:
    check = EnclosureCheck(np.random.default_rng(1).uniform(-0.1, 0.1, size=(50000, 3)))
    assert 0 < check.points.shape[0] <= 500


def test_the_rule_holds_for_every_returned_grasp() -> None:
    """A grasp that learned an enclosure depth is only returned as deep, less the
    tolerance; one asking for the impossible leaves nothing, with its own reason."""
    hand = HandModel.from_spec()
    cloud = ellipsoid_cloud(20000)
    feats = compute_features(cloud, CAMERA)
    check = EnclosureCheck(cloud)
    demo_depth = demonstration_enclosure(cloud, np.eye(4))
    assert demo_depth is not None and np.isfinite(demo_depth)
    plain = learn_grasp(feats, np.eye(4), np.zeros(14), hand, MOTOR, name="thumb-pad")
    # Deeper than the demonstration by 15 mm: the rule has to move the grasp in.
    ruled = dataclasses.replace(plain, enclosure=demo_depth + 0.015)
    rep = OptimisationReport()
    out = generate_grasps(
        [ruled], feats, hand, np.random.default_rng(3), enclosure=check, report=rep, **FAST
    )
    assert rep.enclosing >= 1
    need = demo_depth + 0.015 - DEFAULT_TOLERANCE
    depths = check.depth(np.stack([c.h_w for c in out]))
    assert np.all(depths >= need - 1e-12), depths
    assert [c.enclosure for c in out] == pytest.approx(list(depths))
    # Without the rule the same search returns shallower grasps.
    free = generate_grasps([plain], feats, hand, np.random.default_rng(3), **FAST)
    assert np.isnan(free[0].enclosure)
    assert check.depth(free[0].h_w) < need
    with pytest.raises(NoFeasibleGraspError, match="as deep"):
        generate_grasps(
            [dataclasses.replace(plain, enclosure=1.0)],
            feats,
            hand,
            np.random.default_rng(3),
            enclosure=check,
            **FAST,
        )


def test_a_grasp_without_a_depth_is_held_to_the_approach_only() -> None:
    hand = HandModel.from_spec()
    cloud = ellipsoid_cloud(20000)
    feats = compute_features(cloud, CAMERA)
    check = EnclosureCheck(cloud)
    plain = learn_grasp(feats, np.eye(4), np.zeros(14), hand, MOTOR, name="thumb-pad")
    rep = OptimisationReport()
    out = generate_grasps(
        [plain], feats, hand, np.random.default_rng(3), enclosure=check, report=rep, **FAST
    )
    assert rep.enclosing >= 1 and out
    cuts = check.intrusion(np.stack([c.h_w for c in out]), np.stack([c.h_c for c in out]))
    assert np.all(cuts <= check.max_intrusion)
    assert all(np.isfinite(c.enclosure) for c in out)
    rep_free = OptimisationReport()
    generate_grasps([plain], feats, hand, np.random.default_rng(3), report=rep_free, **FAST)
    assert rep_free.enclosing == -1


def test_a_grasp_without_a_depth_still_takes_the_object_between_its_fingers() -> None:
    """With no seen point between the fingers anywhere the contacts fit, a grasp
    with no depth of its own is not returned either: it would close beside the
    object (a rim pinch whose demonstration left no point under the palm)."""
    hand = HandModel.from_spec()
    cloud = ellipsoid_cloud(20000)
    feats = compute_features(cloud, CAMERA)
    plain = learn_grasp(feats, np.eye(4), np.zeros(14), hand, MOTOR, name="thumb-pad")
    assert plain.enclosure is None
    far = EnclosureCheck(cloud + np.array([0.5, 0.0, 0.0]))  # the seen points: elsewhere
    with pytest.raises(NoFeasibleGraspError, match="as deep"):
        generate_grasps([plain], feats, hand, np.random.default_rng(3), enclosure=far, **FAST)


def test_sweep_intrusion_of_the_open_fingers() -> None:
    """Coming down centred on a ball narrower than the open hand touches nothing;
    one wider than the finger circle is cut into; moved so a finger comes down on
    top of it, the cut is the finger's half thickness or more."""
    check = EnclosureCheck(_sphere(0.025), plane=TABLE)
    centre = np.array([0.0, 0.0, 0.025])
    hc = np.zeros(14)
    assert check.intrusion(_top_down(centre, 0.13), hc) == pytest.approx(0.0, abs=1e-9)
    wide = EnclosureCheck(_sphere(0.034), plane=TABLE)
    cut = wide.intrusion(_top_down(np.array([0.0, 0.0, 0.034]), 0.13), hc)
    assert 0.0 < cut < wide.max_intrusion
    # The thumb (finger 0) sits at +x of the palm; the palm looks down with its x
    # along world x: shift the hand so the thumb comes down on the ball's top.
    on_top = _top_down(centre, 0.13)
    on_top[:3, 3] -= [DEFAULT_SPEC.palm_radius, 0.0, 0.0]
    assert check.intrusion(on_top, hc) >= check.max_intrusion
    # Above the fingertips nothing is hit (the hand stops short of the ball).
    assert check.intrusion(_top_down(centre, 0.2), hc) == pytest.approx(0.0, abs=1e-9)


def test_open_hand_clearance_over_the_support() -> None:
    """The lowest point of the open hand over the support plane: straight down it
    is the palm's height less the finger; tilted, a fingertip corner dips lower;
    below the plane it is negative; without a plane, unlimited."""
    check = EnclosureCheck(_sphere(0.025), plane=TABLE)
    hc = np.zeros(14)
    down = _top_down(np.zeros(3), 0.2)  # the palm 0.2 m above the table
    assert check.clearance(down, hc) == pytest.approx(0.2 - open_reach(), abs=1e-9)
    tilted = _top_down(np.zeros(3), 0.2, tilt_deg=20.0)
    assert check.clearance(tilted, hc) < 0.2 - open_reach() * np.cos(np.radians(20.0))
    sunk = _top_down(np.zeros(3), 0.1)
    assert check.clearance(sunk, hc) == pytest.approx(0.1 - open_reach(), abs=1e-9)
    both = check.clearance(np.stack([down, sunk]), np.stack([hc, hc]))
    assert both.shape == (2,) and both[1] < 0.0 < both[0]
    assert EnclosureCheck(_sphere(0.025)).clearance(down, hc) == np.inf


def test_every_returned_grasp_clears_the_support_with_the_open_hand() -> None:
    """A support just under the best unconstrained grasp's open fingertips: with
    the check, that grasp is not returned and every one that is clears it."""
    hand = HandModel.from_spec()
    cloud = ellipsoid_cloud(20000)
    feats = compute_features(cloud, CAMERA)
    plain = learn_grasp(feats, np.eye(4), np.zeros(14), hand, MOTOR, name="thumb-pad")
    free = generate_grasps(
        [plain], feats, hand, np.random.default_rng(3), enclosure=EnclosureCheck(cloud), **FAST
    )
    probe = EnclosureCheck(cloud, plane=TABLE)
    lowest = float(probe.clearance(free[0].h_w, free[0].h_c))
    plane = ((0.0, 0.0, lowest + 0.003), (0.0, 0.0, 1.0))  # 3 mm into the top grasp's hand
    check = EnclosureCheck(cloud, plane=plane)
    out = generate_grasps([plain], feats, hand, np.random.default_rng(3), enclosure=check, **FAST)
    clear = check.clearance(np.stack([c.h_w for c in out]), np.stack([c.h_c for c in out]))
    assert np.all(clear >= check.min_clearance), clear
    assert check.clearance(free[0].h_w, free[0].h_c) < 0.0


def test_plan_on_a_table_keeps_the_demonstrated_depth() -> None:
    """The pipeline's path: a demonstration on an object on the table (learned with
    the table's height), planned again on the same view with the table as the
    support. Every candidate meets the rule, the demonstrated grasp comes back,
    and support points that are not finite are refused, typed."""
    from planner_objects import pose_error

    from rpgrip.planner.demonstration import Demonstration
    from rpgrip.planner.errors import PlannerError
    from rpgrip.planner.model import learn_model, plan_grasps
    from rpgrip.sim.planner_bench import MOTOR as BENCH_MOTOR
    from rpgrip.sim.planner_bench import synthetic_cloud, synthetic_hand_pose, table_support

    hand = HandModel.from_spec()
    cloud, cam, name = synthetic_cloud(3)  # a demonstration touching with two fingers
    h_w, h_c = synthetic_hand_pose(cloud, hand, np.random.default_rng(3))
    demo = Demonstration(cloud, cam, h_w, h_c, BENCH_MOTOR, name)
    model = learn_model([demo], optimise=False, support_height=0.0)[0]
    need = model.grasps[0].enclosure
    assert need is not None
    support = table_support(cloud)
    out = plan_grasps(
        model, cloud, camera=cam, support=support, rng=np.random.default_rng(8), top_k=5, **FAST
    )
    assert all(c.enclosure >= need - DEFAULT_TOLERANCE - 1e-12 for c in out)
    dp, _ = pose_error(out[0].h_w, h_w)
    assert dp < 0.015, dp
    bad = support.copy()
    bad[0, 2] = np.nan
    with pytest.raises(PlannerError):
        plan_grasps(model, cloud, camera=cam, support=bad, rng=np.random.default_rng(8), **FAST)


def test_a_fingertip_inside_the_seen_outline() -> None:
    """Seen along the approach, the thumb's open fingertip is inside a cup's wall
    when the palm is moved off the cup's axis away from the thumb (the rim pinch);
    centred on the cup, or with the thumb beside a box, no fingertip is."""
    cup = EnclosureCheck(_cup())
    thumb_in = cup.inside(np.stack([_top_down(np.array([x, 0.0, 0.06]), 0.06)
                                    for x in (-0.03, -0.05)]), np.zeros(14))  # fmt: skip
    assert thumb_in.tolist() == [[True, False, False]] * 2
    assert not cup.inside(_top_down(np.array([0.0, 0.0, 0.06]), 0.06), np.zeros(14)).any()
    box = EnclosureCheck(_box((0.03, 0.03, 0.03)))
    # The thumb's fingertip is 38 mm along palm +x (world +x here); the box's face
    # at x = -15 mm. How far inside is measured (the thinned cloud's points lie
    # within a few mm of the faces); inside takes `inside_margin` of it.
    for palm_x, want in ((-0.061, -0.008), (-0.046, 0.007), (-0.038, 0.015)):
        pose = _top_down(np.array([palm_x, 0.0, 0.03]), 0.03)
        depth = box.inside_depth(pose, np.zeros(14))
        assert depth[0] == pytest.approx(want, abs=0.004), (palm_x, depth)
        assert (depth[1:] < 0).all()
        assert box.inside(pose, np.zeros(14)).tolist() == [want >= box.inside_margin, False, False]
    hw = np.stack([_top_down(np.array([-0.03, 0.0, 0.06]), 0.06)] * 2).reshape(2, 1, 4, 4)
    assert cup.inside(hw, np.zeros(14)).shape == (2, 1, 3)
    assert demonstration_inside(_cup(), hw[0, 0], np.zeros(14)) == (0,)


def test_a_finger_inside_in_its_demonstration_is_inside_in_every_plan() -> None:
    """A grasp whose thumb was inside the outline is only returned with the thumb
    inside it; on a cloud where no pose has it there (a ball, whose outline the
    thumb cannot enter without landing on it), none is returned."""
    hand = HandModel.from_spec()
    cup = _cup()
    feats = compute_features(cup, EYE)
    # the thumb's open fingertip 5 mm inside the wall at x = -33 mm, 3 cm up
    demo_pose = _top_down(np.array([-0.066, 0.0, 0.09]), 0.08)
    grasp = learn_grasp(feats, demo_pose, np.zeros(14), hand, MOTOR, name="rim")
    ruled = dataclasses.replace(grasp, inside=(0,))
    check = EnclosureCheck(cup, plane=TABLE)
    out = generate_grasps([ruled], feats, hand, np.random.default_rng(3), enclosure=check,
                          **FAST)  # fmt: skip
    assert out
    flags = check.inside(np.stack([c.h_w for c in out]), np.stack([c.h_c for c in out]))
    assert flags[:, 0].all()
    ball = _sphere(0.025)
    ball_feats = compute_features(ball, EYE)
    with pytest.raises(NoFeasibleGraspError):
        generate_grasps([ruled], ball_feats, hand, np.random.default_rng(3),
                        enclosure=EnclosureCheck(ball, plane=TABLE), **FAST)  # fmt: skip
    free = generate_grasps([grasp], ball_feats, hand, np.random.default_rng(3),
                           enclosure=EnclosureCheck(ball, plane=TABLE), **FAST)  # fmt: skip
    assert free  # without the rule the same grasp is placed on the ball
