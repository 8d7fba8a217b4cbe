"""What the benchmark's fork server (`rpgrip.sim.jobs`) imports once for all its
jobs: the libraries and the modules a trial, a recording, a ceiling placement
or a calibration uses. pybullet's build banner is kept off the run's output.
Nothing here may start a thread or open a pybullet client: jobs fork from it."""

from __future__ import annotations

import ctypes
import os


def _import_pybullet_quietly() -> None:
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    null = os.open(os.devnull, os.O_WRONLY)
    for fd in saved:
        os.dup2(null, fd)
    try:
        import pybullet  # noqa: F401
    finally:
        # What C buffered meanwhile goes to /dev/null now, or every forked job
        # would inherit it and print it when it exits.
        ctypes.CDLL(None).fflush(None)
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
        os.close(null)


_import_pybullet_quietly()

import matplotlib.image  # noqa: E402, F401  (snapshots' PNGs: ~1 s to import)
import numpy  # noqa: E402, F401
import pinocchio  # noqa: E402, F401

# Every module a job imports, lazily ones too: a job must run the code its run
# started with, not a file edited since (a run crashed on a half-edited
# sensor_board.py it imported late).
import rpgrip.host.camera  # noqa: E402
import rpgrip.host.motion  # noqa: E402
import rpgrip.host.workcell  # noqa: E402
import rpgrip.planner.execution  # noqa: E402
import rpgrip.planner.grasp_sequence  # noqa: E402
import rpgrip.planner.model  # noqa: E402
import rpgrip.planner.reconfiguration_executor  # noqa: E402
import rpgrip.planner.teaching  # noqa: E402
import rpgrip.sim.calibration_session  # noqa: E402
import rpgrip.sim.ceiling  # noqa: E402
import rpgrip.sim.devices.sensor_board  # noqa: E402
import rpgrip.sim.grasp_experiment  # noqa: E402
import rpgrip.sim.judge  # noqa: E402
import rpgrip.sim.loop  # noqa: E402
import rpgrip.sim.simavr_board  # noqa: E402
import rpgrip.sim.simulator  # noqa: E402
import rpgrip.sim.teaching  # noqa: E402, F401
