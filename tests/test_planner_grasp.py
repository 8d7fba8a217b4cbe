"""Demonstration files, the configuration model C^g and grasp generation (eq. 6)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from planner_objects import CAMERA, ellipsoid_cloud, pose_error, transform_features
from scipy.spatial.transform import Rotation

from rpgrip.host.motor_command import MotorCommand
from rpgrip.planner.demonstration import (
    Demonstration,
    DemonstrationError,
    DemonstrationFileError,
    GripperMismatchError,
)
from rpgrip.planner.errors import PlannerError
from rpgrip.planner.features import SurfaceFeatures, compute_features
from rpgrip.planner.grasp_optimisation import (
    ConfigurationModel,
    NoFeasibleGraspError,
    OptimisationReport,
    TrainedGrasp,
    generate_grasps,
    joint_limits,
    learn_grasp,
)
from rpgrip.planner.hand import HandModel
from rpgrip.planner.query import query_density

# The synthetic object of test_planner_contact: an ellipsoid against the thumb's pad.
MOTOR = MotorCommand(travel_m={1: 0.012, 2: 0.010, 3: 0.010}, current_a={1: 0.6, 2: 0.4, 3: 0.4})
FAST = dict(n_samples=800, stages=3, steps=15, query_kernels=3000)


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return HandModel.from_spec()


@pytest.fixture(scope="module")
def features() -> SurfaceFeatures:
    return compute_features(ellipsoid_cloud(), CAMERA)


@pytest.fixture(scope="module")
def grasp(features: SurfaceFeatures, hand: HandModel) -> TrainedGrasp:
    return learn_grasp(features, np.eye(4), np.zeros(14), hand, MOTOR, name="thumb-pad")


def _demo(**kw: object) -> Demonstration:
    args: dict[str, object] = dict(
        cloud=ellipsoid_cloud(2000),
        camera=CAMERA,
        h_w=np.eye(4),
        h_c=np.linspace(0, 0.5, 14),
        motor=MOTOR,
        object_name="ellipsoid",
    )
    args.update(kw)
    return Demonstration(**args)  # type: ignore[arg-type]


def test_demonstration_round_trip(tmp_path: Path) -> None:
    d = _demo()
    path = d.save(tmp_path / "sub" / "demo.npz")
    back = Demonstration.load(path)
    assert np.array_equal(back.cloud, d.cloud) and np.array_equal(back.h_c, d.h_c)
    assert np.array_equal(back.h_w, d.h_w) and np.array_equal(back.camera, d.camera)
    assert back.motor == d.motor and back.object_name == "ellipsoid"
    assert back.gripper == d.gripper
    assert [p.name for p in path.parent.iterdir()] == ["demo.npz"]  # no temporary left


def test_a_scan_cut_to_its_first_views_keeps_their_points_and_cameras() -> None:
    """A turntable scan learned from as a test object is seen: view 0 alone."""
    cloud = ellipsoid_cloud(2000)
    views = np.arange(len(cloud)) % 3
    cams = np.array([CAMERA, -np.asarray(CAMERA), [0.0, 0.0, 1.0]])
    scan = _demo(cloud=cloud, views=views, cameras=cams)
    one = scan.first_views(1)
    assert np.array_equal(one.cloud, cloud[views == 0])
    assert one.cameras is not None and one.cameras.tolist() == [CAMERA.tolist()]
    assert [cam.tolist() for _, cam in one.view_clouds()] == [CAMERA.tolist()]
    assert len(scan.first_views(2).view_clouds()) == 2
    assert scan.first_views(3) is scan and _demo().first_views(1).views is None
    with pytest.raises(DemonstrationError, match="at least 1 view"):
        scan.first_views(0)


def test_demonstration_bad_files(tmp_path: Path) -> None:
    with pytest.raises(DemonstrationFileError, match="no such"):
        Demonstration.load(tmp_path / "missing.npz")
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(b"not a zip at all")
    with pytest.raises(DemonstrationFileError):
        Demonstration.load(bad)
    d = _demo()
    for change, err in (
        ({"version": 99}, "version 99"),
        ({"kind": "something-else"}, "expected"),
    ):
        meta = {**d.metadata(), **change}
        p = tmp_path / "edited.npz"
        np.savez(p, meta=np.array(json.dumps(meta)), cloud=d.cloud, h_w=d.h_w, h_c=d.h_c)
        with pytest.raises(DemonstrationFileError, match=err):
            Demonstration.load(p)
    other = _demo(gripper="someone-elses-gripper").save(tmp_path / "other.npz")
    with pytest.raises(GripperMismatchError):
        Demonstration.load(other)
    assert Demonstration.load(other, gripper=None).gripper == "someone-elses-gripper"
    p = tmp_path / "no_h_c.npz"
    np.savez(p, meta=np.array(json.dumps(d.metadata())), cloud=d.cloud, h_w=d.h_w)
    with pytest.raises(DemonstrationFileError, match="incomplete"):
        Demonstration.load(p)
    assert issubclass(DemonstrationFileError, PlannerError)
    with pytest.raises(DemonstrationError):
        _demo(h_c=np.zeros(13))
    with pytest.raises(DemonstrationError):
        _demo(cloud=np.full((5, 3), np.nan))
    with pytest.raises(DemonstrationError):
        _demo(h_w=np.diag([1.0, 1.0, -1.0, 1.0]))


def test_configuration_model_limits() -> None:
    lo, hi = joint_limits()
    assert lo[0] == 0.0 and hi[0] == pytest.approx(np.pi / 2)
    cg = ConfigurationModel.around(np.zeros(14), sigma=0.5)
    s = cg.sample(2000, np.random.default_rng(0))
    assert (s >= lo).all() and (s <= hi).all()
    ll = cg.log_likelihood(np.stack([cg.mean, cg.mean + 0.2, lo - 0.1]))
    assert ll[0] > ll[1] and ll[2] == -np.inf


def test_same_object_returns_the_demonstrated_grasp(
    features: SurfaceFeatures, hand: HandModel, grasp: TrainedGrasp
) -> None:
    rep = OptimisationReport()
    out = generate_grasps([grasp], features, hand, np.random.default_rng(3), report=rep, **FAST)
    top = out[0]
    dp, ang = pose_error(top.h_w, np.eye(4))
    assert dp < 0.010 and ang < 20.0, (dp, ang)
    assert top.motor == MOTOR and top.name == "thumb-pad"
    assert set(top.link_log_q) == {m.name for m in grasp.contacts.models}
    assert top.log_likelihood == pytest.approx(top.log_contact + top.log_config + top.log_collision)
    assert [c.log_likelihood for c in out] == sorted((c.log_likelihood for c in out), reverse=True)
    # The best stage score never falls, and beats the seeds.
    assert np.all(np.diff(rep.best) >= 0) and rep.best[-1] >= rep.seed_best
    assert rep.samples == [800, 80, 10]
    # Random wrist poses around the object score far lower on the links' densities.
    rng = np.random.default_rng(4)
    hw = np.tile(np.eye(4), (200, 1, 1))
    hw[:, :3, :3] = Rotation.random(200, random_state=5).as_matrix()
    hw[:, :3, 3] = rng.normal(scale=0.03, size=(200, 3))
    links = hand.world_link_poses(hw, np.zeros((200, 14)))
    for m in grasp.contacts.models:
        qd = query_density(m, features, rng, n=1500)
        rand = qd.log_likelihood(links[:, m.link])
        assert top.link_log_q[m.name] > np.max(rand[np.isfinite(rand)], initial=-np.inf)


def test_moved_object_moves_the_grasp(
    features: SurfaceFeatures, hand: HandModel, grasp: TrainedGrasp
) -> None:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("zyx", [70, -30, 20], degrees=True).as_matrix()
    t[:3, 3] = [0.3, -0.2, 0.1]
    out = generate_grasps(
        [grasp], transform_features(features, t), hand, np.random.default_rng(6), **FAST
    )
    dp, ang = pose_error(out[0].h_w, t)
    assert dp < 0.010 and ang < 20.0, (dp, ang)


def test_ranked_candidates_are_distinct_options(
    features: SurfaceFeatures, hand: HandModel, grasp: TrainedGrasp
) -> None:
    """Annealing leaves near-copies of a peak; the top K holds distinct ones."""
    out = generate_grasps([grasp], features, hand, np.random.default_rng(3), **FAST)
    assert len(out) > 1
    for i, a in enumerate(out):
        for b in out[:i]:
            dp, ang = pose_error(a.h_w, b.h_w)
            assert dp >= 0.01 or ang >= 20.0, (dp, ang)


def test_seeds_are_screened_to_the_best_of_a_larger_pool(
    features: SurfaceFeatures, hand: HandModel, grasp: TrainedGrasp
) -> None:
    """With no annealing steps the result is the seeds themselves: 100 screened
    from 4000 by contact and configuration start far better than 100 drawn (their
    median), and the best of them is no worse."""
    few, screened = OptimisationReport(), OptimisationReport()
    kw = dict(n_samples=100, stages=1, steps=0, query_kernels=1500, top_k=3)
    a = generate_grasps([grasp], features, hand, np.random.default_rng(8), seed_pool=100,
                        report=few, **kw)  # fmt: skip
    b = generate_grasps([grasp], features, hand, np.random.default_rng(8), seed_pool=4000,
                        report=screened, **kw)  # fmt: skip
    assert few.seeds == 100 and screened.seeds == 4000 and screened.samples == [100]
    assert screened.seed_median > few.seed_median + 10.0, (few.seed_median, screened.seed_median)
    assert b[0].score >= a[0].score


def test_each_grasp_keeps_its_share_of_the_screened_seeds() -> None:
    from rpgrip.planner.grasp_optimisation import _best_per_grasp

    g = np.array([0] * 60 + [1] * 40)
    score = np.concatenate([np.arange(60.0) + 100.0, np.arange(40.0)])  # grasp 0 scores higher
    rows = _best_per_grasp(g, score, 10)
    assert sorted(g[rows].tolist()) == [0] * 6 + [1] * 4  # 60 % and 40 %, not the top 10
    assert set(score[rows[g[rows] == 1]]) == {36.0, 37.0, 38.0, 39.0}  # grasp 1's best


def test_the_annealing_culls_keep_each_grasps_share() -> None:
    """Between stages (and at each halving) every grasp keeps the best of its own
    samples: grasp 1's, all below grasp 0's, still climb on (on the plum's cloud
    the plum envelope's samples, slow to climb, were all culled by the first
    halving when the cull compared grasps)."""
    from rpgrip.planner.grasp_optimisation import _cull

    g = np.array([1, 0] * 50)
    key = np.where(g == 0, 100.0, 0.0) + np.arange(100.0)
    kept, dropped = _cull(g, key, 20)
    assert sorted(g[kept].tolist()) == [0] * 10 + [1] * 10
    assert list(key[kept]) == sorted(key[kept], reverse=True)  # best first
    assert sorted(np.concatenate([kept, dropped]).tolist()) == list(range(100))
    assert key[kept[g[kept] == 1]].min() > key[dropped[g[dropped] == 1]].max()


def test_grasps_are_ranked_by_their_links_evidence(
    features: SurfaceFeatures, hand: HandModel, grasp: TrainedGrasp
) -> None:
    """A grasp with twice the links (each model twice: twice the contact term at
    the same fit) counts sqrt(2) times the evidence, not twice, as on eq. 6's raw
    product, nor the same, as the mean per link would (which let a two-link
    grasp's best candidate win by its noise): the score weighs the contact term
    by sqrt(n_mean / n_g), and the candidates come in its order."""
    twice = TrainedGrasp(
        replace(grasp.contacts, models=tuple(grasp.contacts.models) * 2),
        grasp.config, MOTOR, "twice",
    )  # fmt: skip
    out = generate_grasps([grasp, twice], features, hand, np.random.default_rng(9), **FAST)
    n = np.array([len(grasp.contacts.models), 2 * len(grasp.contacts.models)], dtype=float)
    for c in out:
        rest = c.log_config + c.log_collision
        assert c.score == pytest.approx(c.log_contact * np.sqrt(n.mean() / n[c.grasp]) + rest)
    assert [c.score for c in out] == sorted((c.score for c in out), reverse=True)
    alone = generate_grasps([grasp], features, hand, np.random.default_rng(9), **FAST)[0]
    assert out[0].grasp == 1  # more links at the same fit: more evidence
    assert out[0].log_contact == pytest.approx(2 * alone.log_contact, abs=6.0)  # the same fit
    margin = out[0].score - (alone.log_contact * np.sqrt(n.mean() / n[0]) + alone.log_config)
    expected = (np.sqrt(2.0) - 1.0) * np.sqrt(n.mean() / n[0]) * alone.log_contact
    assert margin == pytest.approx(expected, abs=4.0)  # sqrt(2) times the evidence
    assert margin < out[0].log_contact - alone.log_contact - 10.0  # the raw product: twice


def test_infeasible_everywhere_raises(
    features: SurfaceFeatures, hand: HandModel, grasp: TrainedGrasp
) -> None:
    with pytest.raises(NoFeasibleGraspError):
        generate_grasps(
            [grasp],
            features,
            hand,
            np.random.default_rng(7),
            feasible=lambda h_w: False,
            n_samples=50,
            stages=1,
            steps=2,
            query_kernels=500,
        )
