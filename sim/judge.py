"""Judging a grasp by the simulator's ground truth, never by the planner.

A grasp holds when, after the host lifted the object (`execution.lifted`),
the object's centre of mass stays at least `LIFT - TOLERANCE` above where it
started for `HOLD` seconds of simulated time, sampled eight times. A lift that
ends lower is 'dropped' when the object is back near the table, 'slipped'
otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import Arm
from rpgrip.planner.execution import LIFT_HEIGHT, lifted
from rpgrip.sim.simulator import Simulator

LIFT = 0.10  # m, what counts as lifted
TOLERANCE = 0.005  # m
HOLD = 2.0  # s of sim time
HOLD_SAMPLES = 8


@dataclass
class HoldOutcome:
    success: bool = False
    reason: str = ""
    lifted: float = 0.0  # m, object centre rise at the end of the hold
    min_height_during_hold: float = 0.0  # m
    heights: list[float] = field(default_factory=list)


def judge_hold(sim: Simulator, object_name: str, start: np.ndarray) -> HoldOutcome:
    """Sample the object's true rise above `start` (its centre before the lift)
    HOLD_SAMPLES times over HOLD s of sim time, while the caller holds it up."""
    assert sim.loop is not None
    out = HoldOutcome()
    t0 = sim.loop.sim_time
    for k in range(1, HOLD_SAMPLES + 1):
        sim.loop.wait_until(t0 + HOLD * k / HOLD_SAMPLES, timeout=30.0)
        out.heights.append(float(sim.object_centre(object_name)[2] - start[2]))
    out.lifted = out.heights[-1]
    out.min_height_during_hold = float(np.min(out.heights))
    out.success = out.min_height_during_hold >= LIFT - TOLERANCE
    if out.success:
        out.reason = "held"
    elif out.lifted < 0.02:
        out.reason = "dropped"
    else:
        out.reason = "slipped"
    return out


def lift_and_hold(
    sim: Simulator, arm: Arm, gripper: Gripper, object_name: str, height: float = LIFT_HEIGHT
) -> HoldOutcome:
    """Lift with the host SDK, hold, and judge by the object's true height."""
    start = sim.object_centre(object_name)
    with lifted(arm, gripper, height):
        return judge_hold(sim, object_name, start)
