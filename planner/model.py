"""The saved grasp model: trained grasps plus where they came from; learn and plan.

A `GraspModel` is what `rpgrip learn` writes and `rpgrip plan` reads: the trained
grasps (`TrainedGrasp`: contact models of the touching links, C^g, the motor
command, a name) and metadata (kind, format version, the gripper spec's name,
the demonstrations it was learned from, whether their poses were the estimated
or the kinaesthetically optimised ones, the learner's parameters).

On disk: one .npz (arrays only, no pickles) with a JSON metadata string inside,
written to a temporary file next to the target, fsynced and renamed over it (as
`Demonstration.save`). Every kernel array is stored as float64 bits and restored
as is (`ObjectDensity.restore`), so a loaded model gives exactly the densities
it was saved with. Loading a missing, corrupt, other-kind, other-version or
other-gripper file raises `ModelFileError` (`ModelGripperMismatchError`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rpgrip.host.files import FileFormatError, read_npz, write_npz_atomic
from rpgrip.host.finger_kinematics import fingers_oppose
from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import DEFAULT_SPEC, DEG, N_FINGERS, N_JOINTS, N_RP, GripperSpec
from rpgrip.planner.collision_model import SoftCollisionModel
from rpgrip.planner.contact_model import (
    DEFAULT_DELTA,
    DEFAULT_LAMBDA,
    ContactModel,
    GraspContactModels,
    NoContactError,
    learn_contact_models,
)
from rpgrip.planner.demonstration import Demonstration
from rpgrip.planner.density import ObjectDensity
from rpgrip.planner.enclosure import (
    EnclosureCheck,
    demonstration_enclosure,
    demonstration_inside,
)
from rpgrip.planner.errors import DensityError, PlannerError
from rpgrip.planner.features import (
    DEFAULT_RADIUS,
    DEFAULT_VOXEL_SIZE,
    SurfaceFeatures,
    compute_features,
)
from rpgrip.planner.grasp_optimisation import (
    DEFAULT_CONFIG_SIGMA,
    DEFAULT_TOP_K,
    ConfigurationModel,
    GraspCandidate,
    OptimisationReport,
    TrainedGrasp,
    generate_grasps,
    learn_grasp,
)
from rpgrip.planner.hand import HandModel
from rpgrip.planner.kinaesthetic import (
    KinaestheticResult,
    optimise_demonstration,
    plot_kinaesthetic,
    write_report,
)

FloatArray = NDArray[np.float64]

MODEL_KIND = "rpgrip-grasp-model"
MODEL_VERSION = 1


class ModelError(PlannerError):
    """A grasp model cannot be built from the given demonstrations or arguments."""


class ModelFileError(ModelError):
    """A grasp-model file is missing, corrupt, of another kind or format version."""


class ModelGripperMismatchError(ModelFileError):
    """The model was learned for another gripper spec than the one asked for."""


@dataclass(frozen=True)
class GraspModel:
    """Trained grasps and the metadata saying how they were learned."""

    grasps: tuple[TrainedGrasp, ...]
    gripper: str = DEFAULT_SPEC.name
    demonstrations: tuple[dict[str, Any], ...] = ()  # {"file", "object"} per grasp
    optimised: bool = False  # kinaesthetically optimised (eq. 8) or estimated poses
    learner: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.grasps:
            raise ModelError("a grasp model needs at least one trained grasp")
        object.__setattr__(self, "grasps", tuple(self.grasps))
        object.__setattr__(self, "demonstrations", tuple(dict(d) for d in self.demonstrations))

    def metadata(self) -> dict[str, Any]:
        return {
            "kind": MODEL_KIND,
            "version": MODEL_VERSION,
            "gripper": self.gripper,
            "optimised": bool(self.optimised),
            "demonstrations": list(self.demonstrations),
            "learner": self.learner,
            "grasps": [_grasp_meta(g) for g in self.grasps],
        }

    def arrays(self) -> dict[str, FloatArray]:
        out: dict[str, FloatArray] = {}
        for i, g in enumerate(self.grasps):
            c = g.config
            out.update({f"g{i}_masses": g.contacts.masses, f"g{i}_supports": g.contacts.supports})
            out.update({f"g{i}_cmean": c.mean, f"g{i}_csigma": c.sigma})
            out.update({f"g{i}_clower": c.lower, f"g{i}_cupper": c.upper})
            for k, m in enumerate(g.contacts.models):
                d = m.density
                for a, v in (("p", d.p), ("q", d.q), ("r", d.r), ("w", d.weights)):
                    out[f"g{i}_m{k}_{a}"] = v
        return out

    def save(self, path: str | Path) -> Path:
        """Write atomically to `path` (.npz): temp file, fsync, rename."""
        try:
            return write_npz_atomic(path, self.metadata(), self.arrays())
        except (TypeError, ValueError) as e:
            raise ModelError(f"the model's metadata is not JSON-safe: {e}") from e
        except OSError as e:
            raise ModelFileError(f"cannot write grasp model {path}: {e}") from e

    @classmethod
    def load(cls, path: str | Path, *, gripper: str | None = DEFAULT_SPEC.name) -> GraspModel:
        """Read a file written by `save`. `gripper`: the spec name it must have been
        learned for (None: any)."""
        p = Path(path)
        try:
            meta, data = read_npz(p, MODEL_KIND, (MODEL_VERSION,), "grasp-model",
                                  "learn the model again (rpgrip learn)")  # fmt: skip
        except FileFormatError as e:
            raise ModelFileError(str(e)) from e
        if gripper is not None and meta.get("gripper") != gripper:
            raise ModelGripperMismatchError(
                f"{p}: learned for gripper {meta.get('gripper')!r}, not {gripper!r}"
            )
        try:
            grasps = tuple(_grasp_from(i, gm, data) for i, gm in enumerate(meta["grasps"]))
            return cls(
                grasps=grasps,
                gripper=str(meta["gripper"]),
                demonstrations=tuple(meta.get("demonstrations", ())),
                optimised=bool(meta.get("optimised", False)),
                learner=dict(meta.get("learner", {})),
            )
        except (ModelError, DensityError) as e:
            raise ModelFileError(f"{p}: invalid grasp model ({e})") from e
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
            raise ModelFileError(f"{p}: incomplete grasp model ({e!r})") from e


def _motor_meta(m: MotorCommand) -> dict[str, dict[str, float]]:
    return {
        "travel_m": {str(k): float(v) for k, v in sorted(m.travel_m.items())},
        "current_a": {str(k): float(v) for k, v in sorted(m.current_a.items())},
    }


def _motor_from(d: dict[str, Any]) -> MotorCommand:
    return MotorCommand(
        travel_m={int(k): float(v) for k, v in d["travel_m"].items()},
        current_a={int(k): float(v) for k, v in d["current_a"].items()},
    )


def _grasp_meta(g: TrainedGrasp) -> dict[str, Any]:
    return {
        "name": g.name,
        "motor": _motor_meta(g.motor),
        "enclosure": g.enclosure,
        "inside": list(g.inside),
        "missing": list(g.contacts.missing),
        "models": [
            {
                "link": int(m.link),
                "name": m.name,
                "mass": float(m.mass),
                "support": float(m.support),
                "sigma_p": m.density.sigma_p,
                "kappa": m.density.kappa,
                "sigma_r": m.density.sigma_r,
            }
            for m in g.contacts.models
        ],
    }


def _grasp_from(i: int, gm: dict[str, Any], data: dict[str, Any]) -> TrainedGrasp:
    models = []
    for k, mm in enumerate(gm["models"]):
        dens = ObjectDensity.restore(
            data[f"g{i}_m{k}_p"],
            data[f"g{i}_m{k}_q"],
            data[f"g{i}_m{k}_r"],
            data[f"g{i}_m{k}_w"],
            sigma_p=float(mm["sigma_p"]),
            kappa=float(mm["kappa"]),
            sigma_r=float(mm["sigma_r"]),
        )
        models.append(
            ContactModel(
                int(mm["link"]), str(mm["name"]), dens, float(mm["mass"]), float(mm["support"])
            )
        )
    contacts = GraspContactModels(
        tuple(models),
        np.asarray(data[f"g{i}_masses"], dtype=np.float64),
        np.asarray(data[f"g{i}_supports"], dtype=np.float64),
        tuple(str(s) for s in gm["missing"]),
    )
    config = ConfigurationModel(
        *(
            np.asarray(data[f"g{i}_c{a}"], dtype=np.float64)
            for a in ("mean", "sigma", "lower", "upper")
        )
    )
    for a in (config.mean, config.sigma, config.lower, config.upper):
        if a.shape != (14,) or not np.isfinite(a).all():
            raise ModelError(f"grasp {i}: C^g arrays must be 14 finite numbers")
    enclosure = gm.get("enclosure")  # absent in models saved before the rule
    if enclosure is not None and not np.isfinite(enclosure):
        raise ModelError(f"grasp {i}: enclosure depth must be finite or null, got {enclosure}")
    inside = gm.get("inside", [])  # absent in models saved before the rule
    if not isinstance(inside, list) or any(
        isinstance(m, bool) or not isinstance(m, int) or not 0 <= m < N_FINGERS for m in inside
    ):
        raise ModelError(f"grasp {i}: inside must list finger numbers 0..2, got {inside!r}")
    return TrainedGrasp(
        contacts,
        config,
        _motor_from(gm["motor"]),
        str(gm["name"]),
        None if enclosure is None else float(enclosure),
        tuple(inside),
    )


# --- learning and planning -------------------------------------------------------------


def demonstration_features(
    demo: Demonstration, *, voxel_size: float = DEFAULT_VOXEL_SIZE, radius: float = DEFAULT_RADIUS
) -> SurfaceFeatures:
    """Surface features of a demonstration's cloud, each view's normals oriented
    towards its own camera; where views overlap, one feature per voxel is kept."""
    parts = [
        # (a copy: the demonstration's arrays are read-only, open3d wants writeable ones)
        compute_features(np.array(pts), cam, voxel_size=voxel_size, radius=radius)
        for pts, cam in demo.view_clouds()
    ]
    if len(parts) == 1:
        return parts[0]
    p = np.concatenate([f.p for f in parts])
    _, first = np.unique(np.floor(p / voxel_size).astype(np.int64), axis=0, return_index=True)
    keep = np.sort(first)
    return SurfaceFeatures(
        p=p[keep],
        q=np.concatenate([f.q for f in parts])[keep],
        r=np.concatenate([f.r for f in parts])[keep],
        normals=np.concatenate([f.normals for f in parts])[keep],
    )


# A grasp holds by opposition: a demonstration whose contact models sit on one
# finger alone (the others off the seen surface) matches any surface patch.
OPPOSITION_FINGERS = 2
RP_CONFIG_SIGMA = 1.0 * DEG  # rad: an RP setting is chosen, not a compliance


def default_config_sigma() -> FloatArray:
    """C^g's spread per joint: the flexion joints adapt to the object (5 deg), the RP
    joints are the grasp's setting, reached by reconfiguration and latched (1 deg):
    a sampled 10 deg would send the arm to the fixture for nothing."""
    sigma = np.full(N_JOINTS, DEFAULT_CONFIG_SIGMA)
    sigma[:N_RP] = RP_CONFIG_SIGMA
    return sigma


def learn_model(
    demos: Sequence[Demonstration],
    *,
    optimise: bool,
    seed: int = 0,
    report_dir: str | Path | None = None,
    names: Sequence[str] | None = None,
    files: Sequence[str] | None = None,
    spec: GripperSpec = DEFAULT_SPEC,
    config_sigma: float | ArrayLike | None = None,
    voxel_size: float = DEFAULT_VOXEL_SIZE,
    radius: float = DEFAULT_RADIUS,
    skip_no_contact: bool = False,
    min_fingers: int = 1,
    opposition: bool = False,
    support_height: float | None = None,
    views: int | None = None,
) -> tuple[GraspModel, list[KinaestheticResult]]:
    """One trained grasp per demonstration (its cloud is the object's cloud).

    optimise: move each demonstrated (h_w, h_c) by the kinaesthetic optimisation
    (eq. 8, seeded `seed + i`) before learning from it; with `report_dir` the
    Fig. 10 report (kinaesthetic.json, kinaesthetic.png) is written there.
    skip_no_contact: a demonstration whose estimated hand pose touches nothing (the
    paper's "contact models were not created": a poor h_c estimate) is left out
    and listed in `learner["skipped"]` instead of failing the whole model.
    min_fingers: a demonstration with contact models on fewer fingers is refused
    (NoContactError; skipped with skip_no_contact). The paper sets no such rule
    (1); the experiment asks for opposition (`OPPOSITION_FINGERS`).
    opposition: refuse (or skip) a demonstration unless two of the fingers with
    contact models close against each other at its RP setting
    (`finger_kinematics.fingers_oppose`): the two RP fingers side by side at RP
    60/60 hold nothing without the thumb.
    support_height: the world height of the surface the demonstrated objects stood
    on (normal +z); each grasp then keeps its demonstration's enclosure depth
    (`rpgrip.planner.enclosure`) and the fingers its demonstration had inside
    the object's outline (judged on the whole scan), which planning with a
    support holds it to. None: no depth rule.
    views: learn from each demonstration's first `views` views only
    (`Demonstration.first_views`; 1: the single view a test object is seen
    from); None: all of them. Which fingers touch (min_fingers, opposition) is
    still judged on the whole scan: one view hides an envelope's far fingers.
    Returns the model and the optimisation results ([] without `optimise`)."""
    if not demos:
        raise ModelError("no demonstrations given: learning needs at least one")
    if names is not None and len(names) != len(demos):
        raise ModelError(f"{len(names)} grasp names for {len(demos)} demonstrations")
    if files is not None and len(files) != len(demos):
        raise ModelError(f"{len(files)} file names for {len(demos)} demonstrations")
    for d in demos:
        if d.gripper != spec.name:
            raise ModelError(
                f"demonstration of {d.object_name!r} was recorded with gripper {d.gripper!r}, "
                f"this model is for {spec.name!r}"
            )
    if config_sigma is None:
        config_sigma = default_config_sigma()
    scans = list(demos)  # whole, for which fingers touch (below)
    if views is not None:
        demos = [d.first_views(views) for d in demos]
    hand = HandModel.from_spec(spec)
    grasps, results, sources, skipped = [], [], [], []
    for i, d in enumerate(demos):
        name = names[i] if names is not None else f"{i}:{d.object_name}"
        feats = demonstration_features(d, voxel_size=voxel_size, radius=radius)
        whole = feats
        if d is not scans[i]:  # learned from some of its views
            whole = demonstration_features(scans[i], voxel_size=voxel_size, radius=radius)
        h_w, h_c = d.h_w, d.h_c
        if optimise:
            # The hand is moved against the whole scan: one view hides the far
            # side, and against it the optimisation pulls the hand onto what is
            # seen (the marker pinch was left with one contact model, on the
            # thumb; against the whole scan it keeps three).
            res = optimise_demonstration(whole, h_w, h_c, hand, seed=seed + i, name=name)
            results.append(res)
            h_w, h_c = res.h_w, res.h_c
        try:
            grasp = learn_grasp(
                feats, h_w, h_c, hand, d.motor, name=name, config_sigma=config_sigma
            )
        except NoContactError as exc:
            if not skip_no_contact:
                raise
            skipped.append({"name": name, "object": d.object_name, "reason": str(exc)})
            continue
        if support_height is not None:
            plane = ((0.0, 0.0, float(support_height)), (0.0, 0.0, 1.0))
            depth = demonstration_enclosure(d.cloud, h_w, plane=plane, spec=spec)
            # Inside the outline is judged on the whole scan, as touching is below.
            inside = demonstration_inside(scans[i].cloud, h_w, h_c, spec=spec)
            grasp = dataclasses.replace(grasp, enclosure=depth, inside=inside)
        # Which fingers touch the object is a fact of the demonstration, not of
        # what one view saw: a single view hides the fingers on the far side of
        # an envelope (the plum, cup and ball envelopes kept contact models on one
        # finger only, and opposition refused them), so it is judged on the whole
        # scan; the contact models stay those of the views learned from.
        touching: tuple[ContactModel, ...] = grasp.contacts.models
        if demos[i] is not scans[i]:  # learned from some of its views
            try:
                poses = hand.world_link_poses(h_w, h_c)
                touching = learn_contact_models(whole, poses, hand).models
            except NoContactError:
                touching = ()  # no finger touches the whole scan: refused below
        fingers = {int(m.name[1]) for m in touching if m.name != "palm"}  # "f1_l4" -> 1
        links = ", ".join(m.name for m in touching) or "none"
        reason = ""
        if len(fingers) < min_fingers:
            reason = f"contact models on {len(fingers)} finger(s) only ({links}): no opposition"
        elif opposition and not fingers_oppose(fingers, (float(h_c[0]), float(h_c[1])), spec):
            rp = ", ".join(f"{np.degrees(a):.0f}" for a in h_c[:N_RP])
            reason = (
                f"contact models on fingers that do not close against each other at RP "
                f"{rp} deg ({links}): no opposition"
            )
        if reason:
            if not skip_no_contact:
                raise NoContactError(f"{name}: {reason}")
            skipped.append({"name": name, "object": d.object_name, "reason": reason})
            continue
        grasps.append(grasp)
        sources.append({"file": files[i] if files is not None else None, "object": d.object_name})
    if not grasps:
        raise ModelError(
            f"none of the {len(demos)} demonstrations gives a contact model: "
            + "; ".join(f"{k['name']}: {k['reason']}" for k in skipped)
        )
    if report_dir is not None and results:
        out = Path(report_dir)
        write_report(results, out / "kinaesthetic.json")
        plot_kinaesthetic(results, out / "kinaesthetic.png")
    learner = {
        "seed": int(seed),
        "config_sigma": np.broadcast_to(np.asarray(config_sigma, float), (N_JOINTS,)).tolist(),
        "voxel_size": float(voxel_size),
        "radius": float(radius),
        "delta": DEFAULT_DELTA,
        "lambda": DEFAULT_LAMBDA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "skipped": skipped,
        "min_fingers": int(min_fingers),
        "opposition": bool(opposition),
        "support_height": None if support_height is None else float(support_height),
        "views": views,
    }
    model = GraspModel(tuple(grasps), spec.name, tuple(sources), bool(optimise), learner)
    return model, results


def plan_grasps(
    model: GraspModel,
    cloud: ArrayLike,
    *,
    camera: ArrayLike,
    rng: np.random.Generator,
    top_k: int = DEFAULT_TOP_K,
    feasible: Callable[[FloatArray], bool] | None = None,
    report: OptimisationReport | None = None,
    spec: GripperSpec = DEFAULT_SPEC,
    support: ArrayLike | None = None,
    support_normal: ArrayLike = (0.0, 0.0, 1.0),
    **settings: Any,
) -> list[GraspCandidate]:
    """Ranked grasps (best first) for a test object's single-view cloud (N,3) seen
    from `camera` (3,): its surface features, then eq. 6 (`generate_grasps`;
    `settings` passes its optimiser options). `support`: points (M,3) of the
    surface the object stands on (normal `support_normal`), for the collision
    term (its plane) and the enclosure rule (`rpgrip.planner.enclosure`: the
    open hand's approach clears the object, each grasp reaches as deep as its
    demonstration). `report.features_seconds` is set."""
    if model.gripper != spec.name:
        raise ModelError(f"the model is for gripper {model.gripper!r}, not {spec.name!r}")
    t0 = time.perf_counter()
    feats = compute_features(np.array(cloud, dtype=np.float64), camera)
    if report is not None:
        report.features_seconds = time.perf_counter() - t0
    if support is not None:
        # The surface the object stands on joins the soft collision term (eq. 7)
        # as the plane through its points (at their median height), not the
        # features: fingers must not go through the table, nor grasp it. The
        # plane stops a finger at any depth; the points themselves would add
        # nothing on a flat table but cost (a third of the annealing's time).
        pts = np.asarray(support, dtype=np.float64).reshape(-1, 3)
        plane = None
        if pts.shape[0]:  # (non-finite points: SoftCollisionModel raises)
            n0 = np.asarray(support_normal, dtype=np.float64)
            n0 = n0 / np.linalg.norm(n0)
            plane = (float(np.median(pts @ n0)) * n0, n0)
        if plane is not None:
            settings["collision"] = SoftCollisionModel(feats.p, feats.normals, plane=plane)
            # The enclosure rule needs the support: the demonstrations' depths
            # were measured against theirs.
            settings.setdefault("enclosure", EnclosureCheck(cloud, plane=plane, spec=spec))
    return generate_grasps(
        model.grasps,
        feats,
        HandModel.from_spec(spec),
        rng,
        top_k=top_k,
        feasible=feasible,
        report=report,
        **settings,
    )


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def candidates_to_json(candidates: Sequence[GraspCandidate]) -> list[dict[str, Any]]:
    """A JSON-safe list (non-finite numbers as null), best first."""
    return [
        {
            "rank": k,
            "grasp": int(c.grasp),
            "name": c.name,
            "h_w": [[float(v) for v in row] for row in np.asarray(c.h_w)],
            "h_c": [float(v) for v in c.h_c],
            "log_likelihood": _finite(c.log_likelihood),
            "score": _finite(c.score),
            "log_contact": _finite(c.log_contact),
            "log_config": _finite(c.log_config),
            "log_collision": _finite(c.log_collision),
            "link_log_q": {n: _finite(v) for n, v in c.link_log_q.items()},
            "enclosure": _finite(c.enclosure),
            "intrusion": _finite(c.intrusion),
            "clearance": _finite(c.clearance),
            "motor": _motor_meta(c.motor),
        }
        for k, c in enumerate(candidates)
    ]
