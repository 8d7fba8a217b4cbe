"""The `rpgrip` command: one entry point composing each package's subcommands.

This module holds the host's own (status, find-port, calibrate, flash, bench
decoder) and adds every package's through the `rpgrip.commands` entry points.
Subcommands import their machinery lazily, so `rpgrip --help` is instant and a
missing optional piece only fails the subcommand that needs it.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import Any

from rpgrip.host.files import print_and_write_json as _write_json

Handler = Callable[[argparse.Namespace], int]
AddCommands = Callable[[Any, Any], None]
# Each package adds its subcommands through this entry-point group (pyproject's
# [project.entry-points."rpgrip.commands"]): the planner's (learn, plan) and the
# simulator's (sim, emulate, demo, record, bench grasp, ...). The host knows no
# package above it, as a HAL does not know its simulator.
COMMANDS_GROUP = "rpgrip.commands"


def _package_commands() -> list[AddCommands]:
    """Every installed package's `add_commands(sub, bench_sub)`, in name order."""
    from importlib.metadata import entry_points

    found = sorted(entry_points(group=COMMANDS_GROUP), key=lambda e: e.name)
    return [e.load() for e in found]


def _cmd_bench_decoder(args: argparse.Namespace) -> int:
    from rpgrip.protocol.bench import bench_decoder

    _write_json(args.json, bench_decoder(frames=args.frames))
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    from rpgrip.host.status import print_status

    return print_status(
        sensor_port=args.sensor_port,
        servo_port=args.servo_port,
        servo_latency_ms=args.servo_latency_ms,
    )


def _cmd_find_port(args: argparse.Namespace) -> int:
    from rpgrip.host.ports import print_ports

    return print_ports()


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from rpgrip.host.calibration import calibrate_file

    fit = calibrate_file(args.data, args.out)
    print(f"sensor model written to {args.out}")
    for line in fit:
        print("  " + line)
    return 0


def _cmd_calibrate_camera(args: argparse.Namespace) -> int:
    from rpgrip.host.camera_calibration import calibrate_camera
    from rpgrip.host.sensor_model import SensorModel
    from rpgrip.host.workcell import WorkCell

    sensor = SensorModel.load(args.sensor_model) if args.sensor_model else None
    with WorkCell.open(args.endpoints, sensor_model=sensor) as cell:
        if cell.camera is None:
            print("rpgrip calibrate-camera: the endpoints name no camera (camera_kind)")
            return 2
        fix = calibrate_camera(cell.arm, cell.gripper, cell.camera, cell.cell)
    fix.save(args.out)
    print(f"camera correction written to {args.out}: the camera was {fix.shift * 1e3:.1f} mm and "
          f"{math.degrees(fix.turn):.2f} deg off; the seen hand fits its model to "
          f"{fix.rms * 1e3:.2f} mm rms ({fix.poses} poses, {fix.points} points)")  # fmt: skip
    return 0


def _cmd_cell(args: argparse.Namespace) -> int:
    from rpgrip.host.cell import Cell, default_cell

    if args.check:
        cell = Cell.load(args.check)
        print(f"{args.check}: cell {cell.name!r}, elements {', '.join(cell.elements)}, "
              f"{len(cell.obstacles())} fixed bodies")  # fmt: skip
        return 0
    print(f"the default cell written to {default_cell().save(args.out)}: edit it for your cell")
    return 0


def _cmd_flash(args: argparse.Namespace) -> int:
    import shutil
    import subprocess

    if shutil.which("avrdude") is None:
        print("avrdude not found: apt-get install avrdude (or run `make flash`)", file=sys.stderr)
        return 2
    cmd = ["avrdude", "-patmega328p", "-carduino", f"-P{args.port}", f"-b{args.baud}", "-D",
           f"-Uflash:w:{args.hex}:i"]  # fmt: skip
    print(" ".join(cmd))
    return subprocess.call(cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rpgrip", description="RP-joint gripper: SDK, simulator and grasp planner"
    )
    sub = parser.add_subparsers(dest="command", required=True)

    status = sub.add_parser("status", help="check a sensor board and servo bus")
    status.add_argument("--sensor-port", help="serial port of the sensor board")
    status.add_argument("--servo-port", help="serial port of the DYNAMIXEL bus")
    status.add_argument(
        "--servo-latency-ms",
        type=float,
        help="answer latency to allow the servos (default: the adapter's own; an emulated "
        "bus gives its bus_latency_ms in its endpoints file)",
    )
    status.set_defaults(func=_cmd_status)

    find = sub.add_parser("find-port", help="list serial ports and what is likely on them")
    find.set_defaults(func=_cmd_find_port)

    cal = sub.add_parser("calibrate", help="fit the sensor model (eq. 1, 2) to recorded data")
    cal.add_argument("data", help=".npz with counts (N,8), motor (N,3) and reference (N,14) "
                     "or palm_tracker (N,4,4) + tracker_f<m>_l<k> (N,4,4)")  # fmt: skip
    cal.add_argument("--out", required=True, help="sensor model JSON to write")
    cal.set_defaults(func=_cmd_calibrate)

    cam = sub.add_parser("calibrate-camera", help="check the depth camera's extrinsics "
                         "against the arm (the open hand seen at a few poses)")  # fmt: skip
    cam.add_argument("--endpoints", required=True, help="endpoints JSON with arm and camera")
    cam.add_argument("--sensor-model", help="sensor model JSON (rpgrip calibrate)")
    cam.add_argument("--out", required=True, help="camera correction JSON to write "
                     "(rpgrip grasp / teach --camera-correction)")  # fmt: skip
    cam.set_defaults(func=_cmd_calibrate_camera)

    cell = sub.add_parser("cell", help="write the default work cell file, or check one")
    how = cell.add_mutually_exclusive_group(required=True)
    how.add_argument("--out", help="write the default cell here (to edit for your cell)")
    how.add_argument("--check", help="validate a cell file (the bad field is named)")
    cell.set_defaults(func=_cmd_cell)

    flash = sub.add_parser("flash", help="flash the sensor-board firmware with avrdude")
    flash.add_argument("--port", required=True)
    flash.add_argument("--baud", type=int, default=115200, help="57600: old Nano bootloader")
    flash.add_argument("--hex", default="build/firmware/rpgrip_sensor_board.hex")
    flash.set_defaults(func=_cmd_flash)

    bench = sub.add_parser("bench", help="measure; writes JSON")
    bsub = bench.add_subparsers(dest="bench", required=True)

    dec = bsub.add_parser("decoder", help="Python frame decoder throughput")
    dec.add_argument("--frames", type=int, default=200_000)
    dec.add_argument("--json", help="write the result here")
    dec.set_defaults(func=_cmd_bench_decoder)

    for add_commands in _package_commands():
        add_commands(sub, bsub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    func: Handler = args.func
    try:
        return func(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        from rpgrip.host.errors import RpgripError

        if isinstance(exc, RpgripError):
            print(f"rpgrip: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
