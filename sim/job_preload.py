"""What the benchmark's fork server (`rpgrip.sim.jobs`) imports once for all its
jobs: the libraries and the modules a trial, a recording, a ceiling placement
or a calibration uses. pybullet's build banner is kept off the run's output.
Nothing here may start a thread or open a pybullet client: jobs fork from it."""

from __future__ import annotations

import ctypes
import os


def _import_pybullet_quietly() -> None:
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        import pybullet  # noqa: F401
    finally:
        # The banner sits in C's stdout buffer: flush it here, or every forked
        # job would inherit it and print it when it exits.
        ctypes.CDLL(None).fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


_import_pybullet_quietly()

import numpy  # noqa: E402, F401
import pinocchio  # noqa: E402, F401

import rpgrip.host.motion  # noqa: E402
import rpgrip.planner.execution  # noqa: E402
import rpgrip.planner.model  # noqa: E402
import rpgrip.planner.reconfigure  # noqa: E402
import rpgrip.sim.judge  # noqa: E402
import rpgrip.sim.simulator  # noqa: E402
import rpgrip.sim.teaching  # noqa: E402, F401
