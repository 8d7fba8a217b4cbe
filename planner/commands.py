"""The planner's `rpgrip` subcommands: learn, plan, grasp, teach (the
`rpgrip.commands` entry point `planner`).

Added to `rpgrip` by `add_commands`; each imports its machinery
when run, so `rpgrip --help` stays instant. Bad input raises the planner's typed
errors, which `rpgrip` prints as one line and exits 2.
"""

from __future__ import annotations

import argparse
from typing import Any


def _report_json(rep: Any) -> dict[str, Any]:
    def fin(x: float) -> float | None:
        return float(x) if abs(float(x)) != float("inf") and x == x else None

    return {
        "features_seconds": rep.features_seconds,
        "query_seconds": rep.query_seconds,
        "stage_seconds": list(rep.seconds),
        "stage_samples": list(rep.samples),
        "stage_best": [fin(v) for v in rep.best],
        "seed_best": fin(rep.seed_best),
        "evaluations": rep.evaluations,
    }


def _cmd_learn(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rpgrip.planner.demonstration import Demonstration
    from rpgrip.planner.model import learn_model

    demos = [Demonstration.load(p) for p in args.demos]
    model, results = learn_model(
        demos,
        optimise=args.optimise,
        seed=args.seed,
        report_dir=args.report,
        files=[Path(p).name for p in args.demos],
        support_height=None if args.no_support else args.support_height,
        views=args.views,
    )
    out = model.save(args.out)
    links = sum(len(g.contacts.models) for g in model.grasps)
    how = "kinaesthetically optimised" if model.optimised else "estimated"
    print(f"grasp model written to {out}: {len(model.grasps)} grasps, {links} contact models, "
          f"from the {how} demonstrations")  # fmt: skip
    for r in results:
        mass = f"contact mass {r.mass_before:.3f} -> {r.mass_after:.3f}"
        coll = f"collision {r.total_collision_before:.3f} -> {r.total_collision_after:.3f}"
        print(f"  {r.name}: {mass}, {coll}")
    if args.report and results:
        print(f"kinaesthetic report written to {args.report}/kinaesthetic.json, .png")
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    import numpy as np

    from rpgrip.host.files import write_json_atomic
    from rpgrip.planner.grasp_optimisation import OptimisationReport
    from rpgrip.planner.model import GraspModel, candidates_to_json, plan_grasps
    from rpgrip.planner.pointcloud import load_cloud

    camera = args.camera
    if camera is None:
        from rpgrip.host.cell import default_cell

        camera = list(default_cell().camera.eye)
    model = GraspModel.load(args.model)
    cloud = load_cloud(args.cloud)
    rep = OptimisationReport()
    support = None
    if args.support_height is not None:
        # A horizontal support under the object: one point of its plane is enough.
        xy = np.median(np.asarray(cloud)[:, :2], axis=0)
        support = np.array([[xy[0], xy[1], args.support_height]])
    out = plan_grasps(
        model,
        cloud,
        camera=np.asarray(camera, dtype=np.float64),
        rng=np.random.default_rng(args.seed),
        top_k=args.top,
        report=rep,
        support=support,
    )
    result = {
        "kind": "rpgrip-grasp-candidates",
        "version": 1,
        "model": str(args.model),
        "cloud": str(args.cloud),
        "camera": [float(v) for v in camera],
        "seed": args.seed,
        "support_height": args.support_height,
        "report": _report_json(rep),
        "candidates": candidates_to_json(out),
    }
    write_json_atomic(args.out, result)
    best = out[0]
    print(f"{len(out)} grasps written to {args.out}; best: {best.name} "
          f"(log-likelihood {best.log_likelihood:.2f})")  # fmt: skip
    return 0


def _camera_correction(args: argparse.Namespace) -> Any:
    """The `--camera-correction` file's correction (rpgrip calibrate-camera), or None."""
    from rpgrip.host.camera_calibration import CameraCorrection

    return CameraCorrection.load(args.camera_correction) if args.camera_correction else None


def _cmd_grasp(args: argparse.Namespace) -> int:
    import numpy as np

    from rpgrip.host.files import print_and_write_json
    from rpgrip.host.sensor_model import SensorModel
    from rpgrip.host.workcell import WorkCell
    from rpgrip.planner.grasp_sequence import grasp_object
    from rpgrip.planner.model import GraspModel

    model = GraspModel.load(args.model)
    sensor = SensorModel.load(args.sensor_model) if args.sensor_model else None
    fix = _camera_correction(args)
    with WorkCell.open(args.endpoints, sensor_model=sensor, camera_correction=fix) as cell:
        if cell.camera is None:
            print("rpgrip grasp: the endpoints name no camera (camera_kind)")
            return 2
        attempt = grasp_object(cell.arm, cell.gripper, cell.camera, model, cell=cell.cell,
                               rng=np.random.default_rng(args.seed), top_k=args.top)  # fmt: skip
    result = attempt.to_dict()
    print_and_write_json(args.json, result)
    what = f"{attempt.grasp_name} (rank {attempt.rank})" if attempt.rank is not None else "-"
    if not attempt.lifted:
        print(f"grasp {what}: {attempt.reason}: {attempt.message}")
    elif attempt.holding:
        print(f"grasp {what}: lifted; fingers {attempt.held_by} still hold something")
    else:
        print(f"grasp {what}: lifted, but the fingers wound on through: nothing is held")
    return 0 if attempt.holding else 1


def _cmd_teach(args: argparse.Namespace) -> int:
    from rpgrip.host.sensor_model import SensorModel
    from rpgrip.host.workcell import WorkCell
    from rpgrip.planner.teaching import ConsoleOperator, teach

    rp = None
    if args.rp is not None:
        rp = (float(args.rp[0]), float(args.rp[1]))
    sensor = SensorModel.load(args.sensor_model) if args.sensor_model else None
    operator = ConsoleOperator(args.effort, args.travel, rp)
    fix = _camera_correction(args)
    with WorkCell.open(args.endpoints, sensor_model=sensor, camera_correction=fix) as cell:
        demo, record = teach(cell.arm, cell.gripper, cell.camera, operator, cell=cell.cell,
                             object_name=args.object)  # fmt: skip
        if not args.keep_closed:
            cell.gripper.open()
    if len(record.touching) < 2:
        print(f"rpgrip teach: the hand closed on nothing (fingers {record.verdict}: only "
              f"{record.touching or 'none'} stalled on something); {args.out} not written: "
              "place the open hand round the object and teach again")  # fmt: skip
        return 1
    out = demo.save(args.out)
    locked = all(record.rp_locked.values())
    print(f"demonstration written to {out}: {record.cloud_points} cloud points, fingers "
          f"{record.verdict}, RP latches {'locked' if locked else record.rp_locked}")  # fmt: skip
    return 0


def add_commands(sub: Any, bench_sub: Any) -> None:
    """Register learn and plan on `rpgrip`'s subparsers, planner on `rpgrip bench`'s."""
    learn = sub.add_parser("learn", help="learn a grasp model from demonstration files")
    learn.add_argument("demos", nargs="+", help="demonstration .npz files (one grasp each)")
    learn.add_argument("--out", required=True, help="grasp model .npz to write")
    learn.add_argument(
        "--optimise", action="store_true", help="kinaesthetic optimisation (eq. 8) of each demo"
    )
    learn.add_argument("--seed", type=int, default=0)
    learn.add_argument("--report", help="folder for the Fig. 10 report (JSON + PNG)")
    learn.add_argument(
        "--support-height", type=float, default=0.0, metavar="Z",
        help="world height (m) of the table the demonstrated objects stood on: each "
             "grasp keeps how deep its object sat between the fingers (default 0)",
    )  # fmt: skip
    learn.add_argument(
        "--no-support", action="store_true", help="learn no enclosure depth (no table known)"
    )
    learn.add_argument(
        "--views", type=int, default=None, metavar="N",
        help="learn from each demonstration's first N views only (1: the one view a test "
             "object is seen from); default: all",
    )  # fmt: skip
    learn.set_defaults(func=_cmd_learn)

    plan = sub.add_parser("plan", help="ranked grasps for a test object's point cloud")
    plan.add_argument("--model", required=True, help="grasp model .npz (rpgrip learn)")
    plan.add_argument("--cloud", required=True, help="the object's cloud, .ply or .pcd, world")
    plan.add_argument("--camera", type=float, nargs=3, default=None,
                      metavar=("X", "Y", "Z"),
                      help="camera position, world frame (default: the cell's camera)")  # fmt: skip
    plan.add_argument(
        "--support-height", type=float, default=None, metavar="Z",
        help="height (m, world z) of the table the object stands on: fingers keep out of "
        "it and the open hand's approach clears it (default: no support known)",
    )  # fmt: skip
    plan.add_argument("--top", type=int, default=10, help="how many grasps to keep")
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument("--out", required=True, help="JSON of the ranked grasps to write")
    plan.set_defaults(func=_cmd_plan)

    grasp = sub.add_parser(
        "grasp", help="capture, plan, reconfigure, approach, grip and lift, on any cell"
    )
    grasp.add_argument("--endpoints", required=True,
                       help="endpoints JSON (rpgrip sim --endpoints, or the hardware)")  # fmt: skip
    grasp.add_argument("--model", required=True, help="grasp model .npz (rpgrip learn)")
    grasp.add_argument("--sensor-model", help="sensor model JSON (rpgrip calibrate)")
    grasp.add_argument("--camera-correction",
                       help="camera correction JSON (rpgrip calibrate-camera)")  # fmt: skip
    grasp.add_argument("--top", type=int, default=10, help="ranked grasps to try for reach")
    grasp.add_argument("--seed", type=int, default=0)
    grasp.add_argument("--json", help="write the attempt (stages, timings, reason) here")
    grasp.set_defaults(func=_cmd_grasp)

    teach = sub.add_parser("teach", help="record a demonstration on a cell: you set the RP "
                           "joints and place the hand, rpgrip closes it and records")  # fmt: skip
    teach.add_argument("--endpoints", required=True, help="endpoints JSON with arm and camera")
    teach.add_argument("--out", required=True, help="demonstration .npz to write (rpgrip learn)")
    teach.add_argument("--effort", type=float, default=0.6,
                       help="the grip: this share of each tendon's current limit")  # fmt: skip
    teach.add_argument("--travel", type=float, default=1.0,
                       help="and this share of each tendon's travel")  # fmt: skip
    teach.add_argument("--rp", type=float, nargs=2, metavar=("RP1", "RP2"),
                       help="the RP setting (deg) to ask for")  # fmt: skip
    teach.add_argument("--object", default="", help="the training object's name")
    teach.add_argument("--sensor-model", help="sensor model JSON (rpgrip calibrate)")
    teach.add_argument("--camera-correction",
                       help="camera correction JSON (rpgrip calibrate-camera)")  # fmt: skip
    teach.add_argument("--keep-closed", action="store_true", help="do not open the hand after")
    teach.set_defaults(func=_cmd_teach)
