"""`rpgrip bench motion`: a fixed set of planning queries in the table + cage scene.

Queries: pairs of random collision-free arm configurations (uniform in the
joint limits, the grasp frame above the table top), from a seeded generator,
so every run plans the same 50 queries. Per query: the planning time (OMPL
solve + simplification, collision checks included), Ruckig's time, the dense
re-check's time and samples, and the re-check's collisions against a checker
with no margin (contact). Planning failures count against the success rate.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from rpgrip.host.arm_model import ArmModel
from rpgrip.host.collision import CollisionChecker
from rpgrip.host.motion import MotionPlanner, PlanningFailed, Sweep, dense_check
from rpgrip.host.spec import GRASP_FRAME
from rpgrip.sim.scenes import get_scene, scene_obstacles

SCENE = "table_cage"


def random_free_configuration(
    arm: ArmModel, checker: CollisionChecker, rng: np.random.Generator, min_height: float = 0.05
) -> np.ndarray:
    """Uniform in the limits, collision-free, the grasp frame `min_height` above the table."""
    for _ in range(10_000):
        q = arm.random_q(rng)
        if checker.is_valid(q) and arm.frame_pose(GRASP_FRAME, q)[2, 3] > min_height:
            return q
    raise RuntimeError("no collision-free configuration in 10 000 samples")


def queries(
    n: int, seed: int, arm: ArmModel, checker: CollisionChecker
) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        (random_free_configuration(arm, checker, rng), random_free_configuration(arm, checker, rng))
        for _ in range(n)
    ]


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None, "max": None}
    a = np.array(values)
    return {
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
    }


def bench_motion(
    queries_: int = 50, seed: int = 0, planner: str = "RRTConnect", timeout: float = 1.0
) -> dict[str, Any]:
    from ompl import util as ou

    # OMPL's global seed takes effect only before its first RNG: true in a fresh
    # `rpgrip bench motion` process, so the 50 queries also plan the same way.
    ou.RNG.setSeed(seed + 1)
    arm = ArmModel()
    obstacles = scene_obstacles(get_scene(SCENE).elements)
    checker = CollisionChecker(arm, obstacles)  # planning margin
    contact = CollisionChecker(arm, obstacles, margin=0.0)  # ground-truth-like re-check
    contact_sweep = Sweep(contact)
    mp = MotionPlanner(checker, planner=planner)
    plan_ms: list[float] = []
    ruckig_ms: list[float] = []
    recheck_ms: list[float] = []
    total_ms: list[float] = []
    samples: list[int] = []
    per_check_us: list[float] = []
    failures: list[str] = []
    collisions = 0
    attempts = 0
    for start, goal in queries(queries_, seed, arm, checker):
        c0 = checker.checks
        t0 = time.perf_counter()
        try:
            plan = mp.plan(start, goal, timeout=timeout)
        except PlanningFailed as exc:
            failures.append(f"{exc.reason}: {exc}")
            continue
        wall = time.perf_counter() - t0
        attempts += plan.attempts
        plan_ms.append(plan.timings["plan"] * 1e3)
        ruckig_ms.append(plan.timings["ruckig"] * 1e3)
        recheck_ms.append(plan.timings["recheck"] * 1e3)
        total_ms.append(wall * 1e3)
        samples.append(plan.dense_samples)
        per_check_us.append(wall / max(1, checker.checks - c0) * 1e6)
        _, bad, _ = dense_check(plan.trajectory, contact, contact_sweep)
        collisions += bad
    ok = len(plan_ms)
    return {
        "scene": SCENE,
        "planner": planner,
        "queries": queries_,
        "seed": seed,
        "ompl_seed": int(ou.RNG.getSeed()),
        "succeeded": ok,
        "success_rate": ok / queries_ if queries_ else 0.0,
        "failures": failures,
        "planning_ms": _stats(plan_ms),  # OMPL solve + simplify, collision checking included
        "ruckig_ms": _stats(ruckig_ms),
        "recheck_ms": _stats(recheck_ms),
        "total_ms": _stats(total_ms),  # plan + Ruckig + dense re-check (+ retries)
        "recheck_samples": _stats([float(s) for s in samples]),
        "dense_recheck_collisions": collisions,  # samples in contact (margin 0), all queries
        "attempts_per_success": attempts / ok if ok else None,
        "wall_us_per_check": float(np.median(per_check_us)) if per_check_us else None,
        "targets": {"success_rate": 0.98, "planning_ms_median": 50.0, "collisions": 0},
    }


__all__ = ["bench_motion", "queries", "random_free_configuration"]
