"""The hand's ceiling: which taught grasp types hold an object-pose at all.

A trial's failure can be the planner's (it chose badly) or the hand's (no grasp
it was taught takes that object in that pose). To tell them apart, each
object-pose of a benchmark is also grasped with every taught grasp *type* placed
by ground truth, the way the scripted operator teaches (`TaughtGrasp.palm_pose_on`:
the object's true shape seen from above, the RP joints turned by hand, the
taught grip), then executed and judged exactly as a trial (`judge.lift_and_hold`,
the same push rule). The ceiling of a set is the share of its object-poses where
at least one type holds; `success / ceiling` is then what the planner makes of
what the hand can do.

Each object-pose is one job (`run_ceiling`), its types one after the other,
each in a fresh simulator of the same seed as the trials' (so the same object
pose). Grasps 4, 6 and 8 (the three envelopes at RP 0/0) are one type on a new
object. Results are cached per object-pose under the work folder, keyed by
everything they depend on (the object, the seeds, the hand, the taught types,
the physics' pace), not by the models: a run with new models reuses them.

One placement per type is a lower bound of what a perfect placement could do:
an object-pose outside the ceiling is one these placements do not take.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rpgrip.host.files import write_json_atomic
from rpgrip.host.spec import DEFAULT_SPEC
from rpgrip.sim.stats import wilson_interval
from rpgrip.sim.teaching import TaughtGrasp, taught_grasps

PUSH_LIMIT = 0.02  # m, as a trial's "collision": pushed this much before a failed lift
DEVICE_ERROR = "device error"
DEVICE_ATTEMPTS = 2  # a placement that met a device fault is run again once


@dataclass(frozen=True)
class CeilingSpec:
    """One object-pose: its object-list line, the trial seed, the grasp numbers."""

    object_line: str
    object_label: str
    pose: int
    seed: int
    grasps: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    device_seed: int = 0
    sensor_model: str | None = None
    real_time_factor: float = 1.0

    def key(self) -> dict[str, Any]:
        """What the result depends on (the cache key)."""
        types = [repr(g) for g in taught_grasps(list(self.grasps))]
        return {
            "object": self.object_line,
            "shape": collision_shape_key(self.object_line),
            "seed": self.seed,
            "device_seed": self.device_seed,
            "hand": repr(DEFAULT_SPEC),
            "types": types,
            "real_time_factor": self.real_time_factor,
            "version": CEILING_VERSION,
        }


CEILING_VERSION = 3  # bump when the placement, the grip or the judgement changes


@dataclass
class TypeOutcome:
    """How one grasp type placed by ground truth did."""

    grasps: list[int]  # the taught grasps of this type
    held: bool = False
    reason: str = ""
    message: str = ""
    pushed_cm: float = 0.0
    seconds: float = 0.0


@dataclass
class CeilingResult:
    object: str
    pose: int
    seed: int
    types: list[TypeOutcome] = field(default_factory=list)

    @property
    def held_by(self) -> list[int]:
        return sorted(n for t in self.types if t.held for n in t.grasps)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["held_by"] = self.held_by
        return out


def collision_shape_key(object_line: str) -> str:
    """What an object collides as, beyond its line: a mesh's decomposition."""
    from rpgrip.sim.objects import parse_object_line, vhacd_params

    spec = parse_object_line(object_line)
    return "" if spec is None or spec.kind != "mesh" else repr(vhacd_params(spec))


def grip_types(numbers: Sequence[int]) -> list[list[TaughtGrasp]]:
    """The taught grasps grouped by what they do to a new object, in order."""
    groups: dict[tuple[Any, ...], list[TaughtGrasp]] = {}
    for g in taught_grasps(list(numbers)):
        groups.setdefault(g.grip_type, []).append(g)
    return list(groups.values())


def _place_and_hold(spec: CeilingSpec, taught: TaughtGrasp, outcome: TypeOutcome) -> None:
    """One type in a fresh simulator: place by ground truth, grip, lift, judge."""
    from rpgrip.host.errors import RpgripError
    from rpgrip.host.motion import ExecutionFailed, PlanningFailed, seed_planners
    from rpgrip.planner.execution import (
        CAPTURE_Q,
        PREGRASP_OFFSET,
        GraspExecutionError,
        grip,
        grip_command,
        object_obstacle,
        open_hand,
    )
    from rpgrip.sim.grasp_experiment import connect_host
    from rpgrip.sim.judge import lift_and_hold
    from rpgrip.sim.objects import parse_object_line
    from rpgrip.sim.simulator import SimOptions, Simulator

    obj = parse_object_line(spec.object_line)
    assert obj is not None
    seed_planners(spec.seed)
    options = SimOptions(scene="grasp", objects=[obj], seed=spec.seed,
                         device_seed=spec.device_seed, home_q=tuple(CAPTURE_Q),
                         real_time_factor=spec.real_time_factor)  # fmt: skip
    try:
        with Simulator(options) as sim, connect_host(sim, spec.sensor_model) as (arm, gripper):
            name = sim.object_names()[0]
            surface = sim.object_seen_from_above(name)
            try:
                palm = taught.palm_pose_on(surface)
            except ValueError as exc:
                raise GraspExecutionError(str(exc), "no placement") from exc
            sim.turn_rp_joints_by_hand([float(np.radians(a)) for a in taught.rp_deg])
            arm.set_hand(open_hand(gripper.joint_state().h_c))
            arm.set_target(object_obstacle(surface))
            start = sim.object_centre(name)
            try:
                arm.approach(palm, PREGRASP_OFFSET)
            except (PlanningFailed, ExecutionFailed) as exc:
                raise GraspExecutionError(f"approach: {exc}", "approach failed") from exc
            grip(gripper, grip_command(gripper, taught.effort, taught.travel))
            pushed = float(np.linalg.norm(sim.object_centre(name) - start))
            held = lift_and_hold(sim, arm, gripper, name)
            outcome.held, outcome.reason = held.success, held.reason
            outcome.pushed_cm = round(pushed * 100, 2)
            if not held.success and pushed > PUSH_LIMIT:
                outcome.reason = "collision"
    except GraspExecutionError as exc:
        outcome.reason, outcome.message = exc.stage, str(exc)
    except RpgripError as exc:  # on the way in or out too (opening the ports, torque off)
        outcome.held = False
        outcome.reason, outcome.message = DEVICE_ERROR, f"{type(exc).__name__}: {exc}"


def ceiling_job(payload: dict[str, Any]) -> dict[str, Any]:
    """`rpgrip.sim.jobs`' entry point: every grasp type on one object-pose."""
    fields: dict[str, Any] = dict(payload, grasps=tuple(payload["grasps"]))
    return run_ceiling(CeilingSpec(**fields))


def run_ceiling(spec: CeilingSpec) -> dict[str, Any]:
    """Every grasp type on one object-pose, in this process."""
    import time

    res = CeilingResult(spec.object_label, spec.pose, spec.seed)
    for group in grip_types(spec.grasps):
        t0 = time.perf_counter()
        for _ in range(DEVICE_ATTEMPTS):  # a device fault is no verdict on the hand: again
            outcome = TypeOutcome([g.number for g in group])
            _place_and_hold(spec, group[0], outcome)
            if outcome.reason != DEVICE_ERROR:
                break
        outcome.seconds = round(time.perf_counter() - t0, 2)
        res.types.append(outcome)
    return res.to_dict()


# --- the cache and the figures ---------------------------------------------------------


def cache_path(cache_dir: Path, spec: CeilingSpec) -> Path:
    digest = hashlib.sha256(json.dumps(spec.key(), sort_keys=True).encode()).hexdigest()
    return cache_dir / f"{spec.object_label}_p{spec.pose}_{digest[:12]}.json"


def cached(cache_dir: Path, spec: CeilingSpec) -> dict[str, Any] | None:
    """The stored result for `spec`, if its key matches (else None)."""
    path = cache_path(cache_dir, spec)
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if stored.get("key") != json.loads(json.dumps(spec.key())) or "result" not in stored:
        return None
    result: dict[str, Any] = stored["result"]
    return result


def store(cache_dir: Path, spec: CeilingSpec, result: dict[str, Any]) -> None:
    """Keep a finished result (never a crash or a device fault: those are run
    again next time, as they say nothing about the hand)."""
    if "crashed" in result or any(t["reason"] == DEVICE_ERROR for t in result["types"]):
        return
    write_json_atomic(cache_path(cache_dir, spec), {"key": spec.key(), "result": result})


def summarise_ceiling(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The ceiling: object-poses where some type held, of all; which types held
    how often; the object-poses outside it, with each type's reason."""
    n = len(results)
    inside = [r for r in results if r.get("held_by")]
    per_type: dict[str, int] = {}
    for r in results:
        for t in r.get("types", []):
            label = "/".join(str(g) for g in t["grasps"])
            per_type[label] = per_type.get(label, 0) + bool(t["held"])
    outside = [
        {
            "object": r["object"],
            "pose": r["pose"],
            "reasons": r.get("crashed")
            or {"/".join(map(str, t["grasps"])): t["reason"] for t in r.get("types", [])},
        }
        for r in results
        if not r.get("held_by")
    ]
    faults = sum(
        1 for r in results for t in r.get("types", []) if t["reason"] == DEVICE_ERROR
    ) + sum(1 for r in results if "crashed" in r)
    return {
        "object_poses": n,
        "inside": len(inside),
        "device_faults": faults,  # placements that gave no verdict (a lower bound then)
        "ceiling": len(inside) / n if n else None,
        "interval95": list(wilson_interval(len(inside), n)),
        "held_per_type": per_type,
        "outside": outside,
    }
