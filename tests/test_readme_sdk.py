"""The README's SDK example, run as written (in its own process) against
`rpgrip sim` and `rpgrip emulate` running as their own processes: the hand
closes (every tendon stalls, both RP joints latch, or `holding()` raises) and
opens again."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest
from rpgrip_process import rpgrip_endpoints

from rpgrip.host.gripper import Gripper
from rpgrip.host.sensor_model import SensorModel

README = Path(__file__).resolve().parents[1] / "README.md"
SDK_EXAMPLE = re.compile(r"^<!-- sdk-example\b[^>]*-->\n```python\n(.*?)^```$", re.S | re.M)


def sdk_example() -> str:
    """The fenced python block right after the README's `<!-- sdk-example -->` line."""
    blocks = SDK_EXAMPLE.findall(README.read_text())
    assert len(blocks) == 1, f"want one python block after a sdk-example marker: {len(blocks)}"
    return str(blocks[0])


def test_the_example_reads_the_endpoints_file():
    code = sdk_example()
    compile(code, "README.md", "exec")
    assert 'Gripper.from_endpoints("e.json"' in code


@pytest.mark.parametrize("command", ["sim", "emulate"])
def test_readme_sdk_example_closes_and_opens_the_hand(tmp_path, command):
    (tmp_path / "example.py").write_text(sdk_example())
    with rpgrip_endpoints(command, tmp_path / "e.json"):
        run = subprocess.run(
            [sys.executable, "example.py"],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        verdicts = [ast.literal_eval(line) for line in run.stdout.splitlines()
                    if line.startswith("{0: ")]  # fmt: skip
        assert len(verdicts) == 2, run.stdout
        closed, opened = verdicts
        # Closed: every tendon stalled (on the fingers' own stops: nothing in the
        # hand), and holding() found both RP joints latched or the run had failed.
        assert closed == {0: "stalled", 1: "stalled", 2: "stalled"}, run.stdout
        assert opened == {0: "reached", 1: "reached", 2: "reached"}, run.stdout
        # And it stays open: a second host sees every tendon back at open.
        with Gripper.from_endpoints(tmp_path / "e.json", sensor_model=SensorModel.nominal()) as g:
            state = g.tendons()
            assert all(abs(s.travel_m) < 1e-3 for s in state.values()), state
            assert g.rp_locked == {1: False, 2: False}
