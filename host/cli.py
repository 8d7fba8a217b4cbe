"""The `rpgrip` command: one entry point, one subcommand per job.

Subcommands import their machinery lazily, so `rpgrip --help` is instant and a
missing optional piece only fails the subcommand that needs it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any

from rpgrip.planner.commands import add_commands as add_planner_commands
from rpgrip.sim.commands import add_commands as add_experiment_commands

Handler = Callable[[argparse.Namespace], int]


def _write_json(path: str | None, result: dict[str, Any]) -> None:
    """Print the result and, if asked, write it atomically to a file."""
    print(json.dumps(result, indent=2, sort_keys=True))
    if path:
        from rpgrip.host.files import write_json_atomic

        write_json_atomic(path, result)


def _cmd_bench_decoder(args: argparse.Namespace) -> int:
    from rpgrip.protocol.bench import bench_decoder

    _write_json(args.json, bench_decoder(frames=args.frames))
    return 0


def _cmd_bench_sensors(args: argparse.Namespace) -> int:
    from rpgrip.host.sensor_bench import bench_sensors

    result = bench_sensors(
        seconds=args.seconds, rate_hz=args.rate, firmware=args.firmware, port=args.port
    )
    _write_json(args.json, result)
    return 0 if result["passed"] else 1


def _cmd_bench_servo(args: argparse.Namespace) -> int:
    from rpgrip.host.dynamixel.bench import bench_servo

    _write_json(args.json, bench_servo(rate_hz=args.rate, seconds=args.seconds))
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    from rpgrip.host.status import print_status

    return print_status(sensor_port=args.sensor_port, servo_port=args.servo_port)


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
    from rpgrip.host.motion_bench import bench_motion

    _write_json(args.json, bench_motion(args.queries, seed=args.seed, planner=args.planner))
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from rpgrip.sim.simulator import bench_sim

    _write_json(args.json, bench_sim(seconds=args.seconds))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rpgrip", description="RP-joint gripper: SDK, simulator and grasp planner"
    )
    sub = parser.add_subparsers(dest="command", required=True)

    status = sub.add_parser("status", help="check a sensor board and servo bus")
    status.add_argument("--sensor-port", help="serial port of the sensor board")
    status.add_argument("--servo-port", help="serial port of the DYNAMIXEL bus")
    status.set_defaults(func=_cmd_status)

    find = sub.add_parser("find-port", help="list serial ports and what is likely on them")
    find.set_defaults(func=_cmd_find_port)

    sim = sub.add_parser("sim", help="the pybullet work cell behind the device endpoints")
    sim.add_argument("--endpoints", help="JSON file for sensor_port, servo_port, arm_endpoint")
    sim.add_argument("--scene", default="workcell", help="scene name (rpgrip.sim.scenes)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--gui", action="store_true", help="open the pybullet GUI")
    sim.add_argument("--firmware", action="store_true", help="the real firmware in simavr")
    sim.add_argument("--realtime-factor", type=float, default=1.0, help="0: as fast as possible")
    sim.add_argument("--no-errors", action="store_true", help="turn every modelled error off")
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

    cal = sub.add_parser("calibrate", help="fit the sensor model (eq. 1, 2) to recorded data")
    cal.add_argument("data", help=".npz with counts (N,8), motor (N,3) and reference (N,14) "
                     "or palm_tracker (N,4,4) + tracker_f<m>_l<k> (N,4,4)")  # fmt: skip
    cal.add_argument("--out", required=True, help="sensor model JSON to write")
    cal.set_defaults(func=_cmd_calibrate)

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

    sen = bsub.add_parser("sensors", help="sensor stream end to end over a pty or a board")
    sen.add_argument("--firmware", action="store_true", help="the real firmware in simavr")
    sen.add_argument("--port", help="a real board's port instead of a simulated one")
    sen.add_argument("--seconds", type=float, default=10.0)
    sen.add_argument("--rate", type=int, default=1000)
    sen.add_argument("--json", help="write the result here")
    sen.set_defaults(func=_cmd_bench_sensors)

    bsim = bsub.add_parser("sim", help="physics steps/s of the cell, seconds per depth image")
    bsim.add_argument("--seconds", type=float, default=5.0)
    bsim.add_argument("--json", help="write the result here")
    bsim.set_defaults(func=_cmd_bench_sim)

    bmo = bsub.add_parser("motion", help="arm planning queries in the table + cage scene")
    bmo.add_argument("--queries", type=int, default=50)
    bmo.add_argument("--seed", type=int, default=0)
    bmo.add_argument("--planner", default="RRTConnect", help="OMPL planner name")
    bmo.add_argument("--json", help="write the result here")
    bmo.set_defaults(func=_cmd_bench_motion)

    srv = bsub.add_parser("servo", help="DYNAMIXEL control loop over the emulator")
    srv.add_argument("--rate", type=float, default=1000.0, help="target loop rate in Hz")
    srv.add_argument("--seconds", type=float, default=5.0)
    srv.add_argument("--json", help="write the result here")
    srv.set_defaults(func=_cmd_bench_servo)

    loop = bsub.add_parser("loop", help="physics loop and arm server overhead (bare KUKA)")
    loop.add_argument("--seconds", type=float, default=2.0, help="per measurement")
    loop.add_argument("--json", help="write the result here")
    loop.set_defaults(func=_cmd_bench_loop)

    add_planner_commands(sub, bsub)
    add_experiment_commands(sub, bsub)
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
