"""Every device of a cell, opened from one endpoints file.

    with WorkCell.open("e.json", sensor_model=SensorModel.load("sensor.json")) as cell:
        cell.arm        # Arm (planning + the driver), with the cell's obstacles
        cell.gripper    # Gripper on the two serial ports
        cell.camera     # DepthCamera, or None if the file names none (with
                        # camera_correction: its captures corrected, see
                        # rpgrip.host.camera_calibration)
        cell.cell       # the Cell (the file's `cell`, or the default one)

The endpoints file picks each backend (`arm_kind`, `camera_kind`); callers
never name a backend class, so the same script runs on `rpgrip sim` and on the
real cell.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from types import TracebackType
from typing import Any

from rpgrip.host.arm_driver import ArmDriver, SimArmDriver
from rpgrip.host.camera import DepthCamera, open_camera
from rpgrip.host.camera_calibration import CameraCorrection, CorrectedCamera
from rpgrip.host.cell import Cell, load_cell
from rpgrip.host.endpoints import Endpoints, EndpointsError
from rpgrip.host.gripper import Gripper
from rpgrip.host.motion import Arm
from rpgrip.host.sensor_model import SensorModel


def open_arm_driver(ends: Endpoints) -> ArmDriver:
    """The arm driver the endpoints name: "socket"/"sim", the arm wire protocol
    (`rpgrip.host.arm_driver`'s docstring) that the simulator and a real arm's
    bridge serve. A real arm without such a bridge implements `ArmDriver`
    (joint_names, limits, joint_state, start, wait, stop) and is passed to
    `WorkCell` directly."""
    if ends.arm_endpoint is None:
        raise EndpointsError("the endpoints name no arm (arm_endpoint)", "arm_endpoint")
    return SimArmDriver(ends.arm_endpoint)


class WorkCell:
    """The arm, the gripper, the camera and the cell data of one cell, connected."""

    def __init__(
        self,
        cell: Cell,
        arm: Arm,
        gripper: Gripper,
        camera: DepthCamera | None,
        stack: contextlib.ExitStack,
    ) -> None:
        self.cell, self.arm, self.gripper, self.camera = cell, arm, gripper, camera
        self._stack = stack

    @classmethod
    def open(
        cls,
        endpoints: str | Path | Endpoints,
        *,
        sensor_model: SensorModel | None = None,
        cell: Cell | None = None,
        camera: bool = True,
        camera_correction: CameraCorrection | None = None,
        **gripper_kwargs: Any,
    ) -> WorkCell:
        """Connect everything the endpoints name (`camera=False`: not the camera).
        `cell` overrides the file's cell; `camera_correction` (`rpgrip
        calibrate-camera`) corrects every capture of the camera."""
        ends = endpoints if isinstance(endpoints, Endpoints) else Endpoints.load(endpoints)
        the_cell = cell if cell is not None else load_cell(ends.cell)
        stack = contextlib.ExitStack()
        try:
            driver = stack.enter_context(open_arm_driver(ends))
            gripper = stack.enter_context(
                Gripper.from_endpoints(ends, sensor_model=sensor_model, **gripper_kwargs)
            )
            cam: DepthCamera | None = None
            if camera and ends.camera_kind is not None:
                cam = open_camera(ends.camera_kind, ends.camera_endpoint, the_cell)
                stack.callback(cam.close)
                if camera_correction is not None:
                    cam = CorrectedCamera(cam, camera_correction)
            arm = Arm(driver, obstacles=the_cell.obstacles())
        except BaseException:
            stack.close()
            raise
        return cls(the_cell, arm, gripper, cam, stack)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> WorkCell:
        return self

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


__all__ = ["WorkCell", "open_arm_driver"]
