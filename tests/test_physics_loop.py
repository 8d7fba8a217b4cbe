"""The physics loop keeps its longest step and its longest wait between steps
(wall seconds, with the sim time), so that a trial's stalled device can be traced
to a slow step or to a thread that kept the physics from running."""

from __future__ import annotations

import threading

from rpgrip.sim.loop import PhysicsLoop

SLOW_AT_STEP = 10
SLOW_S = 0.05
DT = 0.001


def test_the_slowest_step_and_the_longest_wait_are_kept():
    slow = threading.Event()
    steps = [0]

    def step() -> None:
        steps[0] += 1
        if steps[0] == SLOW_AT_STEP:
            slow.wait(SLOW_S)  # one slow physics step (a contact blow-up, say)

    loop = PhysicsLoop(-1, time_step=DT, real_time_factor=0.0, step_fn=step)
    with loop:
        assert loop.wait_until(20 * DT, timeout=30.0)
        with loop.locked():  # another thread keeps the physics from running
            threading.Event().wait(SLOW_S)
            held_at = loop.sim_time
        assert loop.wait_until(held_at + 20 * DT, timeout=30.0)
    stats = loop.stats()
    # Lower bounds only: a busy machine may stall the thread longer elsewhere.
    assert stats["longest_step_s"] >= SLOW_S
    assert stats["longest_gap_s"] >= SLOW_S
    assert 0.0 < stats["longest_step_at_s"] <= loop.sim_time
    assert 0.0 < stats["longest_gap_at_s"] <= loop.sim_time
