"""A scripted top-down grasp, as an operator would teach one, run through the
real wire: the arm over its endpoint, the gripper over its two ports.

The arm targets come from pybullet's IK on the simulator's own model (ground
truth, the script's privilege); the host's own kinematics and planning come
with the arm-motion issue. Success is judged by the simulator's ground truth:
the object's centre rises at least 10 cm and stays up for 2 s of sim time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from rpgrip.host.arm_driver import ArmDriver
from rpgrip.host.gripper import Gripper
from rpgrip.sim.judge import HOLD, judge_hold
from rpgrip.sim.simulator import Simulator, arm_joint_indices

PALM_DOWN = p.getQuaternionFromEuler([np.pi, 0.0, 0.0])


@dataclass
class GraspTrial:
    """What happened, stage by stage, judged by ground truth."""

    success: bool = False
    reason: str = ""
    verdict: dict[int, str] = field(default_factory=dict)
    rp_locked: dict[int, bool] = field(default_factory=dict)
    lifted: float = 0.0  # m, object centre rise at the end of the hold
    min_height_during_hold: float = 0.0
    h_c_error_deg: float = float("nan")  # worst sensed-joint estimate error at the grasp


def palm_ik(sim: Simulator, position: list[float]) -> np.ndarray:
    """Arm joints that put the palm at `position`, pointing down."""
    assert sim.world is not None and sim.robot is not None
    c = sim.world.client
    with sim.locked():
        sol = p.calculateInverseKinematics(
            sim.robot, sim.physics_link("palm"), position, PALM_DOWN,
            maxNumIterations=200, residualThreshold=1e-5, physicsClientId=c,
        )  # fmt: skip
    return np.array(sol[: len(arm_joint_indices(c, sim.robot))])


def move(arm: ArmDriver, q_goal: np.ndarray, duration: float) -> None:
    """A minimum-jerk joint move that must finish and track within 20 mrad."""
    q0 = arm.joint_state().q
    t = np.linspace(0.0, duration, 60)
    s = t / duration
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    report = arm.execute(arm.trajectory(t, q0 + np.outer(s, q_goal - q0)), timeout=duration * 4)
    if not report.finished or report.max_error > 0.02:
        raise RuntimeError(f"arm move failed: {report.status.name} {report.message}")


def top_grasp(
    sim: Simulator,
    arm: ArmDriver,
    gripper: Gripper,
    object_name: str,
    *,
    palm_height: float = 0.15,
    effort: float = 0.4,
    log: Callable[[str], None] = lambda _msg: None,
) -> GraspTrial:
    """Approach from above, close, verify the latches, lift 10 cm, hold 2 s."""
    from rpgrip.host.spec import SENSOR_JOINTS

    trial = GraspTrial()
    start = sim.object_centre(object_name)
    x, y = float(start[0]), float(start[1])
    log(f"object {object_name} at ({x:.3f}, {y:.3f}); approaching from above")
    move(arm, palm_ik(sim, [x, y, 0.30]), 2.0)
    for z in (0.22, 0.18, palm_height):
        move(arm, palm_ik(sim, [x, y, z]), 1.5)
    trial.verdict = gripper.close(effort=effort, timeout=6.0)
    trial.rp_locked = gripper.rp_locked
    js = gripper.joint_state()
    truth = sim.true_joint_angles()
    sensed = list(SENSOR_JOINTS)
    trial.h_c_error_deg = float(np.degrees(np.abs(js.h_c[sensed] - truth[sensed]).max()))
    log(f"closed: {trial.verdict}, RP latched {trial.rp_locked}, "
        f"sensed-joint estimate within {trial.h_c_error_deg:.1f} deg")  # fmt: skip
    if set(trial.verdict.values()) != {"stalled"}:
        trial.reason = "fingers did not stop on the object"
        return trial
    with gripper.holding():
        move(arm, palm_ik(sim, [x, y, palm_height + 0.12]), 2.0)
        outcome = judge_hold(sim, object_name, start)
    trial.lifted = outcome.lifted
    trial.min_height_during_hold = outcome.min_height_during_hold
    trial.success = outcome.success
    trial.reason = outcome.reason
    log(f"lifted {trial.lifted * 100:.1f} cm, lowest during the {HOLD:.0f} s hold "
        f"{trial.min_height_during_hold * 100:.1f} cm: {trial.reason}")  # fmt: skip
    return trial
