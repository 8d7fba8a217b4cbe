"""The simulator's arm endpoint: `ArmServer` and the pybullet arm behind it.

`ArmServer(backend)` listens on a UNIX socket (`endpoint`, 'unix:/path/arm.sock',
written to the endpoints JSON as `arm_endpoint`) and follows trajectories in
simulation time: the physics loop calls `server.tick(sim_time)` after every
step; the server reads the arm, compares it with the trajectory at that sim
time, and sets the position/velocity targets for the next step. Requests are
answered at once from the state of the latest tick, by per-connection threads
that never touch the physics engine. `PybulletArmBackend` is the arm in
pybullet (POSITION_CONTROL, forces from the URDF effort limits).

It serves the arm wire protocol that `rpgrip.host.arm_driver`'s docstring
specifies (`SimArmDriver` is its client).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Protocol

import numpy as np

from rpgrip.host.arm_driver import (
    ARM_PROTOCOL_VERSION,
    ExecutionReport,
    ExecutionStatus,
    FloatArray,
    JointLimits,
    JointTrajectory,
    TrajectoryRejected,
)
from rpgrip.host.errors import CommandRejected
from rpgrip.sim.json_server import JsonLineServer

log = logging.getLogger(__name__)

MAX_WAIT_S = 5.0
# Wall seconds without a physics step after which the server says the simulation
# stalled. The loop shares its process (and the GIL) with the host SDK: a trial's
# main thread importing a module late held it for 1.2 s on a loaded 2-core machine
# (a "device error" in ~1 trial in 10 at 1.0 s). A dead loop is still reported.
STALL_AFTER_S = 5.0
_DONE_EPS = 1e-9


class ArmBackend(Protocol):
    """What the server drives: an arm in some physics engine. Called only from
    the physics loop's thread (inside `tick`) or before the loop runs."""

    @property
    def joint_names(self) -> tuple[str, ...]: ...

    @property
    def limits(self) -> JointLimits: ...

    def read_state(self) -> tuple[FloatArray, FloatArray]:
        """Joint positions and velocities now."""
        ...

    def set_targets(self, q: FloatArray, dq: FloatArray) -> None:
        """Position and velocity targets for the next steps (held until replaced)."""
        ...


class _Stalled(Exception):
    pass


class _BadRequest(Exception):
    pass


@dataclass
class _Goal:
    goal_id: int
    trajectory: JointTrajectory
    path_tolerance: float | None
    status: str = "pending"
    start_time: float | None = None
    end_time: float = math.nan
    samples: int = 0
    sq_sum: float = 0.0
    max_error: float = 0.0
    max_per_joint: FloatArray = field(default_factory=lambda: np.zeros(0))
    final_error: float = math.nan
    message: str = ""
    report: ExecutionReport | None = None

    @property
    def done(self) -> bool:
        return self.report is not None

    def add_error(self, err: FloatArray) -> float:
        a = np.abs(err)
        worst = float(a.max())
        self.samples += 1
        self.sq_sum += float(np.dot(err, err))
        self.max_error = max(self.max_error, worst)
        self.max_per_joint = (
            a if self.max_per_joint.size == 0 else np.maximum(self.max_per_joint, a)
        )
        return worst

    def finish(
        self, status: ExecutionStatus, sim_time: float, final_error: float, msg: str
    ) -> None:
        dof = self.trajectory.dof
        start = sim_time if self.start_time is None else self.start_time
        self.status = status.value
        self.end_time = sim_time
        self.report = ExecutionReport(
            status=status,
            duration=sim_time - start,
            max_error=self.max_error,
            rms_error=math.sqrt(self.sq_sum / (self.samples * dof)) if self.samples else 0.0,
            final_error=final_error,
            max_error_per_joint=tuple(float(x) for x in self.max_per_joint),
            samples=self.samples,
            start_time=start,
            message=msg,
        )


class ArmServer(JsonLineServer):
    """The arm endpoint (see the module docstring for the protocol).

    Construct it before the physics loop starts (or while holding the loop's
    lock): it reads the arm once and makes it hold that position. Register
    `tick` as a per-step callback. `start_tolerance`: how far (rad, max over
    joints) a trajectory's first sample may be from the arm. `path_tolerance`:
    tracking error that aborts a trajectory (None: never). `stall_after`: wall
    seconds without a tick after which requests get `Stalled` instead of stale
    state (None: never); `held`: says the physics is paused on purpose (the
    loop's `paused`), when the last tick's state is the present one, not stale.
    """

    def __init__(
        self,
        backend: ArmBackend,
        *,
        path: str | None = None,
        start_tolerance: float = 0.05,
        path_tolerance: float | None = 0.2,
        stall_after: float | None = STALL_AFTER_S,
        held: Callable[[], bool] = lambda: False,
    ) -> None:
        self._backend = backend
        self._held = held
        self.joint_names = tuple(backend.joint_names)
        self.limits = backend.limits
        if len(self.joint_names) != self.limits.dof:
            raise ValueError("backend: joint_names and limits disagree on the joint count")
        self.start_tolerance = start_tolerance
        self.path_tolerance = path_tolerance
        self.stall_after = stall_after
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        q, dq = backend.read_state()
        self._q = np.asarray(q, dtype=np.float64).copy()
        self._dq = np.asarray(dq, dtype=np.float64).copy()
        self._sim_time = 0.0
        self._last_tick_wall = time.monotonic()
        self._ticks = 0
        self._ids = itertools.count(1)
        self._goal: _Goal | None = None
        self._goals: OrderedDict[int, _Goal] = OrderedDict()
        self._stop_requested = 0
        self._stop_applied = 0
        self._closed = False
        backend.set_targets(self._q.copy(), np.zeros_like(self._q))

        super().__init__("arm", path)

    @property
    def ticks(self) -> int:
        return self._ticks

    # --- the physics side -------------------------------------------------------
    def tick(self, sim_time: float) -> None:
        """One control tick, after the physics step that reached `sim_time`."""
        q_raw, dq_raw = self._backend.read_state()
        q = np.asarray(q_raw, dtype=np.float64)
        dq = np.asarray(dq_raw, dtype=np.float64)
        targets: tuple[FloatArray, FloatArray] | None = None
        with self._lock:
            self._q, self._dq, self._sim_time = q, dq, sim_time
            self._last_tick_wall = time.monotonic()
            self._ticks += 1
            stop = self._stop_applied < self._stop_requested
            g = self._goal
            if g is not None and not g.done:
                targets = self._follow(g, q, sim_time, stop)
                event = stop or g.done
            else:
                if stop:
                    targets = (q.copy(), np.zeros_like(q))
                event = stop
            self._stop_applied = self._stop_requested
            if event:  # wake waiters only when a goal ends or a stop lands, not every tick
                self._cond.notify_all()
        if targets is not None:
            self._backend.set_targets(*targets)

    def _follow(
        self, g: _Goal, q: FloatArray, sim_time: float, stop: bool
    ) -> tuple[FloatArray, FloatArray]:
        hold = (q.copy(), np.zeros_like(q))
        if stop:
            err = float(np.abs(q - g.trajectory.sample(self._tau(g, sim_time))[0]).max())
            g.finish(ExecutionStatus.STOPPED, sim_time, err, "stopped on request")
            return hold
        if g.start_time is None:
            g.start_time = sim_time
            g.status = "active"
        tau = sim_time - g.start_time
        qd, dqd = g.trajectory.sample(tau)
        worst = g.add_error(q - qd)
        if g.path_tolerance is not None and worst > g.path_tolerance:
            g.finish(
                ExecutionStatus.ABORTED,
                sim_time,
                worst,
                f"tracking error {worst:.4g} rad over the path tolerance {g.path_tolerance:.4g} "
                f"at t={tau:.4f} s; holding",
            )
            return hold
        if tau >= g.trajectory.duration - _DONE_EPS:
            g.finish(ExecutionStatus.SUCCEEDED, sim_time, worst, "done")
            return qd, np.zeros_like(qd)
        return qd, dqd

    @staticmethod
    def _tau(g: _Goal, sim_time: float) -> float:
        return 0.0 if g.start_time is None else sim_time - g.start_time

    # --- the socket side --------------------------------------------------------
    def _error(self, rid: Any, kind: str, message: str) -> dict[str, Any]:
        return {
            "id": rid,
            "ok": False,
            "error": kind,
            "message": message,
            "sim_time": self._sim_time,
        }

    def handle_line(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            return self._error(None, "ProtocolError", f"not JSON: {exc}")
        if not isinstance(req, dict):
            return self._error(None, "ProtocolError", "a request must be a JSON object")
        rid = req.get("id")
        try:
            op = req.get("op")
            handler = {
                "info": self._op_info,
                "state": self._op_state,
                "execute": self._op_execute,
                "goal": self._op_goal,
                "stop": self._op_stop,
            }.get(op if isinstance(op, str) else "")
            if handler is None:
                raise _BadRequest(f"unknown op {op!r}")
            body = handler(req)
        except TrajectoryRejected as exc:
            return self._error(rid, "TrajectoryRejected", str(exc))
        except CommandRejected as exc:
            return self._error(rid, "CommandRejected", str(exc))
        except _Stalled as exc:
            return self._error(rid, "Stalled", str(exc))
        except (_BadRequest, KeyError, TypeError, ValueError) as exc:
            return self._error(rid, "ProtocolError", f"bad request: {exc!r}")
        return {"id": rid, "ok": True, "sim_time": self._sim_time, **body}

    def _check_live(self) -> None:
        """Caller holds the lock."""
        if self.stall_after is not None and not self._held():
            idle = time.monotonic() - self._last_tick_wall
            if idle > self.stall_after:
                raise _Stalled(
                    f"the simulation has not stepped for {idle:.2f} s (wall): its arm state "
                    f"would be stale; is the physics loop running?"
                )

    def _op_info(self, req: dict[str, Any]) -> dict[str, Any]:
        return {
            "protocol": ARM_PROTOCOL_VERSION,
            "joint_names": list(self.joint_names),
            "limits": self.limits.to_dict(),
            "start_tolerance": self.start_tolerance,
            "path_tolerance": self.path_tolerance,
        }

    def _op_state(self, req: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            self._check_live()
            return {"q": self._q.tolist(), "dq": self._dq.tolist(), "sim_time": self._sim_time}

    def _op_execute(self, req: dict[str, Any]) -> dict[str, Any]:
        tol = req.get("path_tolerance", self.path_tolerance)
        if tol is not None and not (isinstance(tol, int | float) and tol > 0):
            raise TrajectoryRejected(f"path_tolerance must be > 0 or null, got {tol!r}")
        traj = JointTrajectory(req["t"], req["q"], req.get("dq"), limits=self.limits)
        with self._lock:
            self._check_live()
            if self._goal is not None and not self._goal.done:
                raise CommandRejected(
                    f"goal {self._goal.goal_id} is still executing: stop() or wait for it"
                )
            gap = np.abs(traj.positions[0] - self._q)
            if gap.max() > self.start_tolerance:
                j = int(gap.argmax())
                raise TrajectoryRejected(
                    f"trajectory starts {gap[j]:.4g} rad from the arm at joint {j} "
                    f"(start tolerance {self.start_tolerance}): plan from joint_state()"
                )
            goal = _Goal(next(self._ids), traj, None if tol is None else float(tol))
            self._goal = goal
            self._goals[goal.goal_id] = goal
            while len(self._goals) > 32:
                self._goals.popitem(last=False)
        return {"goal": goal.goal_id}

    def _goal_body(self, g: _Goal) -> dict[str, Any]:
        return {
            "goal": g.goal_id,
            "status": g.status,
            "report": None if g.report is None else g.report.to_dict(),
        }

    def _op_goal(self, req: dict[str, Any]) -> dict[str, Any]:
        gid = req["goal"]
        wait = float(req.get("wait", 0.0) or 0.0)
        if not math.isfinite(wait) or wait < 0:
            raise _BadRequest(f"wait must be a finite number >= 0, got {wait!r}")
        deadline = time.monotonic() + min(wait, MAX_WAIT_S)
        with self._lock:
            g = self._goals.get(gid) if isinstance(gid, int) else None
            if g is None:
                raise CommandRejected(f"unknown goal {gid!r}")
            while not g.done and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            if not g.done:
                self._check_live()
            return self._goal_body(g)

    def _op_stop(self, req: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            self._check_live()
            self._stop_requested += 1
            mine = self._stop_requested
            deadline = time.monotonic() + (self.stall_after or MAX_WAIT_S)
            while self._stop_applied < mine:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise _Stalled("the simulation did not step to apply the stop")
                self._cond.wait(remaining)
            g = self._goal
            if g is None:
                return {"goal": None, "status": None}
            return {"goal": g.goal_id, "status": g.status}

    # --- lifetime -----------------------------------------------------------------
    def close(self) -> None:
        """Stop listening and drop every client (they see DeviceNotConnected)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self.close_listener()

    def __enter__(self) -> ArmServer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --- pybullet -----------------------------------------------------------------------


class PybulletArmBackend:
    """An arm in pybullet under POSITION_CONTROL, with the URDF effort limits as
    motor forces (or `forces`). pybullet's position motor drives the velocity at
    the end of the step towards dq + kp (q - q_now) / dt, so a target set after
    the step that reached t, for time t, lands the arm on the trajectory at t + dt."""

    def __init__(
        self,
        client_id: int,
        body_id: int,
        joint_indices: Sequence[int],
        *,
        position_gain: float = 0.5,
        velocity_gain: float = 1.0,
        forces: Sequence[float] | None = None,
    ) -> None:
        import pybullet as p

        self._p = p
        self.client_id = client_id
        self.body_id = body_id
        self.joint_indices = [int(j) for j in joint_indices]
        names, lower, upper, vel, eff = [], [], [], [], []
        for j in self.joint_indices:
            info = p.getJointInfo(body_id, j, physicsClientId=client_id)
            if info[2] not in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
                raise ValueError(f"joint {j} ({info[1].decode()}) is not revolute or prismatic")
            names.append(info[1].decode())
            lo, hi = float(info[8]), float(info[9])
            if hi < lo:  # pybullet's way of saying "no limit"
                lo, hi = -math.inf, math.inf
            lower.append(lo)
            upper.append(hi)
            eff.append(float(info[10]) if info[10] > 0 else math.inf)
            vel.append(float(info[11]) if info[11] > 0 else math.inf)
        motor = list(forces) if forces is not None else eff
        if len(motor) != len(names) or not all(0 < f < math.inf for f in motor):
            raise ValueError(
                f"motor forces {motor}: need one finite force > 0 per joint "
                "(the URDF gives none for some joint: pass forces=)"
            )
        self._names = tuple(names)
        self._limits = JointLimits(lower, upper, vel, eff)
        self._forces = [float(f) for f in motor]
        self._kp = [float(position_gain)] * len(names)
        self._kd = [float(velocity_gain)] * len(names)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def limits(self) -> JointLimits:
        return self._limits

    def read_state(self) -> tuple[FloatArray, FloatArray]:
        states = self._p.getJointStates(
            self.body_id, self.joint_indices, physicsClientId=self.client_id
        )
        q = np.fromiter((s[0] for s in states), dtype=np.float64, count=len(states))
        dq = np.fromiter((s[1] for s in states), dtype=np.float64, count=len(states))
        return q, dq

    def set_targets(self, q: FloatArray, dq: FloatArray) -> None:
        self._p.setJointMotorControlArray(
            self.body_id,
            self.joint_indices,
            self._p.POSITION_CONTROL,
            targetPositions=q.tolist(),
            targetVelocities=dq.tolist(),
            forces=self._forces,
            positionGains=self._kp,
            velocityGains=self._kd,
            physicsClientId=self.client_id,
        )


KUKA_URDF = "kuka_iiwa/model.urdf"


def load_kuka(client_id: int, base_position: Sequence[float] = (0.0, 0.0, 0.0)) -> int:
    """pybullet_data's KUKA iiwa with a fixed base; returns its body id."""
    import pybullet as p
    import pybullet_data

    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client_id)
    return int(
        p.loadURDF(KUKA_URDF, list(base_position), useFixedBase=True, physicsClientId=client_id)
    )


def kuka_backend(client_id: int, **kwargs: Any) -> PybulletArmBackend:
    """The KUKA iiwa loaded into `client_id`, as an arm backend over its 7 joints."""
    import pybullet as p

    body = load_kuka(client_id)
    joints = [
        j
        for j in range(p.getNumJoints(body, physicsClientId=client_id))
        if p.getJointInfo(body, j, physicsClientId=client_id)[2] == p.JOINT_REVOLUTE
    ]
    return PybulletArmBackend(client_id, body, joints, **kwargs)
