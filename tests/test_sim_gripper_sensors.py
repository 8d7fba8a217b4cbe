"""Joint angles -> sensor voltages: the nominal model, the named errors, the
master switch, and the real error of the host's linear model of joints 3, 4."""

from __future__ import annotations

import time

import numpy as np
import pybullet as p
import pytest

from rpgrip.host.sensor_board import SensorBoard, SensorConfig
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import (
    ADC_REF_MV,
    DEFAULT_SPEC,
    N_SENSORS,
    SENSOR_JOINTS,
    counts_from_millivolts,
    flexion_index,
)
from rpgrip.host.urdf import write_gripper_urdf
from rpgrip.sim.devices.sensor_board import SensorBoardEmulator
from rpgrip.sim.gripper_physics import GripperPhysics
from rpgrip.sim.sensors import NOISE_BLOCK_STEPS, JointSensors, SensorErrors

SPEC = DEFAULT_SPEC
DEG = np.pi / 180


def pose() -> np.ndarray:
    h = np.zeros(14)
    h[list(SENSOR_JOINTS)] = np.radians([10, 80, 30, -10, 60, 45, 100, 5])
    return h


def nominal_mv(h: np.ndarray) -> np.ndarray:
    return np.asarray(SPEC.sensor_zero_mv) + SPEC.sensor_mv_per_rad * h[list(SENSOR_JOINTS)]


def test_errors_off_gives_the_nominal_voltages():
    h = pose()
    sensors = JointSensors(lambda: h, errors=SensorErrors.off())
    assert np.allclose(sensors(0.0), nominal_mv(h))
    assert np.allclose(sensors(1.0), sensors(2.0))  # no noise
    assert len(sensors(0.0)) == N_SENSORS


def test_gain_and_offset_errors_are_fixed_per_seed_and_noise_has_its_rms():
    h = pose()
    errors = SensorErrors(noise_mv=3.0, gain_error=0.02, offset_error_mv=15.0, seed=4)
    a, b = JointSensors(lambda: h, errors=errors), JointSensors(lambda: h, errors=errors)
    other = JointSensors(lambda: h, errors=SensorErrors(seed=5))
    assert np.array_equal(a.ideal_mv(h), b.ideal_mv(h))  # the same sensors for a seed
    assert not np.allclose(a.ideal_mv(h), other.ideal_mv(h))
    deviation = a.ideal_mv(h) - nominal_mv(h)
    assert 1.0 < np.abs(deviation).max() < 150.0  # a few tens of mV, per channel
    assert np.abs(a.gain / SPEC.sensor_mv_per_rad - 1).max() < 0.1
    readings = np.array([a(t) for t in range(3000)])
    noise = readings - a.ideal_mv(h)
    assert noise.std(axis=0) == pytest.approx(np.full(N_SENSORS, 3.0), rel=0.1)
    assert np.abs(noise.mean(axis=0)).max() < 0.3


def test_output_saturates_at_the_rails():
    h = np.zeros(14)
    h[flexion_index(0, 1)] = -30 * DEG  # past joint 1's range: below its sensor's 0 V
    h[flexion_index(0, 2)] = -30 * DEG  # joint 2's own range: still inside the rails
    mv = JointSensors(lambda: h, errors=SensorErrors.off())(0.0)
    assert mv[SENSOR_JOINTS.index(flexion_index(0, 1))] == 0.0
    assert 0.0 < mv[SENSOR_JOINTS.index(flexion_index(0, 2))] < ADC_REF_MV
    assert all(0.0 <= v <= ADC_REF_MV for v in mv)


def test_the_board_emulator_reads_the_sensors():
    h = pose()
    sensors = JointSensors(lambda: h, errors=SensorErrors.off())
    expected = [counts_from_millivolts(v) for v in nominal_mv(h)]
    with SensorBoardEmulator(source=sensors) as emu, SensorBoard(emu.port) as board:
        board.configure(SensorConfig(rate_hz=200, cutoff_hz=0.0))
        board.start()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            sample = board.read(timeout=1.0)
            if list(sample.counts) == expected:
                break
        assert list(sample.counts) == expected


def test_the_linear_model_of_unsensed_joints_has_a_real_error(tmp_path):
    """Sensed joints come back to a count's accuracy through the nominal sensor
    model; joints 3, 4 (motor position through a linear model) do not, because
    the physics couples them non-linearly."""
    client = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=client)
        p.setTimeStep(1e-3, physicsClientId=client)
        urdf = str(write_gripper_urdf(tmp_path / "gripper.urdf"))
        body = p.loadURDF(urdf, useFixedBase=True, physicsClientId=client)
        physics = GripperPhysics(client, body)
        sensors = JointSensors.for_physics(physics, SensorErrors.off())
        for finger in range(3):
            physics.command_winding(finger, 9.0, 0.5)
        model = SensorModel.nominal()
        truth, estimate = [], []
        for i in range(1500):
            p.stepSimulation(physicsClientId=client)
            physics.step(1e-3)
            if i % 10 == 0:
                counts = np.array([counts_from_millivolts(v) for v in sensors(0.0)], dtype=float)
                motor = np.array(physics.snapshot.winding)
                truth.append(physics.true_joint_angles())
                estimate.append(model.estimate(counts, motor, np.zeros(3)))
        error = np.abs(np.array(estimate) - np.array(truth))
        sensed = list(SENSOR_JOINTS)
        unsensed = [flexion_index(m, j) for m in range(3) for j in (3, 4)]
        # Sensed ones within quantisation over the whole closing (joint 2's
        # sensors are mounted so its parallel phase stays inside the rails).
        assert error[:, sensed].max() < 0.3 * DEG
        assert error[:, unsensed].max() > 10 * DEG
    finally:
        p.disconnect(client)


def test_noise_driven_by_the_physics_steps_depends_on_sim_time_not_on_readings():
    h = pose()
    errors = SensorErrors(seed=3)
    a, b = JointSensors(lambda: h, errors=errors), JointSensors(lambda: h, errors=errors)
    a.next_reading()
    b.next_reading()
    first = a.voltages(h)
    assert np.array_equal(first, a.voltages(h))  # readings within a step agree
    assert np.array_equal(first, b.voltages(h))  # and repeat for the same seed
    for _ in range(3):  # b is read often, a once: after the same steps they agree
        b.voltages(h)
    a.next_reading()
    b.next_reading()
    assert np.array_equal(a.voltages(h), b.voltages(h))
    assert not np.array_equal(a.voltages(h), first)  # a new step, a new draw
    steps = []
    for _ in range(2000):
        a.next_reading()
        steps.append(a.voltages(h) - a.ideal_mv(h))
    assert np.std(steps) == pytest.approx(errors.noise_mv, rel=0.1)


def test_noise_drawn_in_blocks_is_the_one_draw_a_step_stream():
    """Across block boundaries, step k's noise is the k-th draw of 8 from the
    sensors' generator: drawing ahead changes no number."""
    h = pose()
    errors = SensorErrors(seed=5)
    sensors = JointSensors(lambda: h, errors=errors)
    reference = np.random.default_rng([errors.seed, 1])
    for _ in range(2 * NOISE_BLOCK_STEPS + 7):
        sensors.next_reading()
        want = np.clip(sensors.ideal_mv(h) + errors.noise_mv * reference.standard_normal(8),
                       0.0, ADC_REF_MV)  # fmt: skip
        assert np.array_equal(sensors.voltages(h), want)
