"""The simulator's clock: `PhysicsLoop` steps pybullet in a thread.

Sim time vs wall time
---------------------
Simulation time is `steps * time_step`, advanced only by this loop; nothing in
the simulator reads the wall clock to decide what the physics does. The real-time
factor (RTF) only paces the loop against the wall clock: at RTF 1 one simulated
second takes one wall second, at RTF 4 a quarter, at RTF 0 the loop steps as fast
as it can. If the physics cannot keep up (the world is heavy, a camera renders),
the loop runs late and re-anchors its schedule after `max_lag` wall seconds
instead of racing to catch up, so the achieved factor drops below the asked one
(`stats()` says by how much); the simulation itself is the same either way.

Per-step callbacks (gripper physics, the arm server's tick, device emulators'
state snapshots) run in the loop's thread right after each step, in
registration order, with the loop's lock held and the new sim time: they read
the state the step produced and set commands for the next step. Device
emulators answer their hosts at once from the latest snapshot; they never wait
for the loop. Host code waits on conditions (a trajectory reported done, a
motor at its goal) with wall-clock timeouts, so it works at any RTF and on
hardware.

Any other thread that calls into the same pybullet client (a camera render,
spawning an object) does it inside `with loop.locked():`; the loop yields the
lock to such a waiter before its next step, so even at RTF 0 it cannot starve it.

Lockstep holds: `pause()` / `resume()` (or `start(paused=True)`) stop the
physics between two steps while the host thinks (captures, plans, chooses),
as PX4 SITL and Webots stop their worlds until the controller answers: the
world is then exactly as it was when the host last looked, whatever the host's
speed, so what it sees and decides repeats bit for bit. `paused` says so to the
endpoints, which keep answering (a deliberate hold is not a stall).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from types import TracebackType
from typing import Any

log = logging.getLogger(__name__)

StepCallback = Callable[[float], None]


class SimLoopError(RuntimeError):
    """A per-step callback raised; the loop stopped at that step (see __cause__)."""


class PhysicsLoop:
    """Steps a pybullet client at `real_time_factor` (0: as fast as possible).

    `step_fn` replaces `pybullet.stepSimulation` (for a world that steps several
    things); `configure=False` leaves the client's time step alone.
    """

    def __init__(
        self,
        client_id: int,
        *,
        time_step: float = 1.0 / 240.0,
        real_time_factor: float = 1.0,
        max_lag: float = 0.25,
        configure: bool = True,
        step_fn: Callable[[], Any] | None = None,
    ) -> None:
        if not time_step > 0:
            raise ValueError(f"time_step must be > 0, got {time_step}")
        if step_fn is None:
            import pybullet as p

            if configure:
                p.setTimeStep(time_step, physicsClientId=client_id)

            def step_fn() -> Any:
                return p.stepSimulation(physicsClientId=client_id)

        self.client_id = client_id
        self.time_step = float(time_step)
        self.max_lag = float(max_lag)
        self._step_fn = step_fn
        self._rtf = 0.0
        self._epoch = 0
        self.real_time_factor = real_time_factor
        self._lock = threading.RLock()
        self._fair = threading.Condition(threading.Lock())
        self._waiters = 0
        self._time_cond = threading.Condition(threading.Lock())
        self._time_waiters = 0
        self._callbacks: tuple[StepCallback, ...] = ()
        self._longest_step = (0.0, 0.0)  # wall s, at sim time s
        self._longest_gap = (0.0, 0.0)  # wall s between two steps, at sim time s
        self._last_step = (0.0, -1)  # when the last step ended (wall), in which epoch
        self._steps = 0
        self._stop = threading.Event()
        self._run_allowed = threading.Event()  # cleared while paused
        self._run_allowed.set()
        self._paused_since: float | None = None
        self._paused_wall = 0.0  # wall seconds held by pause(), left out of the factor
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self._late_resets = 0
        self._run_wall = 0.0  # finished runs
        self._run_steps = 0
        self._current: tuple[float, int] | None = None  # (wall, steps) at the running one's start

    # --- configuration --------------------------------------------------------
    @property
    def real_time_factor(self) -> float:
        return self._rtf

    @real_time_factor.setter
    def real_time_factor(self, value: float) -> None:
        if not (value >= 0 and value < float("inf")):
            raise ValueError(f"real_time_factor must be >= 0 and finite, got {value}")
        self._rtf = float(value)
        self._epoch += 1  # the loop re-anchors its schedule

    def add_callback(self, fn: StepCallback) -> None:
        """Call `fn(sim_time)` after every step (takes effect at the next step)."""
        self._callbacks = (*self._callbacks, fn)

    def remove_callback(self, fn: StepCallback) -> None:
        self._callbacks = tuple(c for c in self._callbacks if c is not fn)

    # --- time -----------------------------------------------------------------
    @property
    def steps(self) -> int:
        return self._steps

    @property
    def sim_time(self) -> float:
        """Seconds of simulated time so far (steps * time_step)."""
        return self._steps * self.time_step

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def paused(self) -> bool:
        """True while held by `pause()`: no step runs, on purpose."""
        return not self._run_allowed.is_set()

    def pause(self) -> None:
        """Hold the physics after the step in progress (until `resume()`)."""
        with self.locked():  # the step in progress ends first
            if self._run_allowed.is_set():
                self._paused_since = time.monotonic()
            self._run_allowed.clear()

    def resume(self) -> None:
        """Step again; the pacing re-anchors, so no catching up on the pause."""
        self._epoch += 1
        if not self._run_allowed.is_set() and self._paused_since is not None:
            self._paused_wall += time.monotonic() - self._paused_since
            self._paused_since = None
        self._run_allowed.set()

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Paused for the block (a no-op if it was paused already)."""
        was = self.paused
        self.pause()
        try:
            yield
        finally:
            if not was:
                self.resume()

    def wait_until(self, sim_time: float, timeout: float) -> bool:
        """Block until the simulation reaches `sim_time` or `timeout` wall seconds
        pass (or the loop stops); True if it got there."""
        deadline = time.monotonic() + timeout
        with self._time_cond:
            self._time_waiters += 1
            try:
                while self.sim_time < sim_time - 1e-12:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0 or not self.running:
                        return False
                    self._time_cond.wait(min(remaining, 0.1))
            finally:
                self._time_waiters -= 1
        return True

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the physics lock (no step runs meanwhile); fair against the loop."""
        with self._fair:
            self._waiters += 1
        try:
            self._lock.acquire()
        finally:
            with self._fair:
                self._waiters -= 1
                self._fair.notify_all()
        try:
            yield
        finally:
            self._lock.release()

    # --- stepping -------------------------------------------------------------
    def _one_step(self) -> None:
        """Caller holds the lock. Keeps the longest step (wall s, pybullet and the
        callbacks) and the longest wait between two steps not paused on purpose,
        with their sim times: either, at a second, stalls every device the
        simulator stands in for."""
        t0 = time.monotonic()
        if self._last_step[1] == self._epoch and t0 - self._last_step[0] > self._longest_gap[0]:
            self._longest_gap = (t0 - self._last_step[0], self.sim_time)
        self._step_fn()
        self._steps += 1
        t = self._steps * self.time_step
        for cb in self._callbacks:
            cb(t)
        end = time.monotonic()
        if end - t0 > self._longest_step[0]:
            self._longest_step = (end - t0, t)
        self._last_step = (end, self._epoch)

    def seconds_without_step(self) -> float:
        """Wall seconds since the last step while the loop runs, not paused on
        purpose (0 while paused, stopped or not yet stepped since a resume)."""
        last, epoch = self._last_step
        if epoch != self._epoch or not self.running or self.paused:
            return 0.0
        return time.monotonic() - last

    def step(self, n: int = 1) -> float:
        """Step `n` times in the caller's thread (only while the loop is not
        running); returns the sim time."""
        if self.running:
            raise RuntimeError("PhysicsLoop.step(): the loop thread is running; stop() it first")
        with self._lock:
            for _ in range(n):
                self._one_step()
            self._last_step = (0.0, -1)  # a caller's pace: no gaps to keep
        return self.sim_time

    def start(self, *, paused: bool = False) -> PhysicsLoop:
        """Start the loop's thread; `paused`: hold before the first step."""
        if self.running:
            raise RuntimeError("PhysicsLoop already running")
        self.error = None
        self._stop.clear()
        self._last_step = (0.0, -1)
        if paused:
            self._run_allowed.clear()
            self._paused_since = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="physics-loop", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        s0 = self._steps
        self._current = (t0, s0)
        epoch = -1
        anchor_wall, anchor_step = t0, s0
        try:
            while not self._stop.is_set():
                if not self._run_allowed.is_set():
                    self._run_allowed.wait(0.05)
                    continue
                if self._waiters:
                    with self._fair:
                        self._fair.wait_for(lambda: self._waiters == 0, timeout=0.1)
                with self._lock:
                    if not self._run_allowed.is_set():  # paused while we waited for the lock
                        continue
                    self._one_step()
                if self._time_waiters:
                    with self._time_cond:
                        self._time_cond.notify_all()
                rtf = self._rtf
                if rtf <= 0:
                    time.sleep(0)  # flat out: hand the GIL to the device threads each step
                    continue
                now = time.monotonic()
                if epoch != self._epoch:
                    epoch = self._epoch
                    anchor_wall, anchor_step = now, self._steps
                    continue
                due = anchor_wall + (self._steps - anchor_step) * self.time_step / rtf
                if now < due:
                    self._stop.wait(due - now)
                    continue
                # Late: the CPU cannot keep this pace. Still let the emulated devices
                # answer (their hosts time out on them) before stepping again.
                time.sleep(0)
                if now - due > self.max_lag:
                    self._late_resets += 1
                    anchor_wall, anchor_step = now, self._steps
        except BaseException as exc:
            log.exception("physics loop: a step callback failed at sim time %.4f", self.sim_time)
            self.error = exc
        finally:
            self._run_wall += time.monotonic() - t0
            self._run_steps += self._steps - s0
            self._current = None
            with self._time_cond:
                self._time_cond.notify_all()

    def stop(self, timeout: float = 5.0, *, raise_error: bool = True) -> None:
        """Stop after the current step and join the thread. Raises SimLoopError
        if a callback had failed (unless `raise_error` is False)."""
        self._stop.set()
        self._run_allowed.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
            if thread.is_alive():
                raise RuntimeError(f"physics loop did not stop within {timeout} s")
        self._thread = None
        if raise_error and self.error is not None:
            err, self.error = self.error, None
            raise SimLoopError(f"a step callback failed: {err!r}") from err

    def stats(self) -> dict[str, float]:
        """Steps, sim time, wall time the thread ran (less the pauses), steps/s and
        the achieved RTF (over all runs of the thread, the current one included)."""
        wall, steps = self._run_wall, self._run_steps
        current = self._current
        if current is not None:
            wall += time.monotonic() - current[0]
            steps += self._steps - current[1]
        paused = self._paused_wall
        if self._paused_since is not None:
            paused += time.monotonic() - self._paused_since
        wall = max(0.0, wall - paused)
        return {
            "steps": float(self._steps),
            "sim_time": self.sim_time,
            "run_wall_s": wall,
            "steps_per_s": steps / wall if wall > 0 else 0.0,
            "achieved_rtf": steps * self.time_step / wall if wall > 0 else 0.0,
            "late_resets": float(self._late_resets),
            "paused_wall_s": paused,
            "longest_step_s": self._longest_step[0],
            "longest_step_at_s": self._longest_step[1],
            "longest_gap_s": self._longest_gap[0],
            "longest_gap_at_s": self._longest_gap[1],
        }

    def __enter__(self) -> PhysicsLoop:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop(raise_error=exc is None)


class StallWatch:
    """While open, a thread that snapshots every thread's stack when `loop` has
    gone `threshold` wall seconds without a step it was not told to skip (paused
    or stopped): what kept the physics from running, for a trial's report. At
    most `keep` snapshots, one per stall."""

    def __init__(self, loop: PhysicsLoop, threshold: float = 0.5, keep: int = 3) -> None:
        self.loop = loop
        self.threshold = threshold
        self.keep = keep
        self.stalls: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stall-watch", daemon=True)

    def _run(self) -> None:
        import sys
        import traceback

        reported = False
        while not self._stop.wait(0.05) and len(self.stalls) < self.keep:
            idle = self.loop.seconds_without_step()
            if idle <= self.threshold:
                reported = False
                continue
            if reported:
                continue
            reported = True
            names = {t.ident: t.name for t in threading.enumerate()}
            lines = [f"no step for {idle:.2f} s at sim time {self.loop.sim_time:.3f} s"]
            for ident, frame in sys._current_frames().items():
                if ident == threading.get_ident():
                    continue
                lines.append(f"thread {names.get(ident, ident)}:")
                lines.extend(s.rstrip() for s in traceback.format_stack(frame)[-6:])
            self.stalls.append("\n".join(lines))

    def start(self) -> StallWatch:
        self._thread.start()
        return self

    def stop(self) -> list[str]:
        """Stop watching; the snapshots taken."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        return self.stalls

    def __enter__(self) -> StallWatch:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def bench_loop(seconds: float = 2.0, repeats: int = 3) -> dict[str, Any]:
    """Steps/s of a bare KUKA iiwa in DIRECT mode: raw `stepSimulation` in a
    plain loop, this loop at RTF 0 without callbacks, and with an idle arm server
    ticking (best of `repeats`, interleaved); plus the achieved factor at RTF 1.
    For `rpgrip bench loop`."""
    import pybullet as p

    from rpgrip.sim.arm_server import ArmServer, kuka_backend

    def raw() -> float:
        cid = int(p.connect(p.DIRECT))
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        kuka_backend(cid)
        p.setTimeStep(1 / 240, physicsClientId=cid)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(100):
                p.stepSimulation(physicsClientId=cid)
            n += 100
        rate = n / (time.perf_counter() - t0)
        p.disconnect(physicsClientId=cid)
        return rate

    def looped(rtf: float, with_server: bool) -> dict[str, float]:
        cid = int(p.connect(p.DIRECT))
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        backend = kuka_backend(cid)
        loop = PhysicsLoop(cid, real_time_factor=rtf)
        server = ArmServer(backend) if with_server else None
        if server is not None:
            loop.add_callback(server.tick)
        try:
            with loop:
                threading.Event().wait(seconds)
            return loop.stats()
        finally:
            if server is not None:
                server.close()
            p.disconnect(physicsClientId=cid)

    raws, bare, served = [], [], []
    for _ in range(repeats):
        raws.append(raw())
        bare.append(looped(0.0, False)["steps_per_s"])
        served.append(looped(0.0, True)["steps_per_s"])
    best_raw, best_bare, best_served = max(raws), max(bare), max(served)
    return {
        "seconds": seconds,
        "repeats": repeats,
        "time_step": 1 / 240,
        "raw_steps_per_s": best_raw,
        "loop_rtf0_steps_per_s": best_bare,
        "loop_rtf0_arm_server_steps_per_s": best_served,
        "loop_overhead_us_per_step": 1e6 / best_bare - 1e6 / best_raw,
        "arm_server_us_per_tick": 1e6 / best_served - 1e6 / best_bare,
        "all_runs": {"raw": raws, "loop": bare, "loop_arm_server": served},
        "loop_rtf1_arm_server": looped(1.0, True),
    }
