"""A sensor-model calibration session in the simulator, run as a lab runs it on
the real gripper (paper section III, eq. 1 and 2).

The gripper is driven over its real wire (`Gripper` on the simulator's sensor
and servo ports), the arm through `SimArmDriver` + `Arm`. Pose trackers
(`rpgrip.sim.tracker`, link poses plus noise) sit on the palm and on every
finger link, mounted as drawn (`TRACKER_MOUNT`) give or take a mounting error.
The session records synchronised samples of

- the raw sensor counts (the board's filtered stream, `sensors.latest().counts`),
- the motor positions (`gripper.tendons()[f].motor_rad`),
- the tracker poses in the tracking camera's frame,

while the gripper (a) closes freely at several efforts and travels and (b)
closes on calibration objects clamped to the table under the hand (pinch and
enveloping grips; primitives of 20-60 mm, none of the training or test
objects), with the RP joints turned by hand to a few settings. Samples are
taken during the motion and at the stall. `rpgrip.host.calibration.fit_recording`
(the chain fit `rpgrip calibrate` uses on the cell's recordings too) then fits
eq. 2 and the model is saved as JSON. The recording also keeps the simulator's
ground truth (`sim_true_h_c`, which a lab does not have and the fit never
reads) so that `joint_errors` can say how good a model is.

Why clamped objects: a calibration grip has to stall where it was put; a free
block is pushed aside by the first finger and the grip is a different one each
time. The lab clamps its calibration blocks; here they are fixed bodies.

    rpgrip calibrate-sim --out model.json [--data rec.npz] [--seed 0]
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from rpgrip.host.calibration import CalibrationError, TrackerFit, fit_recording
from rpgrip.host.errors import RpgripError
from rpgrip.host.files import FileFormatError
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import (
    DEFAULT_SPEC,
    N_FINGERS,
    N_FLEXION,
    PALM_LINK,
    finger_link_name,
    flexion_index,
)
from rpgrip.sim.objects import ObjectSpec, box, cylinder
from rpgrip.sim.scenes import TABLE_TOP_Z, Pose
from rpgrip.sim.teaching import FINGER_LENGTH, PINCH_CENTRE, TIP_CLEARANCE

SCENE = "workcell"  # table, fixture, cage, camera stand; the objects come one at a time
MAX_SAMPLE_AGE = 0.1  # s: an older sensor sample is not synchronised with the trackers
MAX_FIT_SAMPLES = 400  # eq. 2's cost grows with N; 400 spread over the grips are plenty
HOVER = 0.03  # m above the object's top the open fingertips wait
TRACKED_LINKS: tuple[tuple[int, int], ...] = tuple(
    (f, k) for f in range(N_FINGERS) for k in range(N_FLEXION + 1)
)
# Trackers as drawn: a marker plate on the back of each link (finger -x), 8 mm
# out and half-way along it; the palm's on its back face, off centre.
TRACKER_MOUNT: dict[tuple[int, int], np.ndarray] = {
    (f, k): Pose((-0.012, 0.0, DEFAULT_SPEC.link_lengths[k] / 2)).matrix for f, k in TRACKED_LINKS
}
PALM_TRACKER_MOUNT = Pose((0.02, 0.0, -0.05)).matrix


class CalibrationSessionError(RpgripError):
    """The session could not record or fit: the message says what went wrong."""


@dataclass(frozen=True)
class CalibrationGrip:
    """One grip of a session: an object (None: close freely), how the hand meets it
    and what the motors are told.

    The palm points down over the object's centre (shifted `offset_x` along the
    palm's +x), so low that the open fingertips reach `tip_depth` below the
    object's top (never closer than TIP_CLEARANCE to the table)."""

    name: str
    obj: ObjectSpec | None
    rp_deg: tuple[float, float]
    effort: float
    travel: float = 1.0
    tip_depth: float = 0.0
    offset_x: float = 0.0
    kind: str = "free"  # "free", "pinch" or "envelope": for the error tables


# Calibration objects: primitives, 20-60 mm across, none of them in
# objects_train.txt or objects_test.txt. Pinch on the narrow ones between the
# thumb and the two fingers turned parallel (the gap is ~41 mm at most),
# envelope on the round and square ones with the fingers at 120 degrees.
CALIBRATION_OBJECTS: tuple[ObjectSpec, ...] = (
    cylinder(0.010, 0.12, material="plastic", name="rod_20"),
    box(0.030, 0.030, 0.12, material="wood", name="bar_30"),
    cylinder(0.020, 0.12, material="plastic", name="tube_40"),
    box(0.035, 0.050, 0.10, material="wood", name="block_35x50"),
    cylinder(0.0275, 0.10, material="plastic", name="can_55"),
)
# Held-out objects for `joint_errors` (different sizes and shapes, still not
# training or test objects).
HELD_OUT_OBJECTS: tuple[ObjectSpec, ...] = (
    cylinder(0.015, 0.12, material="plastic", name="rod_30"),
    box(0.025, 0.045, 0.11, material="wood", name="block_25x45"),
    box(0.045, 0.045, 0.10, material="wood", name="bar_45"),
    cylinder(0.024, 0.11, material="plastic", name="tube_48"),
)
RP_SETTINGS: tuple[tuple[float, float], ...] = ((0.0, 0.0), (30.0, 30.0), (60.0, 60.0))


def _narrow(obj: ObjectSpec) -> float:
    """Across its narrowest horizontal direction (m)."""
    if obj.kind == "box":
        return float(min(obj.size[0], obj.size[1]))
    if obj.kind in ("cylinder", "sphere"):
        return 2.0 * float(obj.size[0])
    raise CalibrationSessionError(f"{obj.label}: calibration objects are boxes or cylinders")


def calibration_grips(
    objects: Sequence[ObjectSpec] = CALIBRATION_OBJECTS,
    efforts: Sequence[float] = (0.3, 0.5, 0.8),
    *,
    travels: Sequence[float] = (0.5, 1.0),
    rp_settings: Sequence[tuple[float, float]] = RP_SETTINGS,
) -> list[CalibrationGrip]:
    """The grips of a session: free closes at every effort and travel (RP settings
    in turn), then per object and effort a pinch at the fingertips (parallel,
    RP 60/60, for objects narrow enough, else converging at 30/30) and an
    enveloping grip (RP 0/0, the fingers deep around it)."""
    grips: list[CalibrationGrip] = []
    k = 0
    for effort in efforts:
        for travel in travels:
            rp = rp_settings[k % len(rp_settings)]
            k += 1
            grips.append(CalibrationGrip(f"free_e{effort:g}_t{travel:g}_rp{rp[0]:g}", None,
                                         rp, effort, travel))  # fmt: skip
    for obj in objects:
        w = _narrow(obj)
        for effort in efforts:
            if w <= 0.036:
                pinch = CalibrationGrip(f"{obj.label}_pinch_e{effort:g}", obj, (60.0, 60.0),
                                        effort, tip_depth=0.015, offset_x=-PINCH_CENTRE,
                                        kind="pinch")  # fmt: skip
            else:
                pinch = CalibrationGrip(f"{obj.label}_pinch_e{effort:g}", obj, (30.0, 30.0),
                                        effort, tip_depth=0.015, kind="pinch")  # fmt: skip
            grips.append(pinch)
            grips.append(CalibrationGrip(f"{obj.label}_envelope_e{effort:g}", obj, (0.0, 0.0),
                                         effort, tip_depth=0.08, kind="envelope"))  # fmt: skip
    return grips


@dataclass
class Recording:
    """Synchronised samples of one session (what the .npz holds)."""

    counts: list[np.ndarray] = field(default_factory=list)  # (8,) raw filtered counts
    motor: list[np.ndarray] = field(default_factory=list)  # (3,) rad
    current: list[np.ndarray] = field(default_factory=list)  # (3,) A: the tendon's stretch
    palm: list[np.ndarray] = field(default_factory=list)  # camera_M_palm_tracker
    links: dict[tuple[int, int], list[np.ndarray]] = field(default_factory=dict)
    truth: list[np.ndarray] = field(default_factory=list)  # simulator ground truth h_c
    grip: list[int] = field(default_factory=list)
    stalled: list[bool] = field(default_factory=list)
    grip_names: list[str] = field(default_factory=list)
    grip_kinds: list[str] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """The .npz layout `rpgrip calibrate` reads, plus the session's extras."""
        if not self.counts:
            raise CalibrationSessionError("the session recorded no samples")
        out: dict[str, np.ndarray] = {
            "counts": np.array(self.counts, dtype=float),
            "motor": np.array(self.motor, dtype=float),
            "current": np.array(self.current, dtype=float),
            "palm_tracker": np.array(self.palm),
            "palm_tracker_mount": PALM_TRACKER_MOUNT,
            "sim_true_h_c": np.array(self.truth),
            "grip": np.array(self.grip, dtype=int),
            "stalled": np.array(self.stalled, dtype=bool),
            "grip_names": np.array(self.grip_names),
            "grip_kinds": np.array(self.grip_kinds),
        }
        for (f, k), poses in self.links.items():
            out[f"tracker_f{f}_l{k}"] = np.array(poses)
            out[f"mount_f{f}_l{k}"] = TRACKER_MOUNT[(f, k)]
        return out

    def save(self, path: str | Path) -> Path:
        """Atomically: a crash mid-write leaves no half file."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp.npz")
        arrays: dict[str, Any] = self.arrays()
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)
        return path


def _mounting_error(rng: np.random.Generator, mm: float = 0.5, deg: float = 0.5) -> np.ndarray:
    """A marker glued on within `mm` / `deg` (rms per axis) of the drawing."""
    return _pose(rng.normal(0, deg * math.pi / 180, 3), rng.normal(0, mm * 1e-3, 3))


def _pose(rotvec: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] = trans
    return out


class _Session:
    """The running cell, gripper, arm and trackers of one recording."""

    def __init__(self, sim: Any, gripper: Any, arm: Any, tracker: Any, rec: Recording,
                 sample_period: float, max_motor_speed: float,
                 log: Callable[[str], None]) -> None:  # fmt: skip
        self.sim, self.gripper, self.arm, self.tracker = sim, gripper, arm, tracker
        self.rec, self.period, self.log = rec, sample_period, log
        self.home = sim.palm_pose()
        self.max_speed = max_motor_speed
        self.dropped = 0

    def sample(self, grip: int, stalled: bool) -> bool:
        """One synchronised sample: motors, sensors, trackers and ground truth
        as close together as the wire allows (the trackers and the truth with the
        physics paused, right after the two device reads). Not taken (False)
        while a tendon moves faster than max_motor_speed: the low-pass filtered
        sensors lag the trackers then. A sensor sample older than MAX_SAMPLE_AGE
        is dropped too (it would not be synchronised); many in a row raise."""
        from rpgrip.host.errors import CommTimeout

        tendons = self.gripper.tendons()
        if max(abs(t.velocity_rad_s) for t in tendons.values()) > self.max_speed:
            return False
        try:
            sensed = self.gripper.sensors.latest(MAX_SAMPLE_AGE)
        except CommTimeout:
            self.dropped += 1
            if self.dropped > 50:
                raise
            return False
        with self.sim.locked():
            poses = self.tracker.read()
            truth = self.sim.true_joint_angles()
        r = self.rec
        r.counts.append(np.array(sensed.counts, dtype=float))
        r.motor.append(np.array([tendons[f].motor_rad for f in range(N_FINGERS)]))
        r.current.append(np.array([tendons[f].current_a for f in range(N_FINGERS)]))
        r.palm.append(poses["palm"])
        for key in TRACKED_LINKS:
            r.links.setdefault(key, []).append(poses[key])
        r.truth.append(truth)
        r.grip.append(grip)
        r.stalled.append(stalled)
        return True

    def drive_and_sample(self, grip: int, command: Any, timeout: float, stall_samples: int,
                         stall_speed: float = 0.05, settle_reads: int = 5) -> None:  # fmt: skip
        """Send the motor command, sample while the tendons move, then at the stall.

        `timeout` counts the servos' clock, as `TendonDrive.wait_settled` does, so a
        simulation slowed by a busy machine is waited for as it runs."""
        from rpgrip.host.tendon_drive import (
            MotionTimeout,
            ServoClock,
            ServoClockStalled,
            wall_budget,
        )

        drive = self.gripper.drive
        drive.command(command)
        servo_clock = ServoClock()
        give_up = time.monotonic() + wall_budget(timeout)
        quiet = 0
        next_t = time.monotonic()
        while True:
            tendons = self.gripper.tendons()
            speeds = [abs(t.velocity_rad_s) for t in tendons.values()]
            quiet = quiet + 1 if max(speeds) < stall_speed else 0
            if quiet >= settle_reads:
                break
            if servo_clock.seconds(tendons) > timeout:
                raise MotionTimeout(f"tendons still moving after {timeout} s of the servos' time")
            if time.monotonic() > give_up:
                raise ServoClockStalled(
                    f"the servos' clock stood still for {timeout} s of motion (is the "
                    "simulator running?)"
                )
            if time.monotonic() >= next_t:
                self.sample(grip, stalled=False)
                next_t += self.period
            time.sleep(0.002)  # pace the bus; the condition above ends the wait
        taken = 0
        while taken < stall_samples:
            t_next = time.monotonic() + self.period
            taken += self.sample(grip, stalled=True)
            while time.monotonic() < t_next:
                time.sleep(0.002)

    def palm_over(self, obj_top: float, grip: CalibrationGrip) -> tuple[np.ndarray, np.ndarray]:
        """worldMpalm for gripping (tips `tip_depth` below the top) and hovering."""
        tips = max(obj_top - grip.tip_depth, TABLE_TOP_Z + TIP_CLEARANCE)
        at = self.home.copy()
        at[2, 3] = tips + FINGER_LENGTH
        above = self.home.copy()
        above[2, 3] = max(obj_top + HOVER + FINGER_LENGTH, at[2, 3])
        return at, above

    def run(self, index: int, grip: CalibrationGrip, stall_samples: int) -> None:
        from rpgrip.planner.execution import grip_command

        g, sim, arm = self.gripper, self.sim, self.arm
        g.open(timeout=5.0)
        sim.turn_rp_joints_by_hand(np.radians(grip.rp_deg))
        arm.set_hand(g.joint_state().h_c * _rp_only())
        name = None
        if grip.obj is not None:
            height = float(grip.obj.size[-1])
            at, above = self.palm_over(TABLE_TOP_Z + height, grip)
            arm.move_line(above)
            xy = self.home[:3, 3] - self.home[:3, 0] * grip.offset_x  # palm = object + offset
            centre = (float(xy[0]), float(xy[1]), TABLE_TOP_Z + height / 2 + 1e-4)
            with sim.locked() as world:  # the operator clamps the block under the hand
                name = world.add_object(grip.obj, Pose(centre), fixed=True).name
            arm.move_line(at)
        # Equal efforts: these grips are postures for the sensors to visit (the
        # blocks are clamped), not objects to hold.
        command = grip_command(g, grip.effort, grip.travel, balanced=False)
        self.drive_and_sample(index, command, timeout=6.0, stall_samples=stall_samples)
        truth = self.rec.truth[-1]
        self.log(f"  {grip.name}: {len(self.rec.grip)} samples; stall truth j1..j4 deg "
                 f"{np.degrees(truth[2:6]).round(0)}")  # fmt: skip
        g.open(timeout=5.0)
        if name is not None:
            arm.move_line(self.palm_over(TABLE_TOP_Z + float(grip.obj.size[-1]), grip)[1])  # type: ignore[union-attr]
            with sim.locked() as world:
                world.remove(name)


def _rp_only() -> np.ndarray:
    """Mask keeping the RP joints of an h_c (the open hand for collision checks)."""
    m = np.zeros(14)
    m[:2] = 1.0
    return m


def record_calibration(
    out_npz: str | Path | None,
    *,
    seed: int = 0,
    objects: Sequence[ObjectSpec] = CALIBRATION_OBJECTS,
    efforts: Sequence[float] = (0.3, 0.5, 0.8),
    travels: Sequence[float] = (0.5, 1.0),
    rp_settings: Sequence[tuple[float, float]] = RP_SETTINGS,
    grips: Sequence[CalibrationGrip] | None = None,
    sample_period: float = 0.03,
    stall_samples: int = 5,
    max_motor_speed: float = 1.0,
    tracker_seed: int | None = None,
    firmware: bool = False,
    log: Callable[[str], None] = lambda _m: None,
) -> dict[str, np.ndarray]:
    """Run a calibration session in a fresh simulator (`seed`: the simulated
    gripper, i.e. its sensor errors; keep it to calibrate the same gripper) and
    return the recording's arrays (saved to `out_npz` if given).

    `grips` overrides the plan built from objects, efforts, travels and RP
    settings (`calibration_grips`)."""
    from rpgrip.host.arm_driver import SimArmDriver
    from rpgrip.host.gripper import Gripper
    from rpgrip.host.motion import Arm
    from rpgrip.sim.devices.dynamixel_emulator import HOST_BUS_LATENCY_MS
    from rpgrip.sim.scenes import get_scene, scene_obstacles
    from rpgrip.sim.simulator import SimOptions, Simulator
    from rpgrip.sim.tracker import Tracker

    plan = list(grips) if grips is not None else calibration_grips(
        objects, efforts, travels=travels, rp_settings=rp_settings)  # fmt: skip
    if not plan:
        raise CalibrationSessionError("no grips to record")
    rec = Recording(grip_names=[g.name for g in plan], grip_kinds=[g.kind for g in plan])
    t0 = time.perf_counter()
    with Simulator(SimOptions(scene=SCENE, seed=seed, firmware=firmware)) as sim:
        ends = sim.endpoints
        assert sim.world is not None and sim.world.camera is not None and sim.robot is not None
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xCA11B]))
        tseed = seed if tracker_seed is None else tracker_seed
        tracker = Tracker(sim.world.client, camera_pose=sim.world.camera.true_pose, seed=tseed)
        tracker.add("palm", sim.robot, sim.physics_link(PALM_LINK),
                    PALM_TRACKER_MOUNT @ _mounting_error(rng))  # fmt: skip
        for f, k in TRACKED_LINKS:
            link = sim.physics_link(finger_link_name(f, k))
            tracker.add((f, k), sim.robot, link, TRACKER_MOUNT[(f, k)] @ _mounting_error(rng))
        with (
            SimArmDriver(ends.arm_endpoint) as driver,
            Gripper(ends.sensor_port, ends.servo_port, sensor_model=SensorModel.nominal(),
                    bus_latency_ms=HOST_BUS_LATENCY_MS, max_sample_age=0.3) as gripper,
        ):  # fmt: skip
            arm = Arm(driver, obstacles=scene_obstacles(get_scene(SCENE).elements))
            session = _Session(sim, gripper, arm, tracker, rec, sample_period,
                               max_motor_speed, log)  # fmt: skip
            for i, grip in enumerate(plan):
                session.run(i, grip, stall_samples)
    log(f"recorded {len(rec.grip)} samples of {len(plan)} grips in "
        f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
    if out_npz is not None:
        rec.save(out_npz)
    return rec.arrays()


# --- fit and evaluation ---------------------------------------------------------------


def load_recording(path: str | Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as npz:
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: not a readable .npz recording ({exc})") from exc


def spread_rows(rows: np.ndarray, at_most: int) -> np.ndarray:
    """At most `at_most` of `rows`, evenly spread (the fit's cost grows with N)."""
    rows = np.asarray(rows)
    if len(rows) <= at_most:
        return rows
    out: np.ndarray = rows[np.linspace(0, len(rows) - 1, at_most).round().astype(int)]
    return out


JOINT_GROUPS: dict[str, list[int]] = {
    "rp": [0, 1],
    "sensed j1/j2": [flexion_index(f, j) for f in range(N_FINGERS) for j in (1, 2)],
    "unsensed j3/j4": [flexion_index(f, j) for f in range(N_FINGERS) for j in (3, 4)],
}


def joint_errors(
    model: SensorModel, data: dict[str, np.ndarray], rows: np.ndarray | None = None
) -> dict[str, dict[str, float]]:
    """|h_c estimate - truth| per joint group, in degrees: median, 95th percentile
    and worst over the samples (all joints of the group pooled)."""
    if "sim_true_h_c" not in data:
        raise CalibrationSessionError("the recording has no simulator ground truth")
    sel = slice(None) if rows is None else rows
    est = model.estimate(data["counts"][sel], data["motor"][sel], data["current"][sel])
    err = np.degrees(np.abs(est - data["sim_true_h_c"][sel]))
    if err.size == 0:
        raise CalibrationSessionError("no samples selected")
    return {
        g: {"median": float(np.median(err[:, j])), "p95": float(np.percentile(err[:, j], 95)),
            "max": float(err[:, j].max())}
        for g, j in JOINT_GROUPS.items()
    }  # fmt: skip


def rows_of_kind(data: dict[str, np.ndarray], kind: str, stalled: bool | None = None) -> np.ndarray:
    """Sample indices of grips of `kind` ('free', 'pinch', 'envelope'; 'all')."""
    kinds = data["grip_kinds"][data["grip"]]
    keep = np.ones(len(kinds), bool) if kind == "all" else kinds == kind
    if stalled is not None:
        keep &= data["stalled"] == stalled
    return np.flatnonzero(keep)


def held_out_grips(efforts: Sequence[float] = (0.4, 0.65)) -> list[CalibrationGrip]:
    """Grips for judging a model: other objects, other efforts, one free close each."""
    return calibration_grips(HELD_OUT_OBJECTS, efforts, travels=(0.75,))


def format_errors(table: dict[str, dict[str, dict[str, float]]]) -> list[str]:
    """Lines: model -> group -> median / p95 / max (deg)."""
    lines = []
    for model, groups in table.items():
        cells = ", ".join(f"{g} {v['median']:.1f}/{v['p95']:.1f}/{v['max']:.1f}"
                          for g, v in groups.items())  # fmt: skip
        lines.append(f"{model:>10s}: {cells}  (median/p95/max deg)")
    return lines


# --- command line ---------------------------------------------------------------------


def calibration_job(payload: dict[str, Any]) -> dict[str, Any]:
    """`rpgrip.sim.jobs`' entry point: a calibration session saved at `out` (and
    its recording at `data`, if given)."""
    calibrate_sim(payload["out"], payload.get("data"), seed=int(payload["seed"]))
    return {"path": payload["out"], "data": payload.get("data")}


def calibrate_sim(out: str | Path, data: str | Path | None = None, seed: int = 0,
                  log: Callable[[str], None] = print) -> TrackerFit:  # fmt: skip
    """`rpgrip calibrate-sim`: record a session (kept in `data` if given), fit eq. 2,
    save the model, and print its figures against the nominal model."""
    arrays = record_calibration(data, seed=seed, log=log)
    t0 = time.perf_counter()
    try:
        fit = fit_recording(arrays, spread_rows(np.arange(len(arrays["counts"])), MAX_FIT_SAMPLES))
    except CalibrationError as exc:
        raise CalibrationSessionError(f"the fit failed: {exc}") from exc
    fit.model.save(out)
    log(
        f"tracker fit over {len(arrays['counts'])} samples in {time.perf_counter() - t0:.0f} s: "
        f"residual {fit.rms_position * 1e3:.2f} mm, {math.degrees(fit.rms_rotation):.2f} deg rms"
    )
    table = {"nominal": joint_errors(SensorModel.nominal(), arrays),
             "calibrated": joint_errors(fit.model, arrays)}  # fmt: skip
    log("on the calibration samples (simulator ground truth):")
    for line in format_errors(table):
        log("  " + line)
    log(f"sensor model written to {out}")
    return fit
