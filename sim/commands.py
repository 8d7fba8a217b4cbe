"""The simulator's `rpgrip` subcommands (the `rpgrip.commands` entry point `sim`).

`rpgrip sim` and `rpgrip emulate` (the devices behind real ports); `rpgrip demo`,
`rpgrip record`, `rpgrip bench grasp` (the end-to-end experiment); and the
benchmarks that need emulated devices or the simulated world (`bench sensors`,
`servo`, `motion`, `sim`, `loop`, `planner`, `reconfigure`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rpgrip.host.files import print_and_write_json as _write_json

# The small set `make demo` runs: three test objects of different shapes.
DEMO_OBJECTS = ("ycb:043_phillips_screwdriver", "ycb:011_banana", "ycb:077_rubiks_cube")


def _objects(arg: str | None, names: list[str] | None) -> list[Any]:
    from rpgrip.sim.objects import object_set, parse_object_line

    if names:
        out = [parse_object_line(n) for n in names]
        return [o for o in out if o is not None]
    return object_set(arg or "test")


def _config(args: argparse.Namespace, objects: list[Any]) -> Any:
    from rpgrip.sim.grasp_experiment import ExperimentConfig

    models = tuple(m.strip() for m in args.models.split(",") if m.strip())
    pace = {} if args.real_time_factor is None else {"real_time_factor": args.real_time_factor}
    return ExperimentConfig(
        objects=objects,
        poses=args.poses,
        seed=args.seed,
        models=models,
        workers=args.workers,
        firmware=args.firmware,
        work_dir=Path(args.work_dir),
        snapshots=args.snapshots,
        demos=Path(args.demos) if args.demos else None,
        sensor_model=args.sensor_model,
        camera_correction=args.camera_correction,
        ceiling=args.ceiling,
        backend=_backend(args),
        training_views=args.training_views or None,
        **pace,
    )


def _backend(args: argparse.Namespace) -> Any:
    """The jobs' backend (an address alone means ray); a Ray cluster is joined, or
    a local one started, now: a bad address fails before any work is done."""
    from rpgrip.sim.jobs import JobBackend

    kind = args.backend or ("ray" if args.ray_address else "local")
    backend = JobBackend(kind, args.ray_address)
    if kind == "ray":
        from rpgrip.sim.ray_backend import ray_runner

        ray_runner(args.ray_address, getattr(args, "workers", 1))
    return backend


def _add_backend_options(p: argparse.ArgumentParser) -> None:
    from rpgrip.sim.jobs import BACKENDS

    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="where the jobs run: processes on this machine (local, the default), "
                   "or one-CPU tasks on a Ray cluster (ray; pip install -e '.[ray]')")  # fmt: skip
    p.add_argument("--ray-address", default=None,
                   help="the Ray cluster to join (implies --backend ray): its head's HOST:PORT, or "
                   "'auto' for the one this machine belongs to); without it a local "
                   "cluster is started for the run (as many CPUs as jobs in flight)")  # fmt: skip


def _finish(report: dict[str, Any], work_dir: Path, json_out: str | None) -> None:
    from rpgrip.host.files import write_json_atomic
    from rpgrip.sim.grasp_experiment import format_object_poses, format_table
    from rpgrip.sim.stats import format_rate

    print()
    print(format_table(report["summary"], report["grasp_names"]))
    hand = report.get("hand_ceiling")
    if hand:
        print()
        print(format_object_poses(report["object_poses"], report["models"]))
        inside = format_rate(hand["inside"], hand["object_poses"])
        print(f"the hand's ceiling (a taught type placed by ground truth holds): {inside}")
    print()
    for m, s in report["summary"].items():
        stages = ", ".join(f"{k} {v:.1f}" for k, v in s["median_seconds"].items())
        print(f"{m}: median seconds per stage: {stages} (physics at "
              f"{s.get('median_achieved_rtf')}x real time)")  # fmt: skip
    secs = ", ".join(f"{k} {v:.0f}" for k, v in report["seconds"].items())
    print(f"wall seconds: {secs}; calibration cached: {report['calibration_cached']}, "
          f"demonstrations cached: {report['demonstrations_cached']}")  # fmt: skip
    print(f"report: {work_dir / 'report.json'}, plot: {work_dir / 'success.png'}, "
          f"snapshots: {work_dir / 'snapshots'}/ ({report['seconds']['total']:.0f} s)")  # fmt: skip
    if json_out:
        write_json_atomic(json_out, report)
        print(f"JSON: {json_out}")


def _cmd_bench_grasp(args: argparse.Namespace) -> int:
    from rpgrip.sim.grasp_experiment import run_experiment

    config = _config(args, _objects(args.objects, None))
    report = run_experiment(config)
    _finish(report, config.work_dir, args.json)
    return 0


def _cmd_bench_compare(args: argparse.Namespace) -> int:
    from rpgrip.sim.grasp_experiment import compare_reports, load_report

    c = compare_reports(load_report(args.first), load_report(args.second))
    print(json.dumps(c, indent=2))
    n = c["trials"]
    same = ", ".join(
        f"{k} {v}/{c['compared'][k]}" + (f" ({n - c['compared'][k]} without, in both)"
                                          if c["compared"][k] < n else "")
        for k, v in c["identical"].items()
    )  # fmt: skip
    print(f"identical: {same}; held or not agrees in {c['outcomes_agree']}/{n}, "
          f"the outcome with its reason in {c['reasons_agree']}/{n}")  # fmt: skip
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from rpgrip.sim.grasp_experiment import run_experiment

    config = _config(args, _objects(None, list(args.objects)))
    board = " (sensor board: the real firmware in simavr)" if config.firmware else ""
    print(f"rpgrip demo: learn {len(config.grasps)} grasps from demonstrations in the "
          f"simulator, then grasp {len(config.objects)} novel objects{board}")  # fmt: skip
    report = run_experiment(config)
    _finish(report, config.work_dir, args.json)
    # A grasp that does not hold is a result; a trial that crashed is a fault.
    broken = [t for t in report["trials"] if t["reason"] in ("crashed", "device error")]
    for t in broken:
        print(f"FAULT: {t['object']} pose {t['pose']} {t['model_set']}: {t['message']}")
    return 1 if broken else 0


def _cmd_record(args: argparse.Namespace) -> int:
    from rpgrip.sim.grasp_experiment import ExperimentConfig, record_training

    config = ExperimentConfig(objects=[], seed=args.seed, workers=args.workers,
                              firmware=args.firmware, work_dir=Path(args.work_dir),
                              grasps=tuple(args.grasps), sensor_model=args.sensor_model,
                              camera_correction=args.camera_correction,
                              backend=_backend(args))  # fmt: skip
    records = record_training(config)
    print(json.dumps(records, indent=2))
    return 0 if all(r.get("path") for r in records) else 1


def _cmd_calibrate_sim(args: argparse.Namespace) -> int:
    from rpgrip.sim.calibration_session import calibrate_sim

    backend = _backend(args)
    if backend.kind == "local":  # here, printing the session's figures as it goes
        calibrate_sim(args.out, args.data, args.seed)
        return 0
    from rpgrip.sim.grasp_experiment import CALIBRATE_TIMEOUT
    from rpgrip.sim.jobs import run_jobs

    payload = {"out": str(Path(args.out).resolve()), "seed": args.seed,
               "data": str(Path(args.data).resolve()) if args.data else None}  # fmt: skip
    (r,) = run_jobs("calibrate", [payload], workers=1, timeout=CALIBRATE_TIMEOUT,
                    backend=backend)  # fmt: skip
    if "crashed" in r:
        print(f"the calibration session failed: {r['crashed']}")
        return 1
    kept = f", its recording to {r['data']}" if r["data"] else ""
    print(f"sensor model written to {r['path']}{kept}")
    return 0


def _camera_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--camera-correction", default="calibrate",
                   help="'calibrate' (check the camera's extrinsics against the "
                   "arm once), 'none', or a camera-correction JSON")  # fmt: skip


def _common(
    p: argparse.ArgumentParser, work_dir: str, poses: int, snapshots: int, ceiling: bool
) -> None:
    p.add_argument("--poses", type=int, default=poses, help="random stable poses per object")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--models", default="estimated,optimised",
                   help="model sets, comma-separated: estimated, optimised")  # fmt: skip
    p.add_argument("--workers", type=int, default=2, help="trials in parallel")
    p.add_argument("--firmware", action="store_true",
                   help="the sensor board is the real firmware in simavr")  # fmt: skip
    p.add_argument("--work-dir", default=work_dir, help="demonstrations, models, report")
    p.add_argument("--snapshots", type=int, default=snapshots, help="trials that save PNGs")
    p.add_argument("--demos", help="use the demonstrations recorded in this folder "
                   "(grasp<n>.npz, from `rpgrip record`) instead of recording")  # fmt: skip
    p.add_argument("--sensor-model", default="calibrate",
                   help="'calibrate' (run the calibration session once), 'nominal', "
                   "or a sensor-model JSON")  # fmt: skip
    _camera_option(p)
    p.add_argument("--real-time-factor", type=float, default=None,
                   help="the trials' physics pace (default: TRIAL_REAL_TIME_FACTOR in "
                   "sim/grasp_experiment.py; 1 with --firmware: simavr keeps to the "
                   "wall clock)")  # fmt: skip
    p.add_argument("--ceiling", action=argparse.BooleanOptionalAction, default=ceiling,
                   help="also place each taught grasp type by ground truth on every "
                   "object-pose (the hand's ceiling; cached in the work folder)")  # fmt: skip
    p.add_argument("--training-views", type=int, default=1, metavar="N",
                   help="learn from the first N views of each demonstration's turntable "
                   "scan (default 1: the one view a test object is seen from; 0: all)")  # fmt: skip
    _add_backend_options(p)
    p.add_argument("--json", help="also write the report here")


def _cmd_emulate(args: argparse.Namespace) -> int:
    from rpgrip.sim.emulate import run_emulate

    return run_emulate(args.endpoints, firmware=args.firmware)


def _cmd_bench_loop(args: argparse.Namespace) -> int:
    from rpgrip.sim.loop import bench_loop

    _write_json(args.json, bench_loop(seconds=args.seconds))
    return 0


def _sim_options(args: argparse.Namespace) -> Any:
    from rpgrip.sim.simulator import SimOptions

    return SimOptions(
        scene=args.scene,
        seed=args.seed,
        firmware=getattr(args, "firmware", False),
        gui=getattr(args, "gui", False),
        real_time_factor=getattr(args, "realtime_factor", 1.0),
        errors=not args.no_errors,
        cell=getattr(args, "cell", None),
        objects=_objects(None, args.object) if getattr(args, "object", None) else None,
    )


def _cmd_sim(args: argparse.Namespace) -> int:
    from rpgrip.sim.simulator import Simulator, run_sim

    if args.sim_command == "snapshot":
        sim = Simulator(_sim_options(args)).build()
        try:
            print(f"snapshot written to {sim.snapshot(args.out)}")
        finally:
            sim.stop()
        return 0
    if not args.endpoints:
        print("rpgrip sim: give --endpoints OUT.json (or use `rpgrip sim snapshot`)")
        return 2
    return run_sim(_sim_options(args), args.endpoints)


def _cmd_bench_motion(args: argparse.Namespace) -> int:
    from rpgrip.sim.motion_bench import bench_motion

    _write_json(args.json, bench_motion(args.queries, seed=args.seed, planner=args.planner))
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from rpgrip.sim.simulator import bench_sim

    _write_json(args.json, bench_sim(seconds=args.seconds))
    return 0


def _cmd_bench_sensors(args: argparse.Namespace) -> int:
    from rpgrip.sim.sensor_bench import bench_sensors

    result = bench_sensors(
        seconds=args.seconds, rate_hz=args.rate, firmware=args.firmware, port=args.port
    )
    _write_json(args.json, result)
    return 0 if result["passed"] else 1


def _cmd_bench_servo(args: argparse.Namespace) -> int:
    from rpgrip.sim.servo_bench import bench_servo

    _write_json(args.json, bench_servo(rate_hz=args.rate, seconds=args.seconds))
    return 0


def _cmd_bench_planner(args: argparse.Namespace) -> int:
    from rpgrip.sim.planner_bench import bench_planner

    _write_json(args.json, bench_planner(queries=args.queries, seed=args.seed, source=args.source))
    return 0


def _add_device_commands(sub: Any, bench_sub: Any) -> None:
    """sim, emulate, and the benchmarks that run against emulated devices."""
    sim = sub.add_parser("sim", help="the pybullet work cell behind the device endpoints")
    sim.add_argument("--endpoints", help="JSON file for sensor_port, servo_port, arm_endpoint")
    sim.add_argument("--scene", default="workcell",
                     help="workcell (default), grasp, train, clutter, table, ... "
                     "(rpgrip.sim.scenes; a name it does not know lists them all)")  # fmt: skip
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--gui", action="store_true", help="open the pybullet GUI")
    sim.add_argument("--firmware", action="store_true", help="the real firmware in simavr")
    sim.add_argument("--realtime-factor", type=float, default=1.0, help="0: as fast as possible")
    sim.add_argument("--no-errors", action="store_true", help="turn every modelled error off")
    sim.add_argument("--cell", help="the work cell file (default: the one that ships)")
    sim.add_argument("--object", action="append",
                     help="an object-list line to place instead of the scene's draw "
                     "(repeatable; ycb:018_plum, 'box 0.04 0.05 0.1')")  # fmt: skip
    sim.set_defaults(func=_cmd_sim, sim_command=None)
    simsub = sim.add_subparsers(dest="sim_command")
    snap = simsub.add_parser("snapshot", help="render the scene to a PNG")
    snap.add_argument("--scene", default="grasp")
    snap.add_argument("--seed", type=int, default=0)
    snap.add_argument("--no-errors", action="store_true")
    snap.add_argument("--out", required=True, help="PNG to write")

    emu = sub.add_parser("emulate", help="the gripper's devices on ptys, without physics")
    emu.add_argument("--endpoints", required=True, help="JSON file to write the port paths to")
    emu.add_argument("--firmware", action="store_true", help="the real firmware in simavr")
    emu.set_defaults(func=_cmd_emulate)

    sen = bench_sub.add_parser("sensors", help="sensor stream end to end over a pty or a board")
    sen.add_argument("--firmware", action="store_true", help="the real firmware in simavr")
    sen.add_argument("--port", help="a real board's port instead of a simulated one")
    sen.add_argument("--seconds", type=float, default=10.0)
    sen.add_argument("--rate", type=int, default=1000)
    sen.add_argument("--json", help="write the result here")
    sen.set_defaults(func=_cmd_bench_sensors)

    bsim = bench_sub.add_parser("sim", help="physics steps/s of the cell, seconds per depth image")
    bsim.add_argument("--seconds", type=float, default=5.0)
    bsim.add_argument("--json", help="write the result here")
    bsim.set_defaults(func=_cmd_bench_sim)

    bmo = bench_sub.add_parser("motion", help="arm planning queries in the table + cage scene")
    bmo.add_argument("--queries", type=int, default=50)
    bmo.add_argument("--seed", type=int, default=0)
    bmo.add_argument("--planner", default="RRTConnect", help="OMPL planner name")
    bmo.add_argument("--json", help="write the result here")
    bmo.set_defaults(func=_cmd_bench_motion)

    srv = bench_sub.add_parser("servo", help="DYNAMIXEL control loop over the emulator")
    srv.add_argument("--rate", type=float, default=1000.0, help="target loop rate in Hz")
    srv.add_argument("--seconds", type=float, default=5.0)
    srv.add_argument("--json", help="write the result here")
    srv.set_defaults(func=_cmd_bench_servo)

    loop = bench_sub.add_parser("loop", help="physics loop and arm server overhead (bare KUKA)")
    loop.add_argument("--seconds", type=float, default=2.0, help="per measurement")
    loop.add_argument("--json", help="write the result here")
    loop.set_defaults(func=_cmd_bench_loop)

    bpl = bench_sub.add_parser("planner", help="seconds per grasp-planning query, one core")
    bpl.add_argument("--queries", type=int, default=10)
    bpl.add_argument("--seed", type=int, default=0)
    bpl.add_argument("--source", choices=("sim", "synthetic"), default="sim",
                     help="sim depth camera or synthetic")  # fmt: skip
    bpl.add_argument("--json", help="write the result here")
    bpl.set_defaults(func=_cmd_bench_planner)


def add_commands(sub: Any, bench_sub: Any) -> None:
    """Register demo, record, calibrate-sim and bench grasp on the `rpgrip` parsers
    (their machinery is imported when they run, so `rpgrip --help` stays light)."""
    _add_device_commands(sub, bench_sub)
    demo = sub.add_parser("demo", help="the whole pipeline on a few objects in the simulator")
    demo.add_argument("--objects", nargs="+", default=list(DEMO_OBJECTS),
                      help="object-list lines (ycb:011_banana, 'box 0.04 0.05 0.1')")  # fmt: skip
    _common(demo, "build/demo", poses=1, snapshots=6, ceiling=False)
    demo.set_defaults(func=_cmd_demo)

    rec = sub.add_parser("record", help="record the taught demonstrations in the simulator")
    rec.add_argument("--grasps", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 7, 8])
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--workers", type=int, default=2)
    rec.add_argument("--firmware", action="store_true")
    rec.add_argument("--work-dir", default="build/grasp", help="demos go to WORK_DIR/demos")
    rec.add_argument("--sensor-model", default="calibrate",
                     help="'calibrate', 'nominal', or a sensor-model JSON")  # fmt: skip
    _camera_option(rec)
    _add_backend_options(rec)
    rec.set_defaults(func=_cmd_record)

    cal = sub.add_parser("calibrate-sim", help="record a calibration session in the simulator "
                         "(trackers on the links) and fit the sensor model (eq. 2)")  # fmt: skip
    cal.add_argument("--out", required=True, help="sensor model JSON to write")
    cal.add_argument("--data", help="also keep the recording (.npz, as `rpgrip calibrate` reads)")
    cal.add_argument("--seed", type=int, default=0, help="the simulated gripper (sensor errors)")
    _add_backend_options(cal)
    cal.set_defaults(func=_cmd_calibrate_sim)

    bg = bench_sub.add_parser("grasp", help="the end-to-end experiment (paper Table 2)")
    bg.add_argument("--objects", default="test",
                    help="a set name (test, train, wide) or an object-list file")  # fmt: skip
    _common(bg, "build/bench/grasp", poses=3, snapshots=8, ceiling=True)
    bg.set_defaults(func=_cmd_bench_grasp)

    cmp_ = bench_sub.add_parser(
        "compare", help="two `bench grasp` reports of one seed: fingerprints and outcomes"
    )
    cmp_.add_argument("first")
    cmp_.add_argument("second")
    cmp_.set_defaults(func=_cmd_bench_compare)

    from rpgrip.sim.reconfigure_bench import add_parser as add_bench_reconfigure

    add_bench_reconfigure(bench_sub)
