"""The saved grasp model (planner/model.py): round trip, bad files, learn and plan."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from planner_objects import CAMERA, CENTRE, ellipsoid_cloud, pose_error
from scipy.spatial.transform import Rotation

from rpgrip.host.motor_command import MotorCommand
from rpgrip.planner.demonstration import Demonstration
from rpgrip.planner.errors import PlannerError
from rpgrip.planner.model import (
    GraspModel,
    ModelError,
    ModelFileError,
    ModelGripperMismatchError,
    candidates_to_json,
    learn_model,
    plan_grasps,
)

MOTOR = MotorCommand(travel_m={1: 0.012, 2: 0.010, 3: 0.010}, current_a={1: 0.6, 2: 0.4, 3: 0.4})
FAST = dict(n_samples=800, stages=3, steps=15, query_kernels=3000)


def _demo() -> Demonstration:
    return Demonstration(ellipsoid_cloud(), CAMERA, np.eye(4), np.zeros(14), MOTOR, "ellipsoid")


@pytest.fixture(scope="module")
def model() -> GraspModel:
    return learn_model([_demo()], optimise=False, files=["demo.npz"])[0]


def _fingertips_demo(rp_deg: float) -> Demonstration:
    """Two small balls, one against each RP finger's fingertip pad (none at the
    thumb), with the fingers open and turned to `rp_deg`."""
    from rpgrip.planner.hand import HandModel

    hand = HandModel.from_spec()
    h_c = np.zeros(14)
    h_c[:2] = np.radians(rp_deg)
    h_c[2:] = 0.0
    links = hand.world_link_poses(np.eye(4)[None], h_c[None])[0]
    rng = np.random.default_rng(1)
    balls = []
    for name in ("f1_l4", "f2_l4"):
        k = hand.link_index(name)
        pad = hand.centres[k] + np.array([hand.half_extents[k][0] + 0.008, 0.0, 0.0])
        centre = links[k][:3, :3] @ pad + links[k][:3, 3]
        d = rng.normal(size=(3000, 3))
        balls.append(centre + 0.008 * d / np.linalg.norm(d, axis=1, keepdims=True))
    return Demonstration(np.vstack(balls), CAMERA, np.eye(4), h_c, MOTOR, "two balls")


def test_opposition_refuses_fingers_that_close_side_by_side() -> None:
    """Contact models on both RP fingers and not the thumb hold at RP 0/0 (they
    close 120 degrees apart) but not at 60/60 (side by side): with `opposition`
    that demonstration is left out, and the reason says why."""
    for rp in (0.0, 60.0):
        model, _ = learn_model([_fingertips_demo(rp)], optimise=False)
        fingers = {m.name[:2] for m in model.grasps[0].contacts.models}
        assert fingers == {"f1", "f2"}, (rp, fingers)
    kept, _ = learn_model([_fingertips_demo(0.0)], optimise=False, min_fingers=2, opposition=True)
    assert kept.learner["opposition"] is True and not kept.learner["skipped"]
    with pytest.raises(ModelError, match="do not close against each other at RP 60, 60"):
        learn_model([_fingertips_demo(60.0)], optimise=False, skip_no_contact=True,
                    min_fingers=2, opposition=True)  # fmt: skip


def test_round_trip_gives_the_same_densities(model: GraspModel, tmp_path: Path) -> None:
    path = model.save(tmp_path / "sub" / "model.npz")
    assert [p.name for p in path.parent.iterdir()] == ["model.npz"]  # no temporary left
    back = GraspModel.load(path)
    assert back.metadata() == model.metadata()
    assert back.demonstrations == ({"file": "demo.npz", "object": "ellipsoid"},)
    rng = np.random.default_rng(0)
    for g0, g1 in zip(model.grasps, back.grasps, strict=True):
        assert g0.name == g1.name and g0.motor == g1.motor
        for a in ("mean", "sigma", "lower", "upper"):
            assert np.array_equal(getattr(g0.config, a), getattr(g1.config, a))
        assert np.array_equal(g0.contacts.masses, g1.contacts.masses)
        for m0, m1 in zip(g0.contacts.models, g1.contacts.models, strict=True):
            d0, d1 = m0.density, m1.density
            s = d0.sample(500, rng)
            assert np.array_equal(
                d0.log_density(s.p, s.q, s.r, cutoff=None),
                d1.log_density(s.p, s.q, s.r, cutoff=None),
            )
            assert np.array_equal(d0.log_pose_density(s.p, s.q), d1.log_pose_density(s.p, s.q))


def test_bad_model_files(model: GraspModel, tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="no such"):
        GraspModel.load(tmp_path / "missing.npz")
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(b"PK\x03\x04 truncated zip")
    with pytest.raises(ModelFileError):
        GraspModel.load(bad)
    arrays = model.arrays()
    for change, err in (
        ({"version": 99}, "version 99"),
        ({"kind": "rpgrip-demonstration"}, "expected"),
    ):
        p = tmp_path / "edited.npz"
        np.savez(p, meta=np.array(json.dumps({**model.metadata(), **change})), **arrays)
        with pytest.raises(ModelFileError, match=err):
            GraspModel.load(p)
    other = GraspModel(model.grasps, gripper="someone-elses-gripper").save(tmp_path / "o.npz")
    with pytest.raises(ModelGripperMismatchError):
        GraspModel.load(other)
    assert GraspModel.load(other, gripper=None).gripper == "someone-elses-gripper"
    p = tmp_path / "incomplete.npz"
    np.savez(
        p,
        meta=np.array(json.dumps(model.metadata())),
        **{k: v for k, v in arrays.items() if not k.endswith("_q")},
    )
    with pytest.raises(ModelFileError, match="incomplete"):
        GraspModel.load(p)
    assert issubclass(ModelFileError, PlannerError)
    with pytest.raises(ModelError):
        learn_model([], optimise=False)


def test_optimised_learning_writes_the_report(tmp_path: Path) -> None:
    m, results = learn_model([_demo()], optimise=True, report_dir=tmp_path / "rep")
    assert m.optimised and len(results) == 1
    assert results[0].objective_after >= results[0].objective_before
    rep = json.loads((tmp_path / "rep" / "kinaesthetic.json").read_text())
    assert len(rep["demonstrations"]) == 1
    assert (tmp_path / "rep" / "kinaesthetic.png").read_bytes()[:4] == b"\x89PNG"


def _ellipsoid_twins() -> list[np.ndarray]:
    """The identity wrist pose and its images under the ellipsoid's half turns."""
    twins = [np.eye(4)]
    for axis in "xyz":
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_euler(axis, 180, degrees=True).as_matrix()
        turn[:3, 3] = CENTRE - turn[:3, :3] @ CENTRE
        twins.append(turn)
    return twins


def test_plan_on_the_moved_object_returns_the_demonstrated_grasp(model: GraspModel) -> None:
    """Same object in a new pose, from its own cloud (features recomputed): the top
    grasp relative to the object is the demonstrated one (h_w = I relative), or
    its twin under the ellipsoid's symmetry (a half turn about one of its axes
    through its centre: the same grasp of the same surface, equally good)."""
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("zyx", [50, 0, 0], degrees=True).as_matrix()
    t[:3, 3] = [0.05, -0.03, 0.0]
    cloud = ellipsoid_cloud(seed=1)  # another sample of the surface, seen as before
    rot = Rotation.from_matrix(t[:3, :3])
    out = plan_grasps(
        model, rot.apply(cloud) + t[:3, 3], camera=rot.apply(CAMERA) + t[:3, 3],
        rng=np.random.default_rng(1), top_k=5, **FAST,
    )  # fmt: skip
    relative = np.linalg.inv(t) @ out[0].h_w
    dp, ang = min(pose_error(relative, twin) for twin in _ellipsoid_twins())
    assert dp < 0.010 and ang < 20.0, (dp, ang)
    js = candidates_to_json(out)
    json.dumps(js, allow_nan=False)
    assert len(js) == len(out) and js[0]["name"] == model.grasps[0].name
    assert np.allclose(js[0]["h_w"], out[0].h_w) and len(js[0]["h_c"]) == 14
    assert set(js[0]["link_log_q"]) == {m.name for m in model.grasps[0].contacts.models}


def test_enclosure_depth_is_learned_saved_and_checked(tmp_path: Path) -> None:
    """With the support's height each grasp keeps its demonstration's enclosure
    depth; it survives a round trip, a file from before the rule loads without
    one, and a non-finite one is refused."""
    from rpgrip.planner.enclosure import demonstration_enclosure

    ruled = learn_model([_demo()], optimise=False, support_height=0.0)[0]
    plane = ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    want = demonstration_enclosure(ellipsoid_cloud(), np.eye(4), plane=plane)
    assert want is not None and ruled.grasps[0].enclosure == pytest.approx(want)
    assert ruled.learner["support_height"] == 0.0
    back = GraspModel.load(ruled.save(tmp_path / "ruled.npz"))
    assert back.grasps[0].enclosure == ruled.grasps[0].enclosure
    assert learn_model([_demo()], optimise=False)[0].grasps[0].enclosure is None
    meta = ruled.metadata()
    for g in meta["grasps"]:
        del g["enclosure"]
    old = tmp_path / "old.npz"
    np.savez(old, meta=np.array(json.dumps(meta)), **ruled.arrays())
    assert GraspModel.load(old).grasps[0].enclosure is None
    meta["grasps"][0]["enclosure"] = float("nan")
    bad = tmp_path / "nan.npz"
    np.savez(bad, meta=np.array(json.dumps(meta)), **ruled.arrays())
    with pytest.raises(ModelFileError, match="enclosure"):
        GraspModel.load(bad)


def test_fingers_inside_the_outline_are_learned_saved_and_checked(tmp_path: Path) -> None:
    """Which fingers a demonstration had inside the object's outline is learned with
    the support's height (none, for the thumb pad on the ellipsoid), survives a
    round trip, a file from before the rule loads with none, and a bad list is
    refused."""
    ruled = learn_model([_demo()], optimise=False, support_height=0.0)[0]
    assert ruled.grasps[0].inside == ()
    thumb_in = GraspModel((dataclasses.replace(ruled.grasps[0], inside=(0,)),))
    back = GraspModel.load(thumb_in.save(tmp_path / "in.npz"))
    assert back.grasps[0].inside == (0,)
    meta = thumb_in.metadata()
    del meta["grasps"][0]["inside"]
    old = tmp_path / "old.npz"
    np.savez(old, meta=np.array(json.dumps(meta)), **thumb_in.arrays())
    assert GraspModel.load(old).grasps[0].inside == ()
    for bad_value in ([3], ["thumb"], 0):
        meta["grasps"][0]["inside"] = bad_value
        bad = tmp_path / "bad.npz"
        np.savez(bad, meta=np.array(json.dumps(meta)), **thumb_in.arrays())
        with pytest.raises(ModelFileError, match="inside"):
            GraspModel.load(bad)


def test_opposition_is_judged_on_the_whole_scan_when_learning_from_one_view() -> None:
    """A single view hides the fingers on the far side of an envelope. Here view
    0 sees only the ball on finger 1's pad, view 1 the ball on finger 2's (they
    close against each other at RP 0/0). Learned from the first view, the grasp
    keeps the contact models of what that view saw (finger 1), and opposition,
    a fact of the demonstration, is judged on the whole scan: it is kept. A scan
    that never saw finger 2's ball is refused."""
    two = _fingertips_demo(0.0)
    n = two.cloud.shape[0] // 2  # f1's ball first, then f2's
    views = np.repeat([0, 1], [n, two.cloud.shape[0] - n])
    cameras = np.array([CAMERA, CAMERA])
    scan = Demonstration(two.cloud, CAMERA, two.h_w, two.h_c, MOTOR, "two balls",
                         views=views, cameras=cameras)  # fmt: skip
    kw = dict(optimise=False, skip_no_contact=True, min_fingers=2, opposition=True, views=1)
    model, _ = learn_model([scan], **kw)
    assert not model.learner["skipped"]
    assert {m.name[:2] for m in model.grasps[0].contacts.models} == {"f1"}
    seen_once = Demonstration(two.cloud[:n], CAMERA, two.h_w, two.h_c, MOTOR, "one ball")
    with pytest.raises(ModelError, match="1 finger"):
        learn_model([seen_once], **kw)


def test_the_kinaesthetic_optimisation_moves_the_hand_against_the_whole_scan() -> None:
    """Learned from one view, the demonstration's hand is still optimised against
    the whole scan: view 0 sees the ball on finger 1's pad only, and against it
    finger 2's ball, on the far side, would not exist (the optimisation would
    pull the hand onto what one view saw). Both pads keep their contact mass."""
    two = _fingertips_demo(0.0)
    n = two.cloud.shape[0] // 2  # f1's ball first, then f2's
    views = np.repeat([0, 1], [n, two.cloud.shape[0] - n])
    scan = Demonstration(two.cloud, CAMERA, two.h_w, two.h_c, MOTOR, "two balls",
                         views=views, cameras=np.array([CAMERA, CAMERA]))  # fmt: skip
    _, results = learn_model([scan], optimise=True, views=1)
    (res,) = results
    mass = dict(zip(res.link_names, res.masses_before, strict=True))
    assert mass["f1_l4"] > 0 and mass["f2_l4"] > 0, mass
    after = dict(zip(res.link_names, res.masses_after, strict=True))
    assert after["f2_l4"] > 0.5 * mass["f2_l4"], (mass, after)
