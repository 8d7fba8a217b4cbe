"""`rpgrip bench reconfigure`: seconds per stage of RP re-configuration.

    rpgrip bench reconfigure --json build/bench/reconfigure.json [--real-time-factor 3]

Starts the grasp scene's simulator (`Simulator(SimOptions(scene="grasp"))`),
connects the host as a grasp trial does (`grasp_experiment.connect_host`),
and runs a series of re-configurations (`reconfigure`), each from the arm at
`CAPTURE_Q` (where a trial's reconfiguration starts, after the capture). After
each one the hand closes (the latches lock at the nearest tooth) and the RP
angles are judged by ground truth: after the push (before locking), latched,
and the tooth the latch holds. Reported per reconfiguration: wall seconds per
stage (open, hover transit, approach, push, rollback, read-back; of which
planning), the total, the sensed and true angle errors, and the creep of an
RP joint the plan does not push (the largest true excursion from its start).
A benchmark, not a test: it measures and writes JSON.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

DEFAULT_SEQUENCE = ((60.0, 60.0), (30.0, 30.0), (0.0, 0.0), (60.0, 0.0))
STAGES = ("open", "plan", "hover", "approach", "push", "rollback", "read_back")
_KIND_STAGE = {"plan_to": "hover"}


class _Monitor:
    """Samples the true RP angles every `period` wall seconds in a thread."""

    def __init__(self, sim: Any, period: float = 0.01) -> None:
        self.sim = sim
        self.period = period
        self.samples: list[np.ndarray] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append(self.sim.true_joint_angles()[:2].copy())
            self._stop.wait(self.period)

    def __enter__(self) -> _Monitor:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _stage_seconds(report: Any) -> tuple[dict[str, float], dict[str, float]]:
    seconds = dict.fromkeys(STAGES, 0.0)
    planning = dict.fromkeys(STAGES, 0.0)
    for s in report.segments:
        stage = _KIND_STAGE.get(s.kind, s.kind)
        seconds[stage] = seconds.get(stage, 0.0) + s.seconds
        planning[stage] = planning.get(stage, 0.0) + getattr(s, "planning", 0.0)
    return seconds, planning


def bench_reconfigure(
    sequence: Sequence[tuple[float, float]] = DEFAULT_SEQUENCE,
    *,
    real_time_factor: float = 1.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Run the re-configurations in `sequence` (degrees, rp1 and rp2) from 0/0;
    the JSON-ready result (see the module docstring)."""
    import numpy as np

    from rpgrip.host.spec import DEG
    from rpgrip.planner.execution import CAPTURE_Q
    from rpgrip.planner.reconfiguration_executor import ReconfigurationFailed, reconfigure
    from rpgrip.sim.grasp_experiment import connect_host
    from rpgrip.sim.simulator import SimOptions, Simulator

    runs: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    options = SimOptions(scene="grasp", seed=seed, real_time_factor=real_time_factor)
    with Simulator(options) as sim, connect_host(sim, None) as (arm, gripper):
        assert sim.physics is not None and sim.loop is not None
        for target_deg in sequence:
            arm.move_to(np.asarray(CAPTURE_Q))
            start_truth = sim.true_joint_angles()[:2]
            target = np.radians(target_deg)
            error = ""
            with _Monitor(sim) as mon:
                try:
                    report = reconfigure(arm, gripper, target)
                except ReconfigurationFailed as exc:
                    if exc.report is None:
                        raise
                    report, error = exc.report, str(exc)
            pushed = sim.true_joint_angles()[:2]
            gripper.close(effort=0.4, timeout=6.0)
            t0 = sim.loop.sim_time
            sim.loop.wait_until(t0 + 1.0, timeout=20.0)
            locked = sim.true_joint_angles()[:2]
            teeth = [None if t is None else float(t) for t in sim.physics.snapshot.rp_tooth]
            latched = dict(gripper.rp_locked)
            planned = np.asarray(report.plan.target)
            moved = {int(name[2]) - 1 for name in report.plan.selected}
            series = np.array(mon.samples) if mon.samples else start_truth[None, :]
            creep = {
                f"rp{j + 1}": round(float(np.abs(series[:, j] - start_truth[j]).max() / DEG), 3)
                for j in range(2)
                if j not in moved
            }
            seconds, planning = _stage_seconds(report)
            run = {
                "from_deg": [round(float(v), 2) for v in np.degrees(start_truth)],
                "target_deg": list(target_deg),
                "selected": list(report.plan.selected),
                "ok": report.ok and not error,
                "error": error,
                "seconds": {k: round(v, 3) for k, v in seconds.items()},
                "planning_seconds": {k: round(v, 3) for k, v in planning.items()},
                "total_seconds": round(report.seconds, 3),
                "sensed_error_deg": [round(float(v), 3) for v in report.error_deg],
                "pushed_error_deg": [round(float(v), 3) for v in np.degrees(pushed - planned)],
                "latched_error_deg": [round(float(v), 3) for v in np.degrees(locked - planned)],
                "latched": {str(k): bool(v) for k, v in latched.items()},
                "tooth_at_target": [
                    t is not None and abs(t - float(p)) < 1e-9
                    for t, p in zip(teeth, planned, strict=True)
                ],
                "unpushed_creep_deg": creep,
                "segments": [
                    {
                        "kind": s.kind,
                        "trajectory": s.trajectory,
                        "lines": s.lines,
                        "seconds": round(s.seconds, 3),
                        "planning": round(getattr(s, "planning", 0.0), 3),
                    }
                    for s in report.segments
                ],
            }
            runs.append(run)
            print(
                f"{run['from_deg']} -> {list(target_deg)}: {report.seconds:.1f} s "
                + " ".join(f"{k} {v:.1f}" for k, v in seconds.items())
                + f" | pushed err {run['pushed_error_deg']} latched err "
                f"{run['latched_error_deg']} creep {creep}" + (f" FAILED {error}" if error else "")
            )
            gripper.open()
    n = max(1, len(runs))
    summary = {
        "mean_seconds": {k: round(sum(r["seconds"][k] for r in runs) / n, 3) for k in STAGES},
        "mean_planning_seconds": {
            k: round(sum(r["planning_seconds"][k] for r in runs) / n, 3) for k in STAGES
        },
        "mean_total_seconds": round(sum(r["total_seconds"] for r in runs) / n, 3),
        "max_abs_pushed_error_deg": max(
            (abs(e) for r in runs for e in r["pushed_error_deg"]), default=0.0
        ),
        "max_abs_latched_error_deg": max(
            (abs(e) for r in runs for e in r["latched_error_deg"]), default=0.0
        ),
        "all_ok": all(r["ok"] and all(r["tooth_at_target"]) for r in runs),
    }
    return {
        "real_time_factor": real_time_factor,
        "seed": seed,
        "sequence_deg": [list(t) for t in sequence],
        "runs": runs,
        "summary": summary,
        "wall_seconds": round(time.perf_counter() - t_all, 1),
    }


def _parse_sequence(text: str) -> list[tuple[float, float]]:
    out = []
    for item in text.split(","):
        a, _, b = item.strip().partition("/")
        out.append((float(a), float(b)))
    return out


def cmd_bench_reconfigure(args: argparse.Namespace) -> int:
    from rpgrip.host.files import write_json_atomic

    result = bench_reconfigure(
        _parse_sequence(args.sequence), real_time_factor=args.real_time_factor, seed=args.seed
    )
    s = result["summary"]
    print("mean seconds per stage: " + ", ".join(f"{k} {v:.2f}" for k, v in
                                                 s["mean_seconds"].items()))  # fmt: skip
    print(f"mean total {s['mean_total_seconds']:.2f} s; max |error| after the push "
          f"{s['max_abs_pushed_error_deg']:.2f} deg, latched {s['max_abs_latched_error_deg']:.2f}"
          f" deg; all ok: {s['all_ok']}")  # fmt: skip
    if args.json:
        write_json_atomic(args.json, result)
        print(f"JSON: {args.json}")
    return 0 if s["all_ok"] else 1


def add_parser(bench_sub: Any) -> None:
    p = bench_sub.add_parser("reconfigure", help="seconds per stage of RP re-configuration")
    p.add_argument("--sequence", default=",".join(f"{a:g}/{b:g}" for a, b in DEFAULT_SEQUENCE),
                   help="RP targets in degrees, rp1/rp2, comma-separated, from 0/0")  # fmt: skip
    p.add_argument("--real-time-factor", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0, help="the grasp scene's object placement")
    p.add_argument("--json", help="write the result here")
    p.set_defaults(func=cmd_bench_reconfigure)
