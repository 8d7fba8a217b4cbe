"""Run an `rpgrip` subcommand as its own process, as a user would, until SIGTERM."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path


@contextlib.contextmanager
def rpgrip_endpoints(
    command: str, endpoints: Path, timeout: float = 60.0, extra: Sequence[str] = ()
) -> Iterator[dict]:
    """Start `rpgrip COMMAND --endpoints FILE [EXTRA...]`, yield the endpoints once
    written, then SIGTERM it and assert it exited cleanly (its output in the message)."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rpgrip.host.cli",
            command,
            "--endpoints",
            str(endpoints),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + timeout
        while not endpoints.exists():
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            assert time.monotonic() < deadline, f"no endpoints file within {timeout} s"
            time.sleep(0.05)
        yield json.loads(endpoints.read_text())
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
