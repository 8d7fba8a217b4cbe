"""Contact models (eq. 4), query densities (eq. 5), soft collisions (eq. 7)."""

from __future__ import annotations

import numpy as np
import pytest
from planner_objects import CAMERA, ellipsoid_cloud, pose_error, transform_features
from scipy.spatial.transform import Rotation

from rpgrip.planner.collision_model import CollisionModelError, SoftCollisionModel
from rpgrip.planner.contact_model import (
    NoContactError,
    contact_masses,
    learn_contact_model,
    learn_contact_models,
    receptive_field,
)
from rpgrip.planner.errors import EmptyCloudError
from rpgrip.planner.features import SurfaceFeatures, compute_features
from rpgrip.planner.hand import HandError, HandModel
from rpgrip.planner.query import query_density

# An ellipsoid (distinct axes, seen from one side: no rotational symmetry left)
# against the thumb's pad: with the open hand at the identity, the thumb links
# 0..2 touch it and nothing else does.
TOUCHING = {"f0_base", "f0_l1", "f0_l2"}


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return HandModel.from_spec()


@pytest.fixture(scope="module")
def features() -> SurfaceFeatures:
    return compute_features(ellipsoid_cloud(), CAMERA)


@pytest.fixture(scope="module")
def demo(hand: HandModel) -> np.ndarray:
    return hand.world_link_poses(np.eye(4), np.zeros(14))


def test_hand_geometry_shapes(hand: HandModel, demo: np.ndarray) -> None:
    assert hand.n_links == 16 and demo.shape == (16, 4, 4)
    batch = hand.world_link_poses(np.tile(np.eye(4), (5, 1, 1)), np.zeros((5, 14)))
    assert batch.shape == (5, 16, 4, 4)
    pts = hand.world_points(demo)
    # Every surface point is on its link's box surface.
    sd = hand.signed_distance(demo, pts[None])[0]
    assert np.abs(sd[hand.point_link, np.arange(len(pts))]).max() < 1e-9


def test_finger_sums_group_the_links_by_their_names(hand: HandModel) -> None:
    """finger_sums adds each finger's links (named f<m>_...) and leaves the palm out."""
    values = np.arange(1.0, hand.n_links + 1.0)
    expected = [sum(v for n, v in zip(hand.names, values, strict=True) if n.startswith(f"f{m}_"))
                for m in range(3)]  # fmt: skip
    assert hand.finger_sums(values).tolist() == expected
    assert hand.finger_sums(np.tile(values, (4, 1))).shape == (4, 3)
    with pytest.raises(HandError, match="16 links"):
        hand.finger_sums(values[:-1])


def test_contact_models_only_for_touching_links(
    features: SurfaceFeatures, hand: HandModel, demo: np.ndarray
) -> None:
    g = learn_contact_models(features, demo, hand)
    assert {m.name for m in g.models} == TOUCHING
    assert set(g.missing) == set(hand.names) - TOUCHING
    assert g.masses.shape == (16,)
    for m in g.models:
        assert m.mass == pytest.approx(g.masses[m.link])
        assert len(m) > 10
    field = receptive_field(features, demo, hand, hand.link_index("f0_l1"))
    assert (field.distance < 0.010).all() and np.allclose(
        field.value, np.exp(-100 * field.distance)
    )


def test_contact_mass_falls_with_distance(
    features: SurfaceFeatures, hand: HandModel, demo: np.ndarray
) -> None:
    i = hand.link_index("f0_l1")
    away = np.tile(np.eye(4), (2, 1, 1))
    away[1, 0, 3] = 0.020  # 20 mm out of the object, along the thumb's back
    m = contact_masses(features, hand.world_link_poses(away, np.zeros((2, 14))), hand)
    assert m.shape == (2, 16)
    assert m[0, i] > 0.05 and m[1, i] == 0.0
    far = np.eye(4)
    far[2, 3] = -0.3  # the whole hand far below the object
    with pytest.raises(NoContactError):
        learn_contact_models(features, hand.world_link_poses(far, np.zeros(14)), hand)


def test_query_density_on_same_object_peaks_at_demo(
    features: SurfaceFeatures, hand: HandModel, demo: np.ndarray
) -> None:
    m = learn_contact_model(features, demo, hand, hand.link_index("f0_l1"))
    qd = query_density(m, features, np.random.default_rng(1), n=6000)
    best, _ = qd.best_pose(candidates=800)
    dp, ang = pose_error(best, demo[m.link])
    assert dp < 0.006 and ang < 8.0
    # The demonstrated pose is likely; 15 mm off the surface or turned 45 deg is not.
    off = demo[m.link].copy()
    off[0, 3] += 0.015
    turned = demo[m.link].copy()
    turned[:3, :3] = turned[:3, :3] @ Rotation.from_euler("y", 45, degrees=True).as_matrix()
    ll3 = qd.log_likelihood(np.stack([demo[m.link], off, turned]))
    assert ll3[0] > ll3[1] + 1 and ll3[0] > ll3[2] + 1


def test_query_density_follows_the_object(
    features: SurfaceFeatures, hand: HandModel, demo: np.ndarray
) -> None:
    m = learn_contact_model(features, demo, hand, hand.link_index("f0_l1"))
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("zyx", [70, -30, 20], degrees=True).as_matrix()
    t[:3, 3] = [0.3, -0.2, 0.1]
    qd = query_density(m, transform_features(features, t), np.random.default_rng(2), n=6000)
    best, _ = qd.best_pose(candidates=800)
    dp, ang = pose_error(best, t @ demo[m.link])
    assert dp < 0.006 and ang < 8.0


def test_collision_penalty(features: SurfaceFeatures, hand: HandModel) -> None:
    col = SoftCollisionModel.from_features(features)
    hw = np.tile(np.eye(4), (4, 1, 1))
    hw[:, 0, 3] = [0.0, 0.0, -0.003, -0.006]  # thumb pushed into the object
    hw[0, 2, 3] = -0.1  # the whole hand below the object
    w = col.link_penalties(hand, hand.world_link_poses(hw, np.zeros((4, 14))))
    i = hand.link_index("f0_l1")
    assert w[0].sum() == 0.0
    assert w[1, i] < 0.5  # touching, barely penetrating
    assert 0 < w[2, i] < w[3, i]
    ll = col.log_likelihood(hand, hand.world_link_poses(hw, np.zeros((4, 14))))
    assert ll[0] == 0.0 and np.all(np.diff(ll[1:]) < 0)


def test_support_plane_stops_a_finger_at_any_depth(
    features: SurfaceFeatures, hand: HandModel
) -> None:
    """Cloud points stop a finger only within max_distance of them; the support
    plane at any depth, and the fast path computes the same penalties."""
    top = features.p[:, 2].min()  # a table just under the seen object
    plane = ((0.0, 0.0, top), (0.0, 0.0, 1.0))
    col = SoftCollisionModel.from_features(features, plane=plane)
    hw = np.tile(np.eye(4), (4, 1, 1))
    # The open hand (the palm's underside lowest) moved down through the table.
    lowest = hand.world_points(hand.world_link_poses(np.eye(4), np.zeros(14)))[:, 2].min()
    hw[:, 2, 3] = top - lowest + np.array([0.01, -0.002, -0.03, -0.06])
    hw[:, 0, 3] = 0.2  # beside the object: no cloud point near
    links = hand.world_link_poses(hw, np.zeros((4, 14)))
    plain = col.link_penalties(hand, links).sum(axis=-1)
    assert plain[0] == 0.0 and 0.0 < plain[1] < plain[2] < plain[3]
    assert np.isinf(plain[3]) or plain[3] > 1e6
    assert SoftCollisionModel.from_features(features).link_penalties(hand, links).sum() == 0.0
    np.testing.assert_allclose(col.link_penalties_fast(hand, links).sum(axis=-1), plain,
                               rtol=1e-9)  # fmt: skip
    with pytest.raises(CollisionModelError):
        SoftCollisionModel.from_features(features, plane=((0, 0, 0), (0, 0, 0)))


def _grid_penalties(col: SoftCollisionModel, hand: HandModel, links: np.ndarray) -> np.ndarray:
    """W_i by the plain formula of `depths_fast`: per hand point x, the cloud point c
    nearest to the centre of x's grid cell (brute force, within max_distance plus a
    cell diagonal), depth = max(0, -(x - c).n) if |x - c| <= max_distance."""
    lo, h, nn = col._grid()
    x = hand.world_points(links).reshape(-1, 3)
    cell = np.floor((x - lo) / h).astype(int)
    inside = ((cell >= 0) & (cell < nn.shape)).all(axis=1)
    centre = lo + h * (cell + 0.5)
    d2 = ((centre[:, None, :] - col.points[None]) ** 2).sum(axis=-1)
    j = d2.argmin(axis=1)
    reach = col.max_distance + h * np.sqrt(3.0)
    ok = inside & (d2[np.arange(len(x)), j] <= reach**2)
    d = x - col.points[j]
    depth = np.maximum(0.0, -(d * col.normals[j]).sum(axis=1))
    depth = np.where(ok & ((d * d).sum(axis=1) <= col.max_distance**2), depth, 0.0)
    pen = np.expm1(col.beta * depth).reshape(-1, len(hand.points))
    rows = np.arange(pen.shape[0])[:, None] * hand.n_links + hand.point_link[None]
    w = np.bincount(rows.ravel(), weights=pen.ravel(), minlength=pen.shape[0] * hand.n_links)
    return w.reshape(-1, hand.n_links)


def test_fast_collision_penalties_equal_the_plain_grid_formula(
    features: SurfaceFeatures,
) -> None:
    """link_penalties_fast (link culling, blocks, the flat table) = the formula."""
    hand = HandModel.from_spec(point_spacing=0.015)
    col = SoftCollisionModel.from_features(features)
    rng = np.random.default_rng(3)
    n = 80
    hw = np.tile(np.eye(4), (n, 1, 1))
    hw[:, :3, :3] = Rotation.random(n, random_state=4).as_matrix()
    hw[:, :3, 3] = features.p[rng.integers(len(features.p), size=n)]
    hw[:, :3, 3] += rng.normal(scale=0.03, size=(n, 3))
    hw[:10, :3, 3] += 0.5  # far from the object: nothing to evaluate
    hc = rng.uniform(0.0, 1.2, size=(n, 14))
    links = hand.world_link_poses(hw, hc)
    want = _grid_penalties(col, hand, links)
    got = col.link_penalties_fast(hand, links)
    assert (want > 0).sum() > 50 and (want[:10] == 0).all()
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_bad_input_typed_errors(
    features: SurfaceFeatures, hand: HandModel, demo: np.ndarray
) -> None:
    empty = SurfaceFeatures(
        p=np.zeros((0, 3)), q=np.zeros((0, 4)), r=np.zeros((0, 2)), normals=np.zeros((0, 3))
    )
    with pytest.raises(EmptyCloudError):
        learn_contact_models(empty, demo, hand)
    with pytest.raises(EmptyCloudError):
        SoftCollisionModel(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(NoContactError):
        learn_contact_model(features, demo, hand, hand.link_index("f1_l3"))
    m = learn_contact_model(features, demo, hand, hand.link_index("f0_l1"))
    with pytest.raises(EmptyCloudError):
        query_density(m, empty, np.random.default_rng(0))


def test_only_points_just_behind_the_seen_surface_collide() -> None:
    """A single view says nothing of what lies far behind it (the unseen underside
    that an envelope's fingertips wrap): 5 mm behind a seen face costs, 15 mm
    does not (the demonstrated envelopes scored -130 nats on their own clouds
    when 20 mm counted)."""
    g = np.linspace(-0.03, 0.03, 31)
    pts = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    cloud = np.column_stack([pts, np.zeros(len(pts))])  # a seen face, normal +z
    col = SoftCollisionModel(cloud, np.tile([0.0, 0.0, 1.0], (len(cloud), 1)))
    behind = col.depths(np.array([[0.0, 0.0, -0.005], [0.0, 0.0, -0.015], [0.0, 0.0, 0.004]]))
    assert behind[0] == pytest.approx(0.005)
    assert behind[1] == 0.0 and behind[2] == 0.0
    assert col.max_distance <= 0.01
