"""Settings every test shares."""

from __future__ import annotations

import sys


def pytest_configure() -> None:
    # The emulated devices answer from threads of the test process, beside host code
    # that busy-polls its port (dynamixel-sdk reads with a zero timeout): hand the GIL
    # over every 0.5 ms, not Python's 5 ms, as the simulator does, so that an answer
    # is not held past a servo-bus timeout on a loaded 2-core machine.
    sys.setswitchinterval(5e-4)
