"""--firmware: the simulator with the real .elf in simavr as its sensor board.

Its own module, so no other simulator's physics thread shares the process."""

from __future__ import annotations

import numpy as np
import pytest

from rpgrip.host.gripper import Gripper
from rpgrip.host.sensor_model import SensorModel
from rpgrip.host.spec import SENSOR_JOINTS
from rpgrip.sim.simulator import SimOptions, Simulator


@pytest.mark.firmware
def test_firmware_in_the_loop_reads_the_physics():
    """--firmware: the real .elf in simavr is the sensor board of the simulator."""
    with Simulator(SimOptions(scene="empty", firmware=True)) as sim:
        ends = sim.endpoints
        with Gripper.from_endpoints(ends, sensor_model=SensorModel.nominal()) as g:
            g.close(effort=0.4)  # the wait the command needs (Gripper.motion_timeout)
            assert g.sensors.info is not None and g.sensors.info.fw_major == 1  # the firmware
            js = g.joint_state()
            truth = sim.true_joint_angles()
            err = np.abs(js.h_c[list(SENSOR_JOINTS)] - truth[list(SENSOR_JOINTS)])
            assert np.degrees(err).max() < 6.0, np.degrees(err)
