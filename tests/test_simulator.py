"""The whole simulator behind its endpoints, driven by the unchanged host SDK."""

from __future__ import annotations

import numpy as np
import pytest
from rpgrip_process import rpgrip_endpoints

from rpgrip.host.arm_driver import SimArmDriver
from rpgrip.host.camera import SimCamera
from rpgrip.host.cell import default_cell
from rpgrip.host.endpoints import Endpoints
from rpgrip.host.gripper import Gripper
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import SENSOR_JOINTS
from rpgrip.host.status import print_status
from rpgrip.sim.simulator import (
    HOME_Q,
    HOST_BUS_LATENCY_MS,
    HOST_SENSOR_MAX_AGE_MS,
    SimOptions,
    Simulator,
)


@pytest.fixture(scope="module")
def sim():
    with Simulator(SimOptions(scene="workcell", real_time_factor=1.0)) as s:
        yield s


def test_host_reads_joint_states_that_match_the_physics(sim):
    ends = sim.endpoints
    with Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal()) as g:
        verdict = g.close(effort=0.4)  # the wait the command needs (Gripper.motion_timeout)
        assert set(verdict) == {0, 1, 2}
        truth = sim.true_joint_angles()
        js = g.joint_state()
        # Fingers moved: flexion joint 1 of every finger is well away from open.
        assert np.all(truth[[2, 6, 10]] > 0.3), truth
        # Sensed joints: within the sensor model's error (nominal model, sensor
        # gain 2% / offset 15 mV rms: a few degrees).
        err = np.abs(js.h_c[list(SENSOR_JOINTS)] - truth[list(SENSOR_JOINTS)])
        assert np.degrees(err).max() < 6.0, np.degrees(err)
        g.open(timeout=5.0)
        assert sim.true_joint_angles()[2] < truth[2] - 0.2


def test_arm_endpoint_reports_the_home_pose(sim):
    with SimArmDriver(sim.endpoints.arm_endpoint) as arm:
        state = arm.joint_state()
        assert np.allclose(state.q, HOME_Q, atol=0.02)


def test_snapshot_shows_something(sim, tmp_path):
    import matplotlib.image as mpimg

    path = sim.snapshot(tmp_path / "cell.png")
    image = mpimg.imread(path)
    assert image.shape[0] >= 400 and image.shape[1] >= 600
    assert np.std(image[..., :3]) > 0.05  # not a blank frame


def test_a_snapshot_holds_the_physics_while_it_renders(sim, tmp_path, monkeypatch):
    """A render takes a tenth of a second or more: held on purpose, it is not a
    stalled simulation to the endpoints; the physics steps again afterwards."""
    world = sim.world
    render, seen = world.snapshot, []

    def watched(*args, **kw):
        seen.append(sim.loop.paused)
        return render(*args, **kw)

    monkeypatch.setattr(world, "snapshot", watched)
    sim.snapshot(tmp_path / "held.png")
    assert seen == [True] and not sim.loop.paused
    assert (tmp_path / "held.png").stat().st_size > 0


def test_sim_process_serves_rpgrip_status(tmp_path):
    with rpgrip_endpoints("sim", tmp_path / "e.json") as ends:
        assert set(ends) == {"sensor_port", "servo_port", "arm_endpoint", "arm_kind",
                             "camera_kind", "camera_endpoint", "bus_latency_ms",
                             "sensor_max_age_ms"}  # fmt: skip
        loaded = Endpoints.load(tmp_path / "e.json")
        assert loaded.bus_latency_ms == HOST_BUS_LATENCY_MS
        assert loaded.sensor_max_age_ms == HOST_SENSOR_MAX_AGE_MS
        assert (loaded.arm_kind, loaded.camera_kind) == ("sim", "sim")
        # The camera over its endpoint: each capture a new image, world frame.
        with SimCamera(ends["camera_endpoint"]) as camera:
            first, second = camera.capture(), camera.capture()
        eye = np.asarray(default_cell().camera.eye)
        for shot in (first, second):
            assert shot.points.shape[1] == 3 and len(shot.points) > 10_000
            assert np.isfinite(shot.points).all()
            assert np.linalg.norm(shot.camera_position - eye) < 0.005  # the extrinsic error
            # most of what it sees is the table top (z = 0, tilted by the 1 degree error)
            assert np.median(np.abs(shot.points[:, 2])) < 0.02
        assert second.stamp >= first.stamp and second.received > first.received
        assert not np.array_equal(first.points, second.points)  # fresh depth noise
        assert print_status(ends["sensor_port"], ends["servo_port"], loaded.bus_latency_ms) == 0
        with SimArmDriver(ends["arm_endpoint"]) as arm:
            q0 = arm.joint_state().q
            t = np.linspace(0.0, 1.0, 20)
            q = q0 + np.outer(t, [0.1, -0.1, 0.1, 0.1, 0.0, -0.1, 0.2])
            report = arm.execute(arm.trajectory(t, q), timeout=10)
            assert report.finished and report.max_error < 3e-3, report


def _what_the_host_sees(seed: int) -> tuple[str, str, int]:
    """A trial's start: the arm parked at the capture pose, the physics held."""
    from rpgrip.planner.execution import CAPTURE_Q, capture_object_cloud
    from rpgrip.sim.grasp_experiment import fingerprint
    from rpgrip.sim.objects import parse_object_line

    options = SimOptions(scene="grasp", objects=[parse_object_line("ycb:014_lemon")],
                         seed=seed, home_q=tuple(CAPTURE_Q))  # fmt: skip
    sim = Simulator(options)
    sim.start(paused=True)
    try:
        name = sim.object_names()[0]
        pose = fingerprint(sim.object_pose(name))
        cloud = fingerprint(capture_object_cloud(sim.point_cloud()))
        held_steps = sim.loop.steps
        sim.resume()
        assert sim.loop.steps > held_steps
        return pose, cloud, held_steps
    finally:
        sim.stop()


def test_the_same_seed_sees_the_same_object_and_cloud_bit_for_bit():
    first, again, other = _what_the_host_sees(5), _what_the_host_sees(5), _what_the_host_sees(6)
    assert first == again
    assert first[2] == 0  # nothing stepped while the host looked
    assert other[0] != first[0] and other[1] != first[1]
