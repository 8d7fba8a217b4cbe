"""RP joint re-configuration executed in the simulator, through the real wire:
the arm over SimArmDriver, the gripper over its two ports, the pushes planned
by `plan_reconfiguration` and run by `reconfigure`; judged by the simulator's
ground truth (`true_joint_angles`).

Tolerances, from the latch (`spec.rp`):
- after the push, before locking: within half a tooth pitch (2.5 deg) of the
  target, so the latch engages the target's tooth and no other;
- after closing (latched): within 0.5 deg of the target tooth, which is a
  multiple of the pitch (the latch's position motor holds the tooth);
- the sensed estimate (nominal sensor model, uncalibrated) agrees with the
  truth within twice the simulated sensor errors' rms (gain, zero, noise).

One simulator for the module (it is the start-up and the pybullet world that
cost); each test puts the RP joints at its start angles with the physics'
reset, the test's privilege, and connects afresh. The three cases take about
40-60 s of wall time on two cores (REAL_TIME_FACTOR).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from rpgrip.host.arm_driver import SimArmDriver
from rpgrip.host.arm_model import ArmModel
from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import Arm
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import DEG, N_JOINTS, GripperSpec
from rpgrip.planner.reconfiguration_executor import ReconfigurationReport, reconfigure
from rpgrip.sim.scenes import get_scene, scene_obstacles
from rpgrip.sim.sensors import SensorErrors
from rpgrip.sim.simulator import SimOptions, Simulator

SPEC = GripperSpec()
SCENE = "workcell"
BEFORE_LOCK = SPEC.rp.tooth_pitch / 2  # the latch then picks the target tooth
LOCKED = 0.5 * DEG  # the latch holds its tooth
# Above real time (the pushes are ~2x faster in wall time), but not flat out: the
# physics thread then sleeps between steps and the device emulators in the same
# process answer the servo bus in time on a loaded two-core machine (flat out,
# a ping at connect timed out under a load of 4).
REAL_TIME_FACTOR = 1.5


def sensed_tolerance(h: float) -> float:
    """Twice the rms of the simulated sensor errors at angle h (rad): gain
    error (relative), zero offset and noise (mV, through the sensor's slope)."""
    e = SensorErrors()
    mv = math.hypot(e.offset_error_mv, e.noise_mv) / SPEC.sensor_mv_per_rad
    return 2.0 * (e.gain_error * abs(h) + mv)


@pytest.fixture(scope="module")
def sim() -> Iterator[Simulator]:
    with Simulator(SimOptions(scene=SCENE, real_time_factor=REAL_TIME_FACTOR)) as s:
        yield s


@pytest.fixture(scope="module")
def arm_model() -> ArmModel:
    return ArmModel()


def _run(
    sim: Simulator,
    arm_model: ArmModel,
    start_deg: tuple[float, float],
    target_deg: tuple[float, float],
) -> ReconfigurationReport:
    """Start the RP joints at `start_deg`, reconfigure to `target_deg` from the
    sensed angles, close the hand, and check every stage by ground truth."""
    h = np.zeros(N_JOINTS)
    h[:2] = np.radians(start_deg)
    with sim.locked():
        assert sim.physics is not None
        sim.physics.reset(h)
    target = np.radians(target_deg)
    ends = sim.endpoints
    with (
        SimArmDriver(ends.arm_endpoint, timeout=5.0) as driver,
        Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal()) as gripper,
    ):
        arm = Arm(driver, model=arm_model, obstacles=scene_obstacles(get_scene(SCENE).elements))
        report = reconfigure(arm, gripper, target)
        print(f"\n{start_deg} -> {target_deg}: {report.summary()}")
        for s in report.segments:
            print(f"  {s.kind:9s} {s.trajectory:13s} {s.lines:2d} lines {s.seconds:5.2f} s")
        truth = sim.true_joint_angles()[:2]
        sensed = np.array([j.measured for j in report.joints])
        np.testing.assert_allclose(report.plan.target, target, atol=1e-9)
        for j in range(2):
            assert abs(truth[j] - target[j]) <= BEFORE_LOCK, (j, np.degrees(truth))
            assert abs(sensed[j] - truth[j]) <= sensed_tolerance(truth[j]), (j, sensed, truth)
        # Tension the tendons: the latches engage at the target teeth and hold them.
        verdict = gripper.close(effort=0.4, timeout=6.0)
        assert set(verdict.values()) <= {"stalled", "reached"}, verdict
        assert gripper.rp_locked == {1: True, 2: True}
        assert sim.physics is not None and sim.loop is not None
        assert sim.physics.rp_locked == {1: True, 2: True}
        t0 = sim.loop.sim_time
        assert sim.loop.wait_until(t0 + 1.0, timeout=20.0)
        locked = sim.true_joint_angles()[:2]
        pushed_deg, locked_deg = np.degrees(truth).round(2), np.degrees(locked).round(2)
        print(f"  truth after the push {pushed_deg}, latched {locked_deg}")
        np.testing.assert_allclose(locked, target, atol=LOCKED)
        teeth = sim.physics.snapshot.rp_tooth
        np.testing.assert_allclose([float(t) for t in teeth if t is not None], target, atol=1e-9)
        gripper.open()
    return report


def test_rp1_from_0_to_60_deg(sim: Simulator, arm_model: ArmModel) -> None:
    report = _run(sim, arm_model, (0.0, 0.0), (60.0, 0.0))
    assert report.plan.selected == ("rp1_increase",)
    assert report.ok and report.seconds < 60.0


def test_both_rp_joints_from_0_to_90_deg(sim: Simulator, arm_model: ArmModel) -> None:
    """Two pushes in one plan (Fig. 12); the first push must not move the other
    joint by more than half a tooth."""
    report = _run(sim, arm_model, (0.0, 0.0), (90.0, 90.0))
    assert set(report.plan.selected) == {"rp1_increase", "rp2_increase"}
    assert report.ok


def test_rp2_from_90_back_to_30_deg(sim: Simulator, arm_model: ArmModel) -> None:
    """A decrease, planned from the sensed angles (not from h_begin exactly:
    the push starts at f^int of what the sensors say)."""
    report = _run(sim, arm_model, (90.0, 90.0), (90.0, 30.0))
    assert report.plan.selected == ("rp2_decrease",)
    assert report.ok
