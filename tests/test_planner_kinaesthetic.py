"""Kinaesthetic contact optimisation (paper eq. 8, Fig. 10)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from planner_objects import CAMERA, ellipsoid_cloud
from scipy.spatial.transform import Rotation

from rpgrip.planner.collision_model import SoftCollisionModel
from rpgrip.planner.errors import PlannerError
from rpgrip.planner.features import SurfaceFeatures, compute_features
from rpgrip.planner.hand import HandModel
from rpgrip.planner.kinaesthetic import (
    KEEP_FINGER_SHARE,
    KEEP_MASS_SHARE,
    KinaestheticError,
    KinaestheticResult,
    Neighbourhood,
    _LinkCollisions,
    joint_limits,
    kinaesthetic_report,
    optimise_demonstration,
    plot_kinaesthetic,
    write_report,
)

# The ellipsoid of test_planner_contact, seen from one side, against the thumb's
# pad at the open hand h_w = I, h_c = 0 (the thumb's back is +x: +x moves the
# thumb off the object, -x into it).
FAST = {"steps": 15, "samples": 48}


def _shifted(dx: float) -> np.ndarray:
    h = np.eye(4)
    h[0, 3] = dx
    return h


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return HandModel.from_spec()


@pytest.fixture(scope="module")
def features() -> SurfaceFeatures:
    return compute_features(ellipsoid_cloud(), CAMERA)


@pytest.fixture(scope="module")
def away(features: SurfaceFeatures, hand: HandModel) -> KinaestheticResult:
    """Demonstration 2.5 mm off the surface (a calibration error, within the
    default neighbourhood's 3 mm)."""
    return optimise_demonstration(features, _shifted(0.0025), np.zeros(14), hand, seed=3, **FAST)


@pytest.fixture(scope="module")
def sunk(features: SurfaceFeatures, hand: HandModel) -> KinaestheticResult:
    """Demonstration 3 mm into the object, allowed to give up a fifth of its contact
    mass to come out (coming out of this one costs 14 %)."""
    return optimise_demonstration(features, _shifted(-0.003), np.zeros(14), hand, seed=3,
                                  keep_mass=0.8, **FAST)  # fmt: skip


def test_away_demo_gains_contact_without_collision(away: KinaestheticResult) -> None:
    assert away.mass_after > 1.5 * away.mass_before
    assert away.total_collision_after <= away.total_collision_before + 1e-12
    assert away.objective_after > away.objective_before
    # Links that had no contact before have some now (the thumb's base link).
    assert (away.masses_after > 0).sum() >= (away.masses_before > 0).sum()


def test_penetrating_demo_gets_its_collision_reduced(sunk: KinaestheticResult) -> None:
    assert sunk.total_collision_before > 1.0
    assert sunk.total_collision_after < 0.1 * sunk.total_collision_before
    assert sunk.mass_after > 0.2  # still in contact, not pushed away


def test_the_correction_never_costs_contact(
    features: SurfaceFeatures, hand: HandModel, sunk: KinaestheticResult
) -> None:
    """keep_mass: the result keeps that share of the demonstration's contact mass
    (all of it, the default: the sunk demonstration stays in; 0.8 lets it out)."""
    assert sunk.mass_after >= 0.8 * sunk.mass_before
    whole = optimise_demonstration(features, _shifted(-0.003), np.zeros(14), hand, seed=3,
                                   **FAST)  # fmt: skip
    assert KEEP_MASS_SHARE == 1.0 and whole.mass_after >= whole.mass_before
    assert whole.total_collision_after > sunk.total_collision_after  # it had to stay in
    with pytest.raises(KinaestheticError, match="share"):
        optimise_demonstration(features, np.eye(4), np.zeros(14), hand, keep_mass=1.5)


def _finger_balls(balls_at: dict[str, tuple[float, int]], hand: HandModel) -> SurfaceFeatures:
    """8 mm balls, one off each named fingertip pad of the open hand: link name ->
    (gap from the pad, points)."""
    links = hand.world_link_poses(np.eye(4)[None], np.zeros((1, 14)))[0]
    rng = np.random.default_rng(1)
    balls = []
    for name, (gap, n) in balls_at.items():
        k = hand.link_index(name)
        pad = hand.centres[k] + np.array([hand.half_extents[k][0] + gap + 0.008, 0.0, 0.0])
        d = rng.normal(size=(n, 3))
        balls.append(links[k][:3, :3] @ pad + links[k][:3, 3]
                     + 0.008 * d / np.linalg.norm(d, axis=1, keepdims=True))  # fmt: skip
    return compute_features(np.vstack(balls), CAMERA)


def test_no_finger_gives_its_contact_to_the_others(hand: HandModel) -> None:
    """The total mass kept, the optimisation would buy more on the thumb with the
    other fingers' contact (here it leaves finger 1 with none: the grasp's
    opposition lost); keep_finger holds each finger to its share of its own."""
    f = _finger_balls({"f0_l4": (0.003, 3000), "f1_l4": (0.003, 3000), "f2_l4": (0.006, 400)}, hand)
    kw = {"seed": 3, **FAST}
    free = optimise_demonstration(f, np.eye(4), np.zeros(14), hand, keep_finger=0.0, **kw)
    before = hand.finger_sums(free.masses_before)
    assert (before > 0.03).all(), before  # every finger touches in the demonstration
    assert hand.finger_sums(free.masses_after)[1] < 0.1 * before[1]
    held = optimise_demonstration(f, np.eye(4), np.zeros(14), hand, **kw)
    after = hand.finger_sums(held.masses_after)
    assert KEEP_FINGER_SHARE == 0.5 and (after >= 0.5 * before).all(), (before, after)
    assert held.mass_after >= held.mass_before
    with pytest.raises(KinaestheticError, match="share"):
        optimise_demonstration(f, np.eye(4), np.zeros(14), hand, keep_finger=-0.1)


def test_result_inside_neighbourhood_and_limits(
    away: KinaestheticResult, sunk: KinaestheticResult, hand: HandModel
) -> None:
    nb = Neighbourhood()
    lo, hi = joint_limits(hand)
    for r in (away, sunk):
        dt, da, dq = r.change()
        assert dt <= nb.max_translation + 1e-12
        assert da <= nb.max_rotation + 1e-9
        assert dq <= nb.max_joint + 1e-12
        assert (r.h_c >= lo - 1e-12).all() and (r.h_c <= hi + 1e-12).all()
        assert np.array_equal(r.h_c[:2], r.h_c_before[:2])  # RP joints held
        rot = r.h_w[:3, :3]
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-9) and np.linalg.det(rot) > 0


def test_tight_neighbourhood_is_respected(features: SurfaceFeatures, hand: HandModel) -> None:
    nb = Neighbourhood(max_translation=0.001, max_rotation=np.radians(1.0), max_joint=0.0)
    r = optimise_demonstration(
        features, _shifted(0.004), np.zeros(14), hand, neighbourhood=nb, steps=4, samples=16
    )
    dt, da, dq = r.change()
    assert dt <= 0.001 + 1e-12 and da <= np.radians(1.0) + 1e-9 and dq == 0.0


def test_history_best_is_monotone_and_ends_at_result(away: KinaestheticResult) -> None:
    h = away.history
    assert len(h) == FAST["steps"] + 1 and h[0] == pytest.approx(away.objective_before)
    assert (np.diff(h) >= 0).all() and h[-1] == pytest.approx(away.objective_after)


def test_after_values_match_a_fresh_evaluation(
    away: KinaestheticResult, features: SurfaceFeatures, hand: HandModel
) -> None:
    from rpgrip.planner.contact_model import contact_masses

    poses = hand.world_link_poses(away.h_w, away.h_c)
    assert np.allclose(contact_masses(features, poses, hand), away.masses_after)
    coll = SoftCollisionModel.from_features(features)
    assert np.allclose(coll.link_penalties(hand, poses), away.collision_after)


def test_pruned_collisions_equal_the_models(features: SurfaceFeatures, hand: HandModel) -> None:
    rng = np.random.default_rng(0)
    hw = np.tile(np.eye(4), (20, 1, 1))
    hw[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=(20, 3))).as_matrix()
    hw[:, :3, 3] = rng.normal(scale=0.02, size=(20, 3)) - [0.005, 0, 0]
    poses = hand.world_link_poses(hw, rng.uniform(0, 0.6, (20, 14)))
    coll = SoftCollisionModel.from_features(features)
    expect = coll.link_penalties(hand, poses)
    assert expect.sum() > 0
    assert np.allclose(_LinkCollisions(coll, hand)(poses), expect)


def test_deterministic_for_a_seed(features: SurfaceFeatures, hand: HandModel) -> None:
    args = (features, _shifted(0.004), np.zeros(14), hand)
    a = optimise_demonstration(*args, seed=7, steps=5, samples=16)
    b = optimise_demonstration(*args, seed=7, steps=5, samples=16)
    assert np.array_equal(a.h_w, b.h_w) and np.array_equal(a.h_c, b.h_c)
    assert np.array_equal(a.history, b.history)


def test_report_and_plot(
    away: KinaestheticResult, sunk: KinaestheticResult, tmp_path: object
) -> None:
    from pathlib import Path

    out = Path(str(tmp_path))
    rep = kinaesthetic_report([away, sunk])
    text = json.dumps(rep)  # JSON-able
    assert len(json.loads(text)["demonstrations"]) == 2
    d = rep["demonstrations"][1]
    assert d["name"] == "demo 2"
    assert d["collision"]["before"] == pytest.approx(sunk.total_collision_before)
    assert set(d["per_link"]) == set(sunk.link_names)
    write_report([away, sunk], out / "k.json")
    assert json.loads((out / "k.json").read_text()) == json.loads(text)
    png = out / "fig10.png"
    plot_kinaesthetic([away, sunk], png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert sorted(p.name for p in out.iterdir()) == ["fig10.png", "k.json"]  # no temp left
    with pytest.raises(KinaestheticError):
        plot_kinaesthetic([], out / "empty.png")


@pytest.mark.parametrize(
    "h_w, h_c",
    [
        (np.eye(4), np.r_[np.zeros(13), np.nan]),
        (np.eye(4), np.zeros(13)),
        (np.diag([1.0, 1.0, 1.1, 1.0]), np.zeros(14)),  # scaled, not rigid
        (np.diag([1.0, 1.0, -1.0, 1.0]), np.zeros(14)),  # a reflection
        (np.r_[np.eye(4)[:3], [[0.0, 0.0, 0.1, 1.0]]], np.zeros(14)),  # projective row
        (np.full((4, 4), np.inf), np.zeros(14)),
        (np.eye(3), np.zeros(14)),
    ],
)
def test_bad_input_is_a_typed_error(
    features: SurfaceFeatures, hand: HandModel, h_w: np.ndarray, h_c: np.ndarray
) -> None:
    with pytest.raises(KinaestheticError) as e:
        optimise_demonstration(features, h_w, h_c, hand, steps=1, samples=4)
    assert isinstance(e.value, PlannerError)


def test_bad_settings_are_typed_errors(features: SurfaceFeatures, hand: HandModel) -> None:
    with pytest.raises(KinaestheticError):
        Neighbourhood(max_translation=-1.0)
    with pytest.raises(KinaestheticError):
        optimise_demonstration(features, np.eye(4), np.zeros(14), hand, samples=1)
    with pytest.raises(KinaestheticError):
        optimise_demonstration(features, np.eye(4), np.zeros(14), hand, zeta=np.nan)
