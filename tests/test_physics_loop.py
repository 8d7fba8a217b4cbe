"""The physics loop keeps its longest step and its longest wait between steps
(wall seconds, with the sim time), so that a trial's stalled device can be traced
to a slow step or to a thread that kept the physics from running."""

from __future__ import annotations

import threading

from rpgrip.sim.loop import PhysicsLoop, StallWatch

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


def test_a_stall_is_caught_with_the_stack_of_the_thread_that_caused_it():
    """A thread that holds the physics lock past the threshold shows up in the
    snapshot, by name and by the function it was in."""
    loop = PhysicsLoop(-1, time_step=DT, real_time_factor=0.0, step_fn=lambda: None)
    released = threading.Event()

    def hog_the_physics() -> None:
        with loop.locked():
            released.wait(30.0)

    with loop, StallWatch(loop, threshold=0.05) as watch:
        assert loop.wait_until(10 * DT, timeout=30.0)
        hog = threading.Thread(target=hog_the_physics, name="hog")
        hog.start()
        try:
            deadline = threading.Event()
            for _ in range(600):  # up to 30 s on a busy machine, ends on the first snapshot
                if watch.stalls:
                    break
                deadline.wait(0.05)
        finally:
            released.set()
            hog.join()
    assert watch.stalls, "no stall seen in 30 s"
    assert "thread hog:" in watch.stalls[0] and "hog_the_physics" in watch.stalls[0]
