"""The end-to-end grasping experiment (paper section V.B, Table 2), in the simulator.

    record  -> the eight taught grasps, each executed and recorded through the
               real data path (`rpgrip.sim.teaching`)
    learn   -> two model sets: 'estimated' (as recorded) and 'optimised'
               (kinaesthetic contact optimisation, eq. 8)
    trials  -> for every test object, pose and model set: a fresh simulator
               with the object dropped in a random stable pose (seeded), the
               single-view cloud, planning, the first reachable grasp, RP
               reconfiguration against the fixture if needed, approach (OMPL +
               Ruckig), the learned motor command, RP latches checked, lift
               10 cm, hold 2 s - judged by the simulator's ground truth
    report  -> success per training grasp and overall for both model sets,
               failure reasons, timings per stage, JSON, a plot, snapshots

Every trial and every recording runs in its own process (`rpgrip.sim.jobs`),
`workers` at a time: a crash or a hang becomes a failed trial with its reason,
never a missing one. The host
side of a trial only uses the SDK (`Arm`, `Gripper`) and the planner; the
simulator is touched for ground truth and for what an operator does by hand
while teaching.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rpgrip.host.camera_calibration import CameraCorrection
from rpgrip.host.files import write_json_atomic
from rpgrip.host.spec import Finger
from rpgrip.host.workcell import WorkCell
from rpgrip.planner.grasp_sequence import GraspAttempt, GraspObserver, timed
from rpgrip.sim.jobs import LOCAL, JobBackend, run_jobs
from rpgrip.sim.objects import ObjectSpec, parse_object_line
from rpgrip.sim.stats import format_rate, wilson_interval

MODEL_SETS = ("estimated", "optimised")
DEFAULT_WORK_DIR = Path("build/grasp")
TRIAL_TIMEOUT = 420.0  # s wall, per trial process
RECORD_TIMEOUT = 240.0
CALIBRATE_TIMEOUT = 900.0
CEILING_TIMEOUT = 900.0  # s wall, for all the grasp types of one object-pose
TEACHINGS = 3  # times an operator teaches a grasp that does not hold before giving up
RETEACH_SEED_STEP = 100  # seed offset per new teaching (seeds are seed*1000 + grasp)
PUSHED_ON_APPROACH = 0.02  # m: an object moved this much before the grip was hit
# Trials step the physics this much faster than the wall clock: every host wait
# is a condition on the devices. The cell steps at about 1.6-2.5x real time on
# one core of this 2-core kind of machine, so 2 trials at 2x leave the emulated
# devices room to answer in time (`rpgrip bench grasp` reports the factor each
# trial achieved).
TRIAL_REAL_TIME_FACTOR = 2.0


# --- jobs ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialSpec:
    """One trial: an object (its object-list line), a pose (seed), a model set."""

    object_line: str
    object_label: str
    pose: int
    seed: int
    model_set: str
    model_path: str
    firmware: bool = False
    snapshot_dir: str | None = None
    top_k: int = 10
    device_seed: int = 0
    sensor_model: str | None = None  # JSON path; None: the nominal model
    real_time_factor: float = 1.0  # the physics' pace while the host waits on it
    camera_correction: str | None = None  # JSON path; None: the camera as it reports


def fingerprint(*arrays: Any) -> str:
    """A short hash of arrays' values (float64, C order): the same seed must give
    the same object pose, cloud, candidates and chosen grasp, bit for bit."""
    h = hashlib.sha256()
    for a in arrays:
        v = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        h.update(str(v.shape).encode())
        h.update(v.tobytes())
    return h.hexdigest()[:16]


def candidates_fingerprint(candidates: Sequence[Any]) -> str:
    """The ranked candidates' grasps, poses, configurations and scores."""
    rows = [
        np.concatenate([[c.grasp, c.log_likelihood], np.ravel(c.h_w), np.ravel(c.h_c)])
        for c in candidates
    ]
    return fingerprint(np.array(rows) if rows else np.zeros((0,)))


def host_cell(
    sim: Any, sensor_model: str | None, camera: bool = False, camera_correction: str | None = None
) -> WorkCell:
    """The host side on a running simulator, as on the cell: `WorkCell.open` on
    the simulator's endpoints (the arm with the cell's obstacles, the gripper,
    and with `camera` the camera, its captures corrected by `camera_correction`,
    a JSON path), with the sensor model from `sensor_model` (a JSON path; None:
    nominal). The bus latency the simulator's servos need comes with the
    endpoints."""
    from rpgrip.host.sensor_model import SensorModel

    model = SensorModel.nominal() if sensor_model is None else SensorModel.load(sensor_model)
    correction = None if camera_correction is None else CameraCorrection.load(camera_correction)
    return WorkCell.open(
        sim.endpoints, sensor_model=model, camera=camera, camera_correction=correction
    )


@contextlib.contextmanager
def connect_host(sim: Any, sensor_model: str | None) -> Iterator[tuple[Any, Any]]:
    """`host_cell`'s `Arm` and `Gripper`, for code that needs no camera."""
    with host_cell(sim, sensor_model) as cell:
        yield cell.arm, cell.gripper


@dataclass
class TrialResult:
    object: str
    pose: int
    seed: int
    model_set: str
    success: bool = False
    reason: str = ""
    message: str = ""
    grasp: int | None = None  # index of the trained grasp the chosen candidate came from
    grasp_name: str = ""
    rank: int | None = None  # its rank among the planner's candidates
    candidates: int = 0
    searches: int = 0  # the planner's searches run (`grasp_sequence.SEARCHES`)
    enclosure_mm: float | None = None  # its open fingertips past the object's middle
    intrusion_mm: float | None = None  # its open fingers' sweep into the seen surface
    clearance_mm: float | None = None  # its open hand over the table, as planned
    rp_target_deg: list[float] = field(default_factory=list)
    rp_before_deg: list[float] = field(default_factory=list)
    reconfigured: bool = False
    # The hand's own verdict after the lift (`GraspAttempt.holding`), beside the truth.
    sdk_holding: bool | None = None
    raised_mm: float = 0.0  # the grasp raised to clear the table with the open hand
    lifted_cm: float = 0.0
    pushed_on_approach_cm: float = 0.0  # before the lift: the line in and the grip
    pushed_on_line_cm: float = 0.0  # by the open hand on the line in, before the grip
    seconds: dict[str, float] = field(default_factory=dict)
    snapshots: list[str] = field(default_factory=list)
    # What the same seed must repeat: hashes of the object's true pose at the
    # capture, the cloud, the ranked candidates and the chosen grasp's pose.
    fingerprints: dict[str, str] = field(default_factory=dict)
    achieved_rtf: float | None = None  # the physics' achieved real-time factor
    longest_step_s: float | None = None  # wall s of the slowest physics step (a stall)
    longest_step_at_s: float | None = None  # and the sim time it ended at
    longest_gap_s: float | None = None  # wall s between two steps, not paused
    longest_gap_at_s: float | None = None  # and the sim time it began at
    stalls: list[str] = field(default_factory=list)  # every thread's stack in a stall

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _TrialObserver(GraspObserver):
    """The benchmark's eyes on a trial: ground truth at each step of the SDK's
    grasp sequence (where the object is, whether it stays up), and the physics
    held until the grasp is chosen (lockstep: the same seed sees and decides
    the same, whatever the machine's load)."""

    def __init__(self, sim: Any, name: str, res: TrialResult, snap: Path | None, tag: str):
        self.sim, self.name, self.res, self.snap, self.tag = sim, name, res, snap, tag
        self.start: np.ndarray | None = None  # the object's centre before the approach
        self.pushed = 0.0  # m it moved from there by the end of the grip
        self.lift_start: np.ndarray | None = None  # and its centre before the lift
        self.outcome: Any = None  # the judged hold (`judge.HoldOutcome`), once lifted

    def captured(self, capture: Any, cloud: np.ndarray) -> None:
        self.res.fingerprints["object_pose"] = fingerprint(self.sim.object_pose(self.name))
        self.res.fingerprints["cloud"] = fingerprint(cloud)

    def planned(self, attempt: GraspAttempt) -> None:
        self.res.fingerprints["candidates"] = candidates_fingerprint(attempt.ranked)

    def decided(self, attempt: GraspAttempt) -> None:
        if attempt.reach is not None:
            self.res.fingerprints["chosen"] = fingerprint([attempt.rank], attempt.reach.pose)
        self.sim.resume()  # the world moves again: the arm goes for it

    def approaching(self, attempt: GraspAttempt) -> None:
        self.start = self.sim.object_centre(self.name)

    def at_grasp(self, attempt: GraspAttempt) -> None:
        assert self.start is not None
        moved = np.linalg.norm(self.sim.object_centre(self.name) - self.start)
        self.res.pushed_on_line_cm = round(float(moved) * 100, 2)

    def gripped(self, attempt: GraspAttempt) -> None:
        assert self.start is not None
        self.pushed = float(np.linalg.norm(self.sim.object_centre(self.name) - self.start))
        self.res.pushed_on_approach_cm = round(self.pushed * 100, 2)
        self._snapshot("grip")
        self.lift_start = self.sim.object_centre(self.name)

    def holding(self, attempt: GraspAttempt) -> None:
        from rpgrip.sim.judge import judge_hold

        assert self.lift_start is not None
        self.outcome = judge_hold(self.sim, self.name, self.lift_start)
        self._snapshot("lifted")

    def _snapshot(self, what: str) -> None:
        if self.snap is not None:
            path = self.snap / f"{self.tag}_{what}.png"
            self.res.snapshots.append(str(self.sim.snapshot_object(path, self.name)))


def run_trial(spec: TrialSpec) -> TrialResult:
    """One trial, in this process (the worker's entry point): the SDK's
    `grasp_object` on the simulator's endpoints, judged by ground truth."""
    from rpgrip.host.errors import RpgripError
    from rpgrip.host.motion import ExecutionFailed, PlanningFailed, seed_planners
    from rpgrip.planner.execution import CAPTURE_Q
    from rpgrip.planner.grasp_sequence import grasp_object
    from rpgrip.planner.model import GraspModel
    from rpgrip.sim.loop import StallWatch
    from rpgrip.sim.simulator import SimOptions, Simulator

    res = TrialResult(spec.object_label, spec.pose, spec.seed, spec.model_set)
    obj = parse_object_line(spec.object_line)
    assert obj is not None
    seed_planners(spec.seed)
    t_all = time.perf_counter()
    with timed(res.seconds, "start"):
        model = GraspModel.load(spec.model_path)
        # The arm starts parked at the capture pose and the physics held (lockstep)
        # until the grasp is chosen: the camera sees the object exactly as it
        # settled, and the planner and the IK start from the same joints.
        sim = Simulator(
            SimOptions(scene="grasp", objects=[obj], seed=spec.seed,
                       device_seed=spec.device_seed, firmware=spec.firmware,
                       home_q=tuple(CAPTURE_Q), real_time_factor=spec.real_time_factor)
        )  # fmt: skip
        sim.start(paused=True)
        assert sim.loop is not None
        watch = StallWatch(sim.loop).start()
    try:
        name = sim.object_names()[0]
        snap = Path(spec.snapshot_dir) if spec.snapshot_dir else None
        tag = f"{spec.object_label}_p{spec.pose}_{spec.model_set}"
        eyes = _TrialObserver(sim, name, res, snap, tag)
        with host_cell(sim, spec.sensor_model, True, spec.camera_correction) as cell:
            assert cell.camera is not None
            try:
                attempt = grasp_object(
                    cell.arm, cell.gripper, cell.camera, model, cell=cell.cell,
                    rng=np.random.default_rng(spec.seed), top_k=spec.top_k, observer=eyes,
                )  # fmt: skip
                _copy_attempt(attempt, res)
                outcome = eyes.outcome
                if outcome is not None:
                    res.success, res.lifted_cm = outcome.success, round(outcome.lifted * 100, 2)
                    res.reason = outcome.reason
                    if not outcome.success and eyes.pushed > PUSHED_ON_APPROACH:
                        res.reason = "collision"
                        res.message = (
                            f"the object was pushed {eyes.pushed * 100:.1f} cm on the approach"
                        )
            except (PlanningFailed, ExecutionFailed) as exc:  # the move to the capture pose
                res.reason, res.message = "arm motion failed", f"{type(exc).__name__}: {exc}"
            except RpgripError as exc:
                res.reason, res.message = "device error", f"{type(exc).__name__}: {exc}"
    finally:
        res.stalls = watch.stop()
        if sim.loop is not None:
            stats = sim.loop.stats()
            res.achieved_rtf = round(stats["achieved_rtf"], 2)
            res.longest_step_s = round(stats["longest_step_s"], 3)
            res.longest_step_at_s = round(stats["longest_step_at_s"], 3)
            res.longest_gap_s = round(stats["longest_gap_s"], 3)
            res.longest_gap_at_s = round(stats["longest_gap_at_s"], 3)
        sim.stop()
        res.seconds["total"] = round(time.perf_counter() - t_all, 3)
    return res


def _copy_attempt(attempt: GraspAttempt, res: TrialResult) -> None:
    """The SDK's account of the attempt into the trial's row."""
    res.reason, res.message = attempt.reason, attempt.message
    res.seconds.update(attempt.seconds)
    res.candidates, res.rank, res.grasp = attempt.candidates, attempt.rank, attempt.grasp
    res.searches = attempt.searches
    res.grasp_name = attempt.grasp_name
    res.enclosure_mm, res.intrusion_mm = attempt.enclosure_mm, attempt.intrusion_mm
    res.clearance_mm, res.raised_mm = attempt.clearance_mm, attempt.raised_mm
    res.rp_target_deg, res.rp_before_deg = attempt.rp_target_deg, attempt.rp_before_deg
    res.reconfigured = attempt.reconfigured
    res.sdk_holding = attempt.holding if attempt.lifted else None


@dataclass(frozen=True)
class RecordSpec:
    """One taught grasp to record (by number) on its training object."""

    number: int
    seed: int
    out: str
    firmware: bool = False
    snapshot_dir: str | None = None
    device_seed: int = 0
    sensor_model: str | None = None
    camera_correction: str | None = None


def run_record(spec: RecordSpec) -> dict[str, Any]:
    """Record one taught grasp, in this process (the worker's entry point)."""
    from rpgrip.sim.objects import object_set
    from rpgrip.sim.simulator import SimOptions, Simulator
    from rpgrip.sim.teaching import record_demonstration, taught_grasps

    taught = taught_grasps([spec.number])[0]
    objects = [o for o in object_set("train") if o.label == taught.object]
    if not objects:
        raise KeyError(f"training object {taught.object!r} is not in objects_train.txt")
    options = SimOptions(scene="train", objects=objects, seed=spec.seed,
                         device_seed=spec.device_seed, firmware=spec.firmware)  # fmt: skip
    correction = (
        None if spec.camera_correction is None else CameraCorrection.load(spec.camera_correction)
    )
    with Simulator(options) as sim, connect_host(sim, spec.sensor_model) as (arm, gripper):
        _, rec = record_demonstration(
            sim, arm, gripper, taught, spec.out, snapshots=spec.snapshot_dir,
            camera_correction=correction,
        )  # fmt: skip
    return rec.to_dict()


# --- running jobs in worker processes --------------------------------------------------


class Progress:
    """Progress of a batch of jobs through tqdm: a bar on a terminal (disabled in
    a log), and one line per finished job above it, so a log keeps every outcome."""

    def __init__(self, total: int, label: str) -> None:
        from tqdm import tqdm

        self.total, self.label, self.done = total, label, 0
        self.t0 = time.perf_counter()
        self._tqdm = tqdm
        self.bar = tqdm(total=total, desc=f"  {label}", file=sys.stdout, disable=None,
                        leave=False, dynamic_ncols=True)  # fmt: skip

    def update(self, note: str) -> None:
        self.done += 1
        elapsed = time.perf_counter() - self.t0
        self._tqdm.write(f"  {self.label} {self.done}/{self.total} {elapsed:5.0f}s  {note}",
                         file=sys.stdout)  # fmt: skip
        sys.stdout.flush()  # a log follows the run as it goes
        self.bar.update(1)
        if self.done >= self.total:
            self.bar.close()


# --- the experiment --------------------------------------------------------------------


@dataclass
class ExperimentConfig:
    objects: list[ObjectSpec]
    poses: int = 3
    seed: int = 0
    models: tuple[str, ...] = MODEL_SETS
    workers: int = 2
    firmware: bool = False
    work_dir: Path = DEFAULT_WORK_DIR
    grasps: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    snapshots: int = 4  # trials (the first ones) that save PNGs
    top_k: int = 10
    demos: Path | None = None  # recorded demonstrations (grasp<n>.npz) to use instead
    # The gripper's sensor model: "calibrate" (a calibration session in the cell,
    # cached in work_dir), "nominal" (uncalibrated), or a JSON file's path.
    sensor_model: str = "calibrate"
    # The camera's correction: "calibrate" (its extrinsics checked against the arm,
    # cached in work_dir), "none" (the camera as it reports), or a JSON file's path.
    camera_correction: str = "calibrate"
    # The trials' physics pace (the firmware in simavr keeps to the wall clock: 1).
    real_time_factor: float = TRIAL_REAL_TIME_FACTOR
    ceiling: bool = True  # place each taught grasp type by ground truth too (cached)
    backend: JobBackend = LOCAL  # where the jobs run: this machine, or a Ray cluster
    # Learn from each demonstration's first N turntable views (None: all). 1, the
    # one view the cell's camera takes, is how test objects are seen (and how the
    # paper and `rpgrip teach` see training objects): on test, seed 0 it held
    # 22/60 and 13/60 against 20/60 and 11/60 from all 4 views (within noise);
    # with the screened planner, all 4 views held 14 and 4 of the first 36 and 35
    # trials against 16 and 11 (the far fingers' models match no single view).
    # Which fingers touch is judged on the whole scan all the same (`learn_model`).
    training_views: int | None = 1

    @property
    def trial_rtf(self) -> float:
        return 1.0 if self.firmware else self.real_time_factor


def record_training(
    config: ExperimentConfig, log: Callable[[str], None] = print
) -> list[dict[str, Any]]:
    """Record the taught grasps into work_dir/demos (one process each)."""
    demo_dir = config.work_dir / "demos"
    demo_dir.mkdir(parents=True, exist_ok=True)
    snap_dir = config.work_dir / "snapshots" / "demos"
    snap_dir.mkdir(parents=True, exist_ok=True)
    sensor = sensor_model_path(config, log)
    camera = camera_correction_path(config, log)
    payloads = [
        asdict(RecordSpec(n, config.seed * 1000 + n, str(demo_dir / f"grasp{n}.npz"),
                          config.firmware, str(snap_dir), config.seed, sensor, camera))
        for n in config.grasps
    ]  # fmt: skip
    bar = Progress(len(payloads), "record")
    trained_on = {g.number: g.object for g in taught_grasps_for(config)}

    def done(i: int, r: dict[str, Any]) -> None:
        what = r.get("crashed") or r.get("reason", "")
        on = r.get("object") or trained_on[config.grasps[i]]
        bar.update(f"grasp {config.grasps[i]} ({on}): {what}")

    # An operator repeats a demonstration that broke off (a device error): attempts=2.
    records = run_jobs("record", payloads, workers=config.workers, timeout=RECORD_TIMEOUT,
                       attempts=2, on_done=done, backend=config.backend)  # fmt: skip
    # ... and teaches again a grasp that did not hold its object, or that broke off
    # twice (the approach met the object: a planning failure repeats with the
    # same seed), with a new seed: the object settles, and the sensors read, a
    # little differently; up to TEACHINGS.
    earlier: dict[int, list[str]] = {i: [] for i in range(len(payloads))}
    for teaching in range(1, TEACHINGS):
        again = [i for i, r in enumerate(records) if not r.get("held")]
        if not again:
            break
        log(
            f"  teaching again (try {teaching + 1} of {TEACHINGS}): "
            + ", ".join(
                f"grasp {config.grasps[i]} ({records[i].get('reason') or 'it broke off'})"
                for i in again
            )
        )
        retry = [dict(payloads[i], seed=payloads[i]["seed"] + RETEACH_SEED_STEP * teaching)
                 for i in again]  # fmt: skip
        bar = Progress(len(retry), "re-teach")
        redone = run_jobs("record", retry, workers=config.workers, timeout=RECORD_TIMEOUT,
                          attempts=2, on_done=functools.partial(_done_of, again, done),
                          backend=config.backend)  # fmt: skip
        for i, r in zip(again, redone, strict=True):
            if r.get("path"):  # the new teaching is kept, the earlier one noted
                before = records[i]
                earlier[i].append(str(before.get("reason") or f"crashed: {before.get('crashed')}"))
                records[i] = r
            else:  # it broke off: the earlier teaching stays, the crash is noted
                earlier[i].append(f"crashed: {r.get('crashed', '')}")
    for i, r in enumerate(records):
        r["teachings"] = 1 + len(earlier[i])
        if earlier[i]:
            r["earlier_teachings"] = earlier[i]
    return records


def _done_of(index: Sequence[int], done: Callable[[int, Any], None], k: int, r: Any) -> None:
    """`done` for the k-th job of a re-run of the jobs `index`."""
    done(index[k], r)


def _calibration_file(
    choice: str,
    off: str,
    out: Path,
    load: Callable[[Path], object],
    make: Callable[[], None],
    what: str,
    log: Callable[[str], None],
) -> str | None:
    """A cell calibration the run uses: None for `off`, a given file's path, or
    for "calibrate" the work folder's `out`, made by `make` unless it is there and
    loads (a file an older SDK wrote is made again)."""
    if choice == off:
        return None
    if choice != "calibrate":
        if not Path(choice).is_file():
            raise FileNotFoundError(f"no {what} {choice}")
        return choice
    from rpgrip.host.files import FileFormatError

    if out.is_file():
        try:
            load(out)
            return str(out)
        except FileFormatError as exc:
            log(f"the {what} in the work folder does not load ({exc}): making it again")
    make()
    return str(out)


def camera_correction_path(
    config: ExperimentConfig, log: Callable[[str], None] = print
) -> str | None:
    """The camera correction the cell's host applies (None: the camera as it
    reports). "calibrate" checks the camera against the arm
    (`rpgrip.host.camera_calibration`) once per work folder and seed."""
    out = config.work_dir / f"camera_correction_seed{config.seed}.json"

    def check() -> None:
        log("checking the camera's extrinsics against the arm (the open hand seen at a few poses)")
        t0 = time.perf_counter()
        payload = {"out": str(out), "seed": config.seed, "device_seed": config.seed,
                   "sensor_model": sensor_model_path(config, log)}  # fmt: skip
        (r,) = run_jobs("camera", [payload], workers=1, timeout=CALIBRATE_TIMEOUT, attempts=2,
                        backend=config.backend)  # fmt: skip
        if "crashed" in r:
            raise RuntimeError(f"the camera check failed: {r['crashed']}")
        log(f"  camera correction {out}: {r['shift_mm']:.1f} mm, {r['turn_deg']:.2f} deg, "
            f"fit {r['rms_mm']:.2f} mm rms over {r['poses']} poses "
            f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip

    return _calibration_file(config.camera_correction, "none", out, CameraCorrection.load,
                             check, "camera correction", log)  # fmt: skip


def sensor_model_path(config: ExperimentConfig, log: Callable[[str], None] = print) -> str | None:
    """The sensor model the cell's gripper uses (None: nominal). "calibrate" runs the
    calibration session (`rpgrip calibrate-sim`) once per work folder and seed."""
    from rpgrip.host.sensor_model import SensorModel

    out = config.work_dir / f"sensor_model_seed{config.seed}.json"

    def calibrate() -> None:
        log("calibrating the gripper's sensor model (trackers on the links, eq. 2)")
        t0 = time.perf_counter()
        (r,) = run_jobs("calibrate", [{"out": str(out), "seed": config.seed}], workers=1,
                        timeout=CALIBRATE_TIMEOUT, attempts=2, backend=config.backend)  # fmt: skip
        if "crashed" in r:
            raise RuntimeError(f"the calibration session failed: {r['crashed']}")
        log(f"  sensor model {out} ({time.perf_counter() - t0:.0f} s)")

    return _calibration_file(config.sensor_model, "nominal", out, SensorModel.load, calibrate,
                             "sensor model", log)  # fmt: skip


def learn_models(
    config: ExperimentConfig, records: Sequence[dict[str, Any]], log: Callable[[str], None] = print
) -> dict[str, str]:
    """The model sets from the recorded demonstrations -> {set name: model path}."""
    from rpgrip.planner.demonstration import Demonstration
    from rpgrip.planner.model import OPPOSITION_FINGERS, learn_model
    from rpgrip.sim.scenes import TABLE_TOP_Z

    # A demonstration is a grasp that held: one that dropped its object, however
    # often taught, teaches nothing (records loaded from files carry no verdict).
    for r in records:
        if r.get("path") and not r.get("held", True):
            log(
                f"  {r['grasp']} left out: its demonstration did not hold "
                f"({r.get('reason')}, taught {r.get('teachings', 1)} times)"
            )
    paths = [r["path"] for r in records if r.get("path") and r.get("held", True)]
    if not paths:
        raise RuntimeError("no demonstration held its object: nothing to learn from")
    demos = [Demonstration.load(p) for p in paths]
    names = [Path(p).stem for p in paths]
    out: dict[str, str] = {}
    for m in config.models:
        if m not in MODEL_SETS:
            raise ValueError(f"unknown model set {m!r}: use {', '.join(MODEL_SETS)}")
        t0 = time.perf_counter()
        model, _ = learn_model(
            demos, optimise=m == "optimised", seed=config.seed, names=names, files=paths,
            report_dir=config.work_dir / "kinaesthetic" if m == "optimised" else None,
            skip_no_contact=True, min_fingers=OPPOSITION_FINGERS, opposition=True,
            support_height=TABLE_TOP_Z, views=config.training_views,
        )  # fmt: skip
        for k in model.learner.get("skipped", []):
            log(f"  {m}: {k['name']} left out: {k['reason']}")
        for g in model.grasps:
            if g.inside:
                fingers = ", ".join(Finger(f).name.lower() for f in g.inside)
                log(f"  {m}: {g.name} plans with finger(s) {fingers} inside the object's outline")
        out[m] = str(model.save(config.work_dir / "models" / f"{m}.npz"))
        log(f"  learned the {m} models from {len(demos)} demonstrations "
            f"in {time.perf_counter() - t0:.1f} s -> {out[m]}")  # fmt: skip
    return out


def trial_seed(seed: int, object_index: int, pose: int) -> int:
    """The scene seed of an object-pose: its trials and its ceiling share it."""
    return seed * 100_000 + object_index * 100 + pose


def trial_specs(config: ExperimentConfig, model_paths: dict[str, str]) -> list[TrialSpec]:
    snap_dir = config.work_dir / "snapshots" / "trials"
    specs: list[TrialSpec] = []
    sensor = sensor_model_path(config)
    camera = camera_correction_path(config)
    for i, obj in enumerate(config.objects):
        for pose in range(config.poses):
            seed = trial_seed(config.seed, i, pose)
            for m in config.models:
                k = len(specs)
                specs.append(
                    TrialSpec(obj.to_line(), obj.label, pose, seed, m, model_paths[m],
                              config.firmware,
                              str(snap_dir) if k < config.snapshots else None, config.top_k,
                              config.seed, sensor, config.trial_rtf, camera)
                )  # fmt: skip
    return specs


def hand_ceiling(
    config: ExperimentConfig, log: Callable[[str], None] = print
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every object-pose grasped with each taught type placed by ground truth
    (`rpgrip.sim.ceiling`), from the cache where it holds them; the results in
    object-pose order and how they were had (cached, run, seconds)."""
    from rpgrip.sim.ceiling import CeilingSpec, cached, store

    cache_dir = config.work_dir / "ceiling"
    sensor = sensor_model_path(config)
    specs = [
        CeilingSpec(obj.to_line(), obj.label, pose, trial_seed(config.seed, i, pose),
                    tuple(config.grasps), config.seed, sensor, config.trial_rtf)
        for i, obj in enumerate(config.objects)
        for pose in range(config.poses)
    ]  # fmt: skip
    results: list[dict[str, Any] | None] = [cached(cache_dir, s) for s in specs]
    todo = [i for i, r in enumerate(results) if r is None]
    t0 = time.perf_counter()
    log(f"the hand's ceiling: {len(specs) - len(todo)} of {len(specs)} object-poses cached, "
        f"{len(todo)} to run ({config.workers} workers)")  # fmt: skip
    if todo:
        bar = Progress(len(todo), "ceiling")

        def done(k: int, r: dict[str, Any]) -> None:
            spec = specs[todo[k]]
            store(cache_dir, spec, r)
            held = r.get("crashed") or ("held by " + ",".join(map(str, r["held_by"]))
                                        if r.get("held_by") else "no type held")  # fmt: skip
            bar.update(f"{spec.object_label} pose {spec.pose}: {held}")

        raw = run_jobs("ceiling", [asdict(specs[i]) for i in todo], workers=config.workers,
                       timeout=CEILING_TIMEOUT, attempts=2, on_done=done,
                       backend=config.backend)  # fmt: skip
        for i, r in zip(todo, raw, strict=True):
            if "crashed" in r:
                r = {"object": specs[i].object_label, "pose": specs[i].pose,
                     "seed": specs[i].seed, "types": [], "held_by": [], **r}  # fmt: skip
            results[i] = r
    out = [r for r in results if r is not None]
    how = {"cached": len(specs) - len(todo), "run": len(todo),
           "seconds": round(time.perf_counter() - t0, 1), "folder": str(cache_dir)}  # fmt: skip
    return out, how


def cached_demonstrations(
    config: ExperimentConfig, log: Callable[[str], None] = print
) -> tuple[list[dict[str, Any]], bool]:
    """The taught demonstrations: recorded once per work folder, seed, sensor
    model and set of taught grasps, then reused (the records say which)."""
    from rpgrip.sim.ceiling import collision_shape_key
    from rpgrip.sim.objects import object_set
    from rpgrip.sim.teaching import TEACHING_VERSION

    sensor = sensor_model_path(config, log)
    camera = camera_correction_path(config, log)
    key = {
        "seed": config.seed,
        "grasps": list(config.grasps),
        "firmware": config.firmware,
        "sensor_model": None if sensor is None else _file_digest(sensor),
        "camera_correction": None if camera is None else _file_digest(camera),
        "taught": [repr(g) for g in taught_grasps_for(config)],
        "placement": TEACHING_VERSION,
        "objects": [(o.to_line(), collision_shape_key(o.to_line())) for o in object_set("train")],
    }
    key = json.loads(json.dumps(key))  # as it reads back from the file (tuples are lists)
    index = config.work_dir / "demos" / "records.json"
    try:
        stored = json.loads(index.read_text())
    except (OSError, ValueError):
        stored = {}
    records = stored.get("records", [])
    if stored.get("key") == key and records and all(_recorded_intact(r) for r in records):
        log(f"using the {len(records)} demonstrations recorded before in {index.parent}")
        return records, True
    if stored.get("key") == key:
        log(f"the demonstrations in {index.parent} are missing or not those indexed: recording")
    log(f"recording {len(config.grasps)} demonstrations ({config.workers} workers)")
    index.unlink(missing_ok=True)  # the files are about to change under it
    records = record_training(config, log)
    if all(r.get("path") for r in records):  # one that broke off is recorded again next time
        for r in records:
            r["sha256"] = _file_digest(r["path"])
        write_json_atomic(index, {"key": key, "records": records})
    return records, False


def _recorded_intact(record: dict[str, Any]) -> bool:
    """The demonstration file is there and is the one the index was written for
    (a run that broke off, or another run in the folder, may have replaced it)."""
    path, digest = record.get("path"), record.get("sha256")
    if not path or not digest:
        return False
    try:
        return bool(_file_digest(path) == digest)
    except OSError:
        return False


def taught_grasps_for(config: ExperimentConfig) -> list[Any]:
    from rpgrip.sim.teaching import taught_grasps

    return taught_grasps(list(config.grasps))


def _correction_summary(path: str | None) -> dict[str, Any] | None:
    """The camera correction a run used: its file and size."""
    if path is None:
        return None
    c = CameraCorrection.load(path)
    return {"file": path, "shift_mm": round(c.shift * 1e3, 2),
            "turn_deg": round(float(np.degrees(c.turn)), 3),
            "rms_mm": round(c.rms * 1e3, 2)}  # fmt: skip


def _file_digest(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def run_experiment(config: ExperimentConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Record (or reuse), learn, the hand's ceiling, every trial and the summary;
    the report dict (also JSON)."""
    t0 = time.perf_counter()
    config.work_dir.mkdir(parents=True, exist_ok=True)
    calibration_cached = (
        config.sensor_model != "calibrate"
        or (config.work_dir / f"sensor_model_seed{config.seed}.json").is_file()
    )
    sensor_model_path(config, log)  # the calibration session, if it is not cached
    camera_correction_path(config, log)  # and the camera's check
    t_calibrate = time.perf_counter() - t0
    demos_cached = False
    if config.demos is not None:
        records = [{"grasp": f"grasp{n}", "path": str(config.demos / f"grasp{n}.npz")}
                   for n in config.grasps]  # fmt: skip
        missing = [r["path"] for r in records if not Path(r["path"]).is_file()]
        if missing:
            raise FileNotFoundError(f"no recorded demonstration {', '.join(missing)}")
        log(f"using the {len(records)} demonstrations in {config.demos}")
        demos_cached = True
    else:
        records, demos_cached = cached_demonstrations(config, log)
    t_record = time.perf_counter() - t0 - t_calibrate
    model_paths = learn_models(config, records, log)
    t_learn = time.perf_counter() - t0 - t_calibrate - t_record
    ceiling: list[dict[str, Any]] = []
    ceiling_how: dict[str, Any] = {}
    if config.ceiling:
        ceiling, ceiling_how = hand_ceiling(config, log)
    t_ceiling = time.perf_counter() - t0 - t_calibrate - t_record - t_learn
    specs = trial_specs(config, model_paths)
    log(f"running {len(specs)} trials: {len(config.objects)} objects x {config.poses} poses x "
        f"{len(config.models)} model sets ({config.workers} workers, physics at "
        f"{config.trial_rtf:g}x real time)")  # fmt: skip
    bar = Progress(len(specs), "trials")
    t_trials = time.perf_counter()

    finished: dict[int, dict[str, Any]] = {}
    partial = config.work_dir / "trials_so_far.json"

    def done(i: int, r: dict[str, Any]) -> None:
        s = specs[i]
        what = r.get("crashed") or ("held" if r.get("success") else r.get("reason", ""))
        bar.update(f"{s.object_label} pose {s.pose} {s.model_set}: {what}")
        finished[i] = r  # kept on disk as it goes: an interrupted run loses no trial
        write_json_atomic(partial, {"trials": [finished[k] for k in sorted(finished)],
                                    "of": len(specs)})  # fmt: skip

    raw = run_jobs("trial", [asdict(s) for s in specs], workers=config.workers,
                   timeout=TRIAL_TIMEOUT, on_done=done, backend=config.backend)  # fmt: skip
    results = []
    for s, r in zip(specs, raw, strict=True):
        if "crashed" in r:
            r = TrialResult(s.object_label, s.pose, s.seed, s.model_set, reason="crashed",
                            message=str(r["crashed"])).to_dict()  # fmt: skip
        results.append(r)
    grasp_names = [f"grasp{n}" for n in config.grasps]
    summary = summarise(results, config.models, grasp_names, ceiling if config.ceiling else None)
    from rpgrip.sim.ceiling import summarise_ceiling

    backend: dict[str, Any] = {"kind": config.backend.kind, "address": config.backend.address}
    if config.backend.kind == "ray":  # the cluster the jobs ran on
        from rpgrip.sim.ray_backend import ray_runner

        backend.update(ray_runner(config.backend.address, config.workers).cluster())
    report: dict[str, Any] = {
        "bench": "grasp",
        "objects": [o.label for o in config.objects],
        "poses": config.poses,
        "seed": config.seed,
        "models": list(config.models),
        "workers": config.workers,
        "backend": backend,
        "training_views": config.training_views,
        "firmware": config.firmware,
        "real_time_factor": config.trial_rtf,
        "sensor_model": sensor_model_path(config),
        "camera_correction": _correction_summary(camera_correction_path(config)),
        "calibration_cached": calibration_cached,
        "demonstrations_cached": demos_cached,
        "demonstrations": list(records),
        "model_files": model_paths,
        "grasp_names": grasp_names,
        "summary": summary,
        "hand_ceiling": summarise_ceiling(ceiling) if config.ceiling else None,
        "object_poses": object_pose_table(results, ceiling) if config.ceiling else None,
        "ceiling_run": ceiling_how,
        "ceiling": ceiling,
        "trials": results,
        "seconds": {
            "calibrate": round(t_calibrate, 1),
            "record": round(t_record, 1),
            "learn": round(t_learn, 1),
            "ceiling": round(t_ceiling, 1),
            "trials": round(time.perf_counter() - t_trials, 1),
            "total": round(time.perf_counter() - t0, 1),
        },
    }
    write_json_atomic(config.work_dir / "report.json", report)
    plot_summary(summary, grasp_names, config.work_dir / "success.png")
    return report


# --- the report ------------------------------------------------------------------------


def summarise(
    results: Sequence[dict[str, Any]],
    models: Sequence[str],
    grasp_names: Sequence[str],
    ceiling: Sequence[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Table 2: per model set, successes / trials (with the 95 % interval) per
    training grasp chosen and overall, failure reasons, median seconds per stage;
    with the hand's `ceiling` results, the ceiling, success / ceiling and the
    table of object-poses (which types hold each, what each model set did)."""
    from rpgrip.sim.ceiling import summarise_ceiling

    out: dict[str, Any] = {}
    for m in models:
        rs = [r for r in results if r["model_set"] == m]
        per_grasp = {}
        for gname in grasp_names:
            chosen = [r for r in rs if r.get("grasp_name") == gname]
            ok = sum(bool(r["success"]) for r in chosen)
            per_grasp[gname] = {"trials": len(chosen), "successes": ok,
                                "rate": ok / len(chosen) if chosen else None}  # fmt: skip
        ok = sum(bool(r["success"]) for r in rs)
        stages: dict[str, list[float]] = {}
        for r in rs:
            for k, v in r.get("seconds", {}).items():
                stages.setdefault(k, []).append(float(v))
        rtfs = [float(r["achieved_rtf"]) for r in rs if r.get("achieved_rtf")]
        # The hand's own verdict after the lift (what `rpgrip grasp` reports on a
        # cell) against the truth, over the trials that lifted.
        judged = [r for r in rs if r.get("sdk_holding") is not None]
        agree = sum(bool(r["sdk_holding"]) == bool(r["success"]) for r in judged)
        # Trials whose first search gave no feasible grasp (`grasp_sequence.SEARCHES`).
        again = [r for r in rs if r.get("searches", 0) > 1]
        out[m] = {
            "trials": len(rs),
            "successes": ok,
            "rate": ok / len(rs) if rs else None,
            "interval95": list(wilson_interval(ok, len(rs))),
            "per_grasp": per_grasp,
            "failures": dict(Counter(r["reason"] for r in rs if not r["success"])),
            "reconfigured": sum(bool(r.get("reconfigured")) for r in rs),
            "sdk_holding_agrees": f"{agree}/{len(judged)}",
            "searched_again": {
                "trials": len(again),
                "successes": sum(bool(r["success"]) for r in again),
                "no_feasible_grasp": sum(r["reason"] == "no feasible grasp" for r in again),
            },
            "median_seconds": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
            "total_seconds": {k: round(float(np.sum(v)), 1) for k, v in stages.items()},
            "median_achieved_rtf": round(float(np.median(rtfs)), 2) if rtfs else None,
            "per_object": {
                obj: f"{sum(bool(r['success']) for r in rs if r['object'] == obj)}/"
                f"{sum(1 for r in rs if r['object'] == obj)}"
                for obj in dict.fromkeys(r["object"] for r in rs)
            },
        }
    if ceiling is not None:
        c = summarise_ceiling(ceiling)["ceiling"]
        for m in models:
            rate = out[m]["rate"]
            out[m]["success_over_ceiling"] = round(rate / c, 3) if rate is not None and c else None
    return out


def object_pose_table(
    results: Sequence[dict[str, Any]], ceiling: Sequence[dict[str, Any]]
) -> list[dict[str, Any]]:
    """A row per object-pose: the grasp types that hold it placed by ground
    truth (None: its ceiling job crashed), and what each model set's trial did."""
    held_by = {(r["object"], r["pose"]): None if "crashed" in r else r.get("held_by", [])
               for r in ceiling}  # fmt: skip
    rows: dict[tuple[str, int], dict[str, Any]] = {}
    for r in results:
        key = (r["object"], r["pose"])
        row = rows.setdefault(key, {"object": key[0], "pose": key[1],
                                    "ceiling_held_by": held_by.get(key, [])})  # fmt: skip
        row[r["model_set"]] = "held" if r["success"] else r["reason"]
    return list(rows.values())


def format_object_poses(rows: Sequence[dict[str, Any]], models: Sequence[str]) -> str:
    """The per-object table: types that hold each object-pose, then each model set."""
    lines = [f"{'object':28s} {'pose':>4s} {'types that hold':18s} " + " ".join(
        f"{m:18s}" for m in models)]  # fmt: skip
    for row in rows:
        held = row["ceiling_held_by"]
        types = "crashed" if held is None else ",".join(map(str, held)) or "-"
        lines.append(f"{row['object'][:28]:28s} {row['pose']:4d} {types:18s} "
                     + " ".join(f"{row.get(m, '')!s:18s}" for m in models))  # fmt: skip
    return "\n".join(lines)


def load_report(path: str | Path) -> dict[str, Any]:
    """A `bench grasp` report from its JSON file, or FileFormatError saying why not."""
    from rpgrip.host.files import FileFormatError

    try:
        report = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"{path}: not a readable JSON report ({exc})") from exc
    if not isinstance(report, dict) or report.get("bench") != "grasp" or "trials" not in report:
        raise FileFormatError(f"{path}: not a `rpgrip bench grasp` report")
    return report


def compare_reports(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Two runs of the same seed, trial by trial: which fingerprints (object pose,
    cloud, candidates, chosen grasp) and which outcomes agree."""

    def by_key(report: dict[str, Any]) -> dict[tuple[str, int, str], dict[str, Any]]:
        return {(t["object"], t["pose"], t["model_set"]): t for t in report["trials"]}

    ta, tb = by_key(a), by_key(b)
    common = [k for k in ta if k in tb]
    kinds = ("object_pose", "cloud", "candidates", "chosen")
    same = {k: 0 for k in kinds}
    # Neither run got that far (no candidate at all, none chosen): nothing to compare.
    absent = {k: 0 for k in kinds}
    differ: list[dict[str, Any]] = []
    held = reasons = 0
    for key in common:
        fa, fb = ta[key].get("fingerprints", {}), tb[key].get("fingerprints", {})
        for k in kinds:
            if not fa.get(k) and not fb.get(k):
                absent[k] += 1
            else:
                same[k] += fa.get(k) == fb.get(k)
        oa = "held" if ta[key]["success"] else ta[key]["reason"]
        ob = "held" if tb[key]["success"] else tb[key]["reason"]
        held += ta[key]["success"] == tb[key]["success"]
        reasons += oa == ob
        if oa != ob or any(fa.get(k) != fb.get(k) for k in kinds):
            differ.append({"object": key[0], "pose": key[1], "model_set": key[2],
                           "outcomes": [oa, ob],
                           "differ": [k for k in kinds if fa.get(k) != fb.get(k)]})  # fmt: skip
    n = len(common)
    return {
        "trials": n,
        "only_in_one": len(ta) + len(tb) - 2 * n,
        "identical": same,
        "compared": {k: n - absent[k] for k in kinds},
        "outcomes_agree": held,  # held in both or in neither
        "reasons_agree": reasons,  # the same outcome, failure reason included
        "agreement": held / n if n else None,
        "differ": differ,
    }


def format_table(summary: dict[str, Any], grasp_names: Sequence[str]) -> str:
    """The paper's Table 2 layout: a row per model set, a column per training grasp."""
    models = list(summary)
    head = f"{'models':10s} " + " ".join(f"{k + 1:>7d}" for k in range(len(grasp_names)))
    lines = [head + " all"]  # the rate's cell starts where its head does
    for m in models:
        s = summary[m]
        cells = []
        for gname in grasp_names:
            g = s["per_grasp"][gname]
            cells.append(f"{g['successes']}/{g['trials']}".rjust(7))
        lines.append(f"{m:10s} " + " ".join(cells) + " " + format_rate(s["successes"], s["trials"]))
    lines.append("")
    lines.append("columns: the training grasp the executed grasp was generated from; "
                 "cells: held / executed")  # fmt: skip
    for k, gname in enumerate(grasp_names):
        lines.append(f"  {k + 1}: {gname}")
    for m in models:
        if summary[m].get("success_over_ceiling") is not None:
            lines.append(f"{m} success / the hand's ceiling: {summary[m]['success_over_ceiling']}")
    for m in models:
        if summary[m].get("sdk_holding_agrees"):
            lines.append(f"{m}: the hand's own holding verdict agrees with the truth in "
                         f"{summary[m]['sdk_holding_agrees']} lifted trials")  # fmt: skip
    for m in models:
        again = summary[m].get("searched_again")
        if again and again["trials"]:
            lines.append(f"{m}: a second search after none feasible in {again['trials']} "
                         f"trials: {again['successes']} held, "
                         f"{again['no_feasible_grasp']} still none feasible")  # fmt: skip
    for m in models:
        fails = summary[m]["failures"]
        if fails:
            lines.append(
                f"{m} failures: " + ", ".join(f"{k} {v}" for k, v in sorted(fails.items()))
            )
    return "\n".join(lines)


def plot_summary(summary: dict[str, Any], grasp_names: Sequence[str], path: Path) -> None:
    """Bars: success rate per training grasp and overall, one colour per model set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(summary)
    labels = [str(k + 1) for k in range(len(grasp_names))] + ["all"]
    x = np.arange(len(labels))
    w = 0.8 / max(1, len(models))
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for j, m in enumerate(models):
        s = summary[m]
        rates = [(g["rate"] or 0.0) * 100 for g in (s["per_grasp"][n] for n in grasp_names)] + [
            (s["rate"] or 0.0) * 100
        ]
        counts = [s["per_grasp"][n]["trials"] for n in grasp_names] + [s["trials"]]
        bars = ax.bar(x + (j - (len(models) - 1) / 2) * w, rates, w, label=m)
        for b, n in zip(bars, counts, strict=True):
            ax.text(b.get_x() + b.get_width() / 2, b.get_height() + 1, str(n),
                    ha="center", va="bottom", fontsize=7)  # fmt: skip
    ax.set_xticks(x, labels)
    ax.set_xlabel("training grasp the executed grasp came from (numbers: trials)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 115)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("grasps held (simulator ground truth)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


# --- the jobs (rpgrip.sim.jobs runs each in a process of its own) ------------------------


def camera_job(payload: dict[str, Any]) -> dict[str, Any]:
    """Check the cell camera's extrinsics against the arm (`calibrate_camera`) in
    an empty cell of `seed` (its camera error is the device's, `device_seed`) and
    save the correction to `out`."""
    from rpgrip.host.camera_calibration import calibrate_camera
    from rpgrip.host.motion import seed_planners
    from rpgrip.planner.execution import CAPTURE_Q
    from rpgrip.sim.simulator import SimOptions, Simulator

    seed_planners(int(payload["seed"]))
    options = SimOptions(scene="grasp", objects=[], seed=int(payload["seed"]),
                         device_seed=int(payload["device_seed"]),
                         home_q=tuple(CAPTURE_Q))  # fmt: skip
    with Simulator(options) as sim, host_cell(sim, payload.get("sensor_model"), True) as cell:
        assert cell.camera is not None
        correction = calibrate_camera(cell.arm, cell.gripper, cell.camera, cell.cell)
    correction.save(payload["out"])
    return {"out": payload["out"], "shift_mm": correction.shift * 1e3,
            "turn_deg": float(np.degrees(correction.turn)), "rms_mm": correction.rms * 1e3,
            "poses": correction.poses}  # fmt: skip


def trial_job(payload: dict[str, Any]) -> dict[str, Any]:
    return run_trial(TrialSpec(**payload)).to_dict()


def record_job(payload: dict[str, Any]) -> dict[str, Any]:
    return run_record(RecordSpec(**payload))
