"""`rpgrip bench planner`: seconds per grasp-planning query, on one core.

A query: the single-view cloud of a novel object -> surface features -> query
densities of the 8 trained grasps -> eq. 6 annealing -> the ranked list.

Data (fixed seeds). With source "sim" (default) every cloud is rendered by the
simulator's depth camera (noise and calibration error on): the demonstrations
on the objects of the "train" scene (sim/data/objects_train.txt, upright), the
queries on the objects of the "test" set in the "grasp" scene, table cropped
(points 5 mm above the top, in the workspace grown by 8 cm). With "synthetic",
ellipsoids seen from the same camera. The demonstrated hand poses are synthetic:
the open hand top-down over the object (a random yaw and RP angle), brought down
as far as its approach clears the object and the table, and each finger closed
along a fixed flexion profile until it first comes within 2 mm of the cloud
(what a tendon closing on the object does, kinematically).
"""

from __future__ import annotations

import inspect
import os
import platform
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import DEFAULT_SPEC, DEG, N_FINGERS, N_FLEXION, N_JOINTS, N_RP
from rpgrip.planner.contact_model import ContactModelError
from rpgrip.planner.demonstration import Demonstration
from rpgrip.planner.enclosure import EnclosureCheck
from rpgrip.planner.grasp_optimisation import OptimisationReport, generate_grasps, pose_error
from rpgrip.planner.hand import HandModel
from rpgrip.planner.model import learn_model, plan_grasps
from rpgrip.sim.scenes import TABLE_TOP_Z

FloatArray = NDArray[np.float64]

N_GRASPS = 8
MOTOR = MotorCommand(travel_m={1: 0.012, 2: 0.010, 3: 0.010}, current_a={1: 0.6, 2: 0.4, 3: 0.4})
# An operator keeps the open fingertips this much above the least clearance
# the planner allows, rather than scraping the table.
DEMO_MARGIN = 0.002  # m
# Flexion profile of a closing finger, a in [0, 1]: joints 1..4 (rad).
_OPEN = np.array([0.0, -30.0, 0.0, 0.0]) * DEG
_SHUT = np.array([70.0, 50.0, 60.0, 40.0]) * DEG


def _jsonable(v: Any) -> Any:
    """A setting as JSON: tuples as lists, numbers as floats/ints, the rest as text."""
    if isinstance(v, tuple | list):
        return [_jsonable(x) for x in v]
    if isinstance(v, bool | int | float | str) or v is None:
        return v
    return repr(v)


def _pin_one_core() -> dict[str, Any]:
    """Pin this process to one core and ask BLAS/OpenMP for one thread."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    info: dict[str, Any] = {"threads_env": "OMP/OPENBLAS/MKL_NUM_THREADS=1 (set in-process)"}
    try:
        cpu = min(os.sched_getaffinity(0))
        # Every thread, not only this one: BLAS starts its pool when numpy is
        # imported (before the variables above), and those threads would run on.
        tids = (
            [int(t) for t in os.listdir("/proc/self/task")]
            if os.path.isdir("/proc/self/task")
            else [0]
        )
        for tid in tids:
            os.sched_setaffinity(tid, {cpu})
        info["pinned_cpu"] = cpu
        info["pinned_threads"] = len(tids)
    except (AttributeError, OSError) as e:
        info["pinned_cpu"] = None
        info["pin_error"] = str(e)
    return info


def _crop(cloud: FloatArray) -> FloatArray:
    from rpgrip.sim.world import workspace_region

    (x0, x1), (y0, y1) = workspace_region(0.08)
    keep = (cloud[:, 2] > TABLE_TOP_Z + 0.005) & (cloud[:, 0] > x0) & (cloud[:, 0] < x1)
    keep &= (cloud[:, 1] > y0) & (cloud[:, 1] < y1)
    return cloud[keep]


def sim_cloud(scene: str, spec: Any, seed: int) -> tuple[FloatArray, FloatArray, str]:
    """The cropped single-view cloud (N,3) of one object in `scene`, the camera
    position and the object's name."""
    from rpgrip.sim.world import World

    with World.from_scene(scene, objects=[spec], seed=seed) as w:
        assert w.camera is not None
        cloud = _crop(w.camera.point_cloud())
        cam = np.asarray(w.camera.calibrated_pose.position, dtype=np.float64)
        name = w.objects()[0].name
    return cloud, cam, name


def table_support(cloud: FloatArray) -> FloatArray:
    """The table around an object's footprint as the planner's support points: a
    grid at the table top (the table the camera sees, without its noise)."""
    from rpgrip.planner.execution import SUPPORT_MARGIN, SUPPORT_SPACING

    lo = cloud[:, :2].min(axis=0) - SUPPORT_MARGIN
    hi = cloud[:, :2].max(axis=0) + SUPPORT_MARGIN
    xs, ys = (np.arange(a, b, SUPPORT_SPACING) for a, b in zip(lo, hi, strict=True))
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, TABLE_TOP_Z)])


def synthetic_cloud(seed: int) -> tuple[FloatArray, FloatArray, str]:
    """A single-view ellipsoid (random axes 15-45 mm) on the table."""
    from rpgrip.sim.scenes import CAMERA_EYE

    rng = np.random.default_rng(seed)
    axes = rng.uniform(0.015, 0.045, size=3)
    centre = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), axes[2]])
    rot = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi))
    cam = np.asarray(CAMERA_EYE, dtype=np.float64)
    d = rng.normal(size=(40000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = rot.apply(d * axes) + centre
    outward = rot.apply(d / axes)
    seen = (np.einsum("ij,ij->i", outward, cam - p) > 0) & (p[:, 2] > 0.005)
    return p[seen], cam, f"ellipsoid_{seed}"


def synthetic_hand_pose(
    cloud: FloatArray, hand: HandModel, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """A top-down demonstration pose (h_w, h_c) over `cloud`, as an operator brings
    the open hand down: as low as its approach clears the object (the enclosure
    check's sweep), the fingertips `DEMO_MARGIN` above the least clearance the
    planner keeps (`min_clearance`), then each finger closed to first contact."""
    h_w = np.eye(4)
    h_w[:3, :3] = (
        Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)) * Rotation.from_euler("x", np.pi)
    ).as_matrix()
    a = np.linspace(0.0, 1.0, 41)
    h_c = np.zeros((a.size, N_JOINTS))
    h_c[:, :N_RP] = rng.uniform(0.0, 90.0 * DEG, size=N_RP)
    check = EnclosureCheck(cloud, plane=((0.0, 0.0, TABLE_TOP_Z), (0.0, 0.0, 1.0)))
    top = float(cloud[:, 2].max())
    heights = np.arange(top + check.reach, top + 0.02, -0.002)
    heights = heights[heights >= TABLE_TOP_Z + check.min_clearance + DEMO_MARGIN + check.reach]
    poses = np.repeat(h_w[None], heights.size, axis=0)
    poses[:, :3, 3] = [*np.median(cloud[:, :2], axis=0), 0.0]
    poses[:, 2, 3] = heights
    clear = check.intrusion(poses, h_c[0]) <= check.max_intrusion
    # The lowest height from which the hand came down clear all the way.
    k = int(np.argmin(clear)) - 1 if not clear.all() else heights.size - 1
    h_w = poses[max(0, k)]
    pts = cloud[rng.permutation(len(cloud))[:3000]]
    flex = _OPEN + a[:, None] * (_SHUT - _OPEN)
    for m in range(N_FINGERS):
        s = N_RP + m * N_FLEXION
        h_c[:, s : s + N_FLEXION] = flex
    links = hand.world_link_poses(h_w, h_c)  # (A, L, 4, 4)
    dist = hand.signed_distance(links, pts).min(axis=-1)  # (A, L)
    out = h_c[0].copy()
    for m in range(N_FINGERS):
        first = 1 + m * (N_FLEXION + 1)
        d = dist[:, first : first + N_FLEXION + 1].min(axis=1)
        k = int(np.argmax(d < 0.002)) if (d < 0.002).any() else a.size - 1
        s = N_RP + m * N_FLEXION
        out[s : s + N_FLEXION] = flex[k]
    return h_w, out


def _training(source: str, seed: int, hand: HandModel) -> list[Demonstration]:
    from rpgrip.sim.objects import object_set

    rng = np.random.default_rng(seed)
    pool = object_set("train")
    demos: list[Demonstration] = []
    k = 0
    while len(demos) < N_GRASPS and k < 10 * N_GRASPS:
        if source == "sim":
            cloud, cam, name = sim_cloud("train", pool[k % len(pool)], seed + 100 + k)
        else:
            cloud, cam, name = synthetic_cloud(seed + 100 + k)
        k += 1
        h_w, h_c = synthetic_hand_pose(cloud, hand, rng)
        demo = Demonstration(cloud, cam, h_w, h_c, MOTOR, name)
        try:  # keep demonstrations whose hand touches the object
            learn_model([demo], optimise=False, support_height=TABLE_TOP_Z)
        except ContactModelError:
            continue
        demos.append(demo)
    return demos


def _recall(model: Any, demos: list[Demonstration], seed: int, settings: dict[str, Any]) -> Any:
    """Quality on known answers: plan on each demonstration's own cloud (untimed);
    is the demonstrated grasp ranked first, and how far is its best candidate from
    the demonstrated wrist pose h_w (the same object: it should come back)."""
    rows = []
    for k, d in enumerate(demos):
        out = plan_grasps(
            model, d.cloud, camera=d.camera, support=table_support(d.cloud),
            rng=np.random.default_rng(seed + 500 + k), **settings,
        )  # fmt: skip
        mine = [c for c in out if c.grasp == k]
        dp, ang = pose_error(mine[0].h_w, d.h_w) if mine else (None, None)
        rows.append(
            {
                "grasp": k,
                "top_is_demonstrated": out[0].grasp == k,
                "rank": next((i for i, c in enumerate(out) if c.grasp == k), None),
                "position_error_m": dp,
                "angle_error_deg": None if ang is None else float(np.degrees(ang)),
                "best_log_likelihood": out[0].log_likelihood,
            }
        )
    found = [r for r in rows if r["position_error_m"] is not None]
    position_errors = np.array([r["position_error_m"] for r in found], dtype=float)
    return {
        "what": "plan on each training cloud: the demonstrated grasp's best candidate vs the "
        "demonstrated h_w (angle errors of ~180 deg can be the object's symmetry)",
        "top_is_demonstrated": sum(bool(r["top_is_demonstrated"]) for r in rows)
        / max(1, len(rows)),
        "found_in_top_k": len(found) / max(1, len(rows)),
        "median_position_error_m": float(np.median(position_errors)) if found else None,
        "median_angle_error_deg": float(np.median([r["angle_error_deg"] for r in found]))
        if found
        else None,
        "rows": rows,
    }


def bench_planner(
    queries: int = 10,
    seed: int = 0,
    source: str = "sim",
    *,
    recall: bool = True,
    settings: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Median and p90 seconds per planning query (8 grasps, novel objects), and the
    quality reached: the best objective value per query and, on the training
    clouds (`recall`), how well the demonstrated grasps come back. `settings` are
    passed to `generate_grasps` (A/B of optimiser settings) and recorded."""
    if source not in ("sim", "synthetic"):
        raise ValueError(f"source must be 'sim' or 'synthetic', got {source!r}")
    opts = dict(settings or {})
    pin = _pin_one_core()
    hand = HandModel.from_spec(DEFAULT_SPEC)
    demos = _training(source, seed, hand)
    model, _ = learn_model(demos, optimise=False, seed=seed, support_height=TABLE_TOP_Z)
    from rpgrip.sim.objects import object_set

    tests = object_set("test")
    rows = []
    for i in range(queries):
        if source == "sim":
            cloud, cam, name = sim_cloud("grasp", tests[(seed + i) % len(tests)], seed + i)
        else:
            cloud, cam, name = synthetic_cloud(seed + 1000 + i)
        rep = OptimisationReport()
        c0, t0 = time.process_time(), time.perf_counter()
        out = plan_grasps(
            model, cloud, camera=cam, support=table_support(cloud),
            rng=np.random.default_rng(seed + i), report=rep, **opts,
        )  # fmt: skip
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows.append(
            {
                "object": name,
                "cloud_points": len(cloud),
                "seconds": dt,
                "cpu_seconds": cpu,
                "features_s": rep.features_seconds,
                "query_densities_s": rep.query_seconds,
                "annealing_s": float(sum(rep.seconds)),
                "candidates": len(out),
                "best_log_likelihood": out[0].log_likelihood,
                "best_log_contact": out[0].log_contact,
                "best_log_collision": out[0].log_collision,
                "stage_best": list(rep.best),
                "best_grasp": out[0].name,
            }
        )
    secs = np.array([r["seconds"] for r in rows])
    stage = {
        k: float(np.median([r[k] for r in rows]))
        for k in ("features_s", "query_densities_s", "annealing_s")
    }
    best = np.array([r["best_log_likelihood"] for r in rows])
    used = {
        k: p.default
        for k, p in inspect.signature(generate_grasps).parameters.items()
        if p.default is not inspect.Parameter.empty and k not in ("feasible", "report")
    }
    used.update(opts)
    return {
        "benchmark": "planner",
        "what": "seconds per planning query: single-view cloud of a novel object -> ranked grasps",
        "median_s": float(np.median(secs)),
        "p90_s": float(np.percentile(secs, 90)),
        "median_cpu_s": float(np.median([r["cpu_seconds"] for r in rows])),
        "stage_median_s": stage,
        "quality": {
            "what": "eq. 6 objective (log) of the top grasp per query: higher is better; "
            "the recall block plans on the demonstrations' own clouds",
            "best_log_likelihood_median": float(np.median(best)),
            "best_log_likelihood_mean": float(np.mean(best)),
            "recall": _recall(model, demos, seed, opts) if recall else None,
        },
        "queries": rows,
        "settings": {
            "source": source,
            "data": (
                "sim depth camera (noise on), train scene objects for demonstrations, test "
                "objects in the grasp scene for queries, table cropped"
                if source == "sim"
                else "synthetic single-view ellipsoids"
            ),
            "demonstration_poses": "synthetic: top-down palm, fingers closed to first contact",
            "trained_grasps": len(model.grasps),
            "training_objects": [d.object_name for d in demos],
            "contact_models": sum(len(g.contacts.models) for g in model.grasps),
            "seed": seed,
            "optimiser": {k: _jsonable(v) for k, v in used.items()},
            "collision": "soft collision model, grid nearest-point lookup",
        },
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            **pin,
        },
    }
