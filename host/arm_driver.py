"""The arm seam: `ArmDriver`, what any arm (simulated or real) plugs in as.

An arm driver knows its joints (names, limits), reads a fresh joint state and
executes a time-parameterised joint trajectory; planning (Pinocchio, OMPL,
Ruckig) happens above it and hands it a `JointTrajectory`. Nothing here knows
whether the arm is simulated.

Contract for every implementation:

- `joint_state()` asks the arm now and returns what it answers, or raises
  `CommTimeout` / `DeviceNotConnected`. It never hands back a cached state.
- `start(trajectory)` validates (limits, start state) and begins execution,
  returning at once; `wait(timeout)` blocks on a condition until the arm
  reports the trajectory done (succeeded, stopped or aborted) or `timeout`
  wall seconds pass (then returns None). `execute()` is both, and stops the arm
  if the timeout runs out. `stop()` halts the arm where it is and returns once
  the arm has taken the command.
- Times in a trajectory and in reports are seconds on the arm's own clock
  (simulation time in the simulator), timeouts are wall-clock seconds. Waits
  are conditions with timeouts, never sleeps sized for one speed, so host code
  runs the same at any simulator real-time factor and on hardware.

`SimArmDriver` (at the end) talks to an arm endpoint over a UNIX socket: the
simulator's (its `ArmServer`), or a real arm's bridge process that serves the
same wire protocol:

Wire protocol (version 1, `ARM_PROTOCOL_VERSION`)
-------------------------------------------------
UNIX stream socket; each message is one JSON object on one line (UTF-8, '\\n'
terminated, at most `MAX_MESSAGE_BYTES`). Each request carries an integer
`id` and an `op`; its reply carries the same `id`, `"ok": true|false`, and
`sim_time` (s, the latest tick). A client may pipeline requests on a connection;
replies come in order. Failures are typed replies:

    {"id": 7, "ok": false, "error": "TrajectoryRejected", "message": "..."}

with `error` one of `TrajectoryRejected` (bad or limit-breaking trajectory, or
it does not start where the arm is), `CommandRejected` (busy, unknown goal),
`Stalled` (the arm's state would be stale: in the simulator, the physics has
not stepped for `stall_after` wall s), `ProtocolError` (not JSON, unknown op, missing fields). Ops:

    {"op": "info"}   -> {"protocol": 1, "joint_names": [...], "limits": {"lower": [...],
                         "upper": [...], "velocity": [...], "effort": [...]},
                         "start_tolerance": rad, "path_tolerance": rad|null}
                        (limits: null stands for no limit)
    {"op": "state"}  -> {"q": [...], "dq": [...], "sim_time": s}
    {"op": "execute", "t": [N], "q": [[dof] x N], "dq": [[dof] x N] (optional),
     "path_tolerance": rad|null (optional; default the server's)}
                     -> {"goal": int}. `t` starts at 0 and increases strictly; the
                        trajectory starts at the next tick; its first sample must be within
                        `start_tolerance` of the arm; between samples it is a cubic
                        Hermite spline with `dq`, linear without. Checked as
                        `JointTrajectory` against the limits. Rejected while another goal
                        is active. Each tick's error is |q measured - q desired| at that
                        tick's sim time; over `path_tolerance` the goal ends "aborted".
    {"op": "goal", "goal": int, "wait": s (optional, <= 5)}
                     -> {"goal": int, "status": "pending"|"active"|"succeeded"|"stopped"|
                         "aborted", "report": null | {ExecutionReport.to_dict()}}
                        With `wait`, answers when the goal is done or after `wait`
                        wall seconds, whichever is first (a long poll).
    {"op": "stop"}   -> {"goal": int|null, "status": ...}: answered after the tick that
                        applied it: the active goal ends "stopped" and the arm holds where
                        it was at that tick. Without an active goal the arm holds where it is.

Times: `t`, `sim_time` and report durations are seconds of the arm's clock
(simulation seconds in the simulator); `wait` and `stall_after` are wall
seconds. A server never blocks the arm's control loop on a client.
"""

from __future__ import annotations

import abc
import bisect
import enum
import math
import time
from dataclasses import dataclass, replace
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rpgrip.host.errors import (
    CommandRejected,
    CommTimeout,
    DeviceNotConnected,
    ProtocolError,
    VersionMismatch,
)
from rpgrip.host.json_channel import JsonChannel, parse_endpoint

FloatArray = NDArray[np.float64]

ARM_PROTOCOL_VERSION = 1
"""Version of the arm endpoint's wire protocol (sim/arm_server.py)."""
ARM_LABEL = "arm endpoint"

_LIMIT_RTOL = 1e-6  # slack on limit checks, for values computed right at a limit
_POS_ATOL = 1e-9


class TrajectoryRejected(CommandRejected):
    """A trajectory is malformed (NaN, shape, times not increasing from 0) or
    breaks the arm's limits or start state. Fix the trajectory (re-plan from the
    current `joint_state()`); the arm did not move because of it."""


def _readonly(a: ArrayLike, name: str, shape: tuple[int, ...] | None = None) -> FloatArray:
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TrajectoryRejected(f"{name}: not an array of numbers ({exc})") from None
    if shape is not None and arr.shape != shape:
        raise TrajectoryRejected(f"{name}: shape {arr.shape}, expected {shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, in joint order: position [rad or m], |velocity|, |effort|.
    `inf` means no limit (a continuous joint, an unspecified velocity)."""

    lower: FloatArray
    upper: FloatArray
    velocity: FloatArray
    effort: FloatArray

    def __init__(
        self,
        lower: ArrayLike,
        upper: ArrayLike,
        velocity: ArrayLike | None = None,
        effort: ArrayLike | None = None,
    ) -> None:
        lo = _readonly(lower, "lower")
        n = lo.shape[0] if lo.ndim == 1 else -1
        if n < 1:
            raise ValueError(f"joint limits: lower must be a non-empty 1-D array, got {lo.shape}")
        hi = _readonly(upper, "upper", (n,))
        vel = _readonly(np.full(n, np.inf) if velocity is None else velocity, "velocity", (n,))
        eff = _readonly(np.full(n, np.inf) if effort is None else effort, "effort", (n,))
        for name, arr in (("lower", lo), ("upper", hi), ("velocity", vel), ("effort", eff)):
            if np.isnan(arr).any():
                raise ValueError(f"joint limits: NaN in {name}")
        if (lo > hi).any():
            raise ValueError(f"joint limits: lower > upper at joints {np.flatnonzero(lo > hi)}")
        if (vel <= 0).any() or (eff <= 0).any():
            raise ValueError("joint limits: velocity and effort limits must be > 0 (inf: none)")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "velocity", vel)
        object.__setattr__(self, "effort", eff)

    @property
    def dof(self) -> int:
        return int(self.lower.shape[0])

    def to_dict(self) -> dict[str, list[float | None]]:
        """JSON-safe (inf becomes None)."""

        def enc(a: FloatArray) -> list[float | None]:
            return [None if math.isinf(x) else float(x) for x in a]

        return {
            "lower": enc(self.lower),
            "upper": enc(self.upper),
            "velocity": enc(self.velocity),
            "effort": enc(self.effort),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> JointLimits:
        def dec(key: str, none: float) -> list[float]:
            return [none if x is None else float(x) for x in d[key]]

        return cls(
            dec("lower", -math.inf),
            dec("upper", math.inf),
            dec("velocity", math.inf),
            dec("effort", math.inf),
        )


class JointTrajectory:
    """A time-parameterised joint trajectory, validated on construction.

    `times` (N,) in seconds from the start of execution: finite, starting at 0,
    strictly increasing, N >= 2. `positions` (N, dof), finite. `velocities`
    (N, dof), optional: with them the path between samples is a cubic Hermite
    spline, without them it is piecewise linear. With `limits`, every position
    must lie within the position limits, and every given velocity and every
    segment's mean velocity within the velocity limits. Any violation raises
    `TrajectoryRejected` naming the sample and joint.
    """

    __slots__ = ("_coef", "limits", "positions", "times", "velocities")

    def __init__(
        self,
        times: ArrayLike,
        positions: ArrayLike,
        velocities: ArrayLike | None = None,
        *,
        limits: JointLimits | None = None,
    ) -> None:
        t = _readonly(times, "times")
        if t.ndim != 1 or t.shape[0] < 2:
            raise TrajectoryRejected(f"times: need a 1-D array of >= 2 samples, got {t.shape}")
        n = t.shape[0]
        q = _readonly(positions, "positions")
        if q.ndim != 2 or q.shape[0] != n or q.shape[1] < 1:
            raise TrajectoryRejected(f"positions: shape {q.shape}, expected ({n}, dof)")
        v = None if velocities is None else _readonly(velocities, "velocities", q.shape)
        if not np.isfinite(t).all():
            raise TrajectoryRejected(
                f"times: not finite at samples {np.flatnonzero(~np.isfinite(t))}"
            )
        for name, arr in (("positions", q), ("velocities", v)):
            if arr is not None and not np.isfinite(arr).all():
                bad = np.argwhere(~np.isfinite(arr))[0]
                raise TrajectoryRejected(f"{name}: not finite at sample {bad[0]}, joint {bad[1]}")
        if t[0] != 0.0:
            raise TrajectoryRejected(f"times: must start at 0 (execution start), got {t[0]}")
        steps = np.diff(t)
        if (steps <= 0).any():
            i = int(np.flatnonzero(steps <= 0)[0])
            raise TrajectoryRejected(
                f"times: not strictly increasing at sample {i + 1} ({t[i]} -> {t[i + 1]})"
            )
        self.times = t
        self.positions = q
        self.velocities = v
        self._coef: tuple[list[float], FloatArray] | None = None
        self.limits: JointLimits | None = None
        if limits is not None:
            self.check_limits(limits)
            self.limits = limits

    @property
    def dof(self) -> int:
        return int(self.positions.shape[1])

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def __len__(self) -> int:
        return int(self.times.shape[0])

    def __repr__(self) -> str:
        kind = "hermite" if self.velocities is not None else "linear"
        return (
            f"JointTrajectory({len(self)} samples, {self.dof} joints, "
            f"{self.duration:.3f} s, {kind})"
        )

    def check_limits(self, limits: JointLimits) -> None:
        """Raise TrajectoryRejected unless the trajectory fits `limits`."""
        if limits.dof != self.dof:
            raise TrajectoryRejected(f"trajectory has {self.dof} joints, the arm {limits.dof}")
        q = self.positions
        span = np.maximum(np.abs(limits.lower), np.abs(limits.upper))
        tol = _POS_ATOL + _LIMIT_RTOL * np.where(np.isfinite(span), span, 0.0)
        for label, bad in (
            ("below the lower", q < limits.lower - tol),
            ("above the upper", q > limits.upper + tol),
        ):
            if bad.any():
                i, j = np.argwhere(bad)[0]
                lim = limits.lower[j] if "lower" in label else limits.upper[j]
                raise TrajectoryRejected(
                    f"position {label} limit at sample {i}, joint {j}: {q[i, j]:.6g} vs {lim:.6g}"
                )
        vmax = limits.velocity * (1 + _LIMIT_RTOL)
        mean_v = np.diff(q, axis=0) / np.diff(self.times)[:, None]
        for label, vel in (("velocity", self.velocities), ("mean segment velocity", mean_v)):
            if vel is None:
                continue
            bad = np.abs(vel) > vmax
            if bad.any():
                i, j = np.argwhere(bad)[0]
                raise TrajectoryRejected(
                    f"{label} over the limit at sample {i}, joint {j}: "
                    f"|{vel[i, j]:.6g}| > {limits.velocity[j]:.6g}"
                )

    def _cubic(self) -> tuple[list[float], FloatArray]:
        """Per-segment coefficients (N-1, 4, dof) of q(u) = d + c u + b u^2 + a u^3,
        u = t - times[i], built on first use."""
        if self._coef is None:
            t, q, v = self.times, self.positions, self.velocities
            h = np.diff(t)[:, None]
            slope = np.diff(q, axis=0) / h
            if v is None:
                zero = np.zeros_like(slope)
                coef = np.stack([zero, zero, slope, q[:-1]], axis=1)
            else:
                v0, v1 = v[:-1], v[1:]
                b = (3 * slope - 2 * v0 - v1) / h
                a = (v0 + v1 - 2 * slope) / (h * h)
                coef = np.stack([a, b, v0, q[:-1]], axis=1)
            self._coef = (t.tolist(), coef)
        return self._coef

    def sample(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Desired (position, velocity) at time `t`; before 0 the first sample,
        after the end the last one (velocity zero unless given)."""
        if t >= self.times[-1]:
            v = self.velocities
            return self.positions[-1].copy(), (
                v[-1].copy() if v is not None else np.zeros(self.dof)
            )
        times, coef = self._cubic()
        t = max(t, 0.0)
        i = min(bisect.bisect_right(times, t) - 1, len(times) - 2)
        u = t - times[i]
        a, b, c, d = coef[i]
        return d + u * (c + u * (b + u * a)), c + u * (2 * b + 3 * u * a)


@dataclass(frozen=True)
class ArmState:
    """Joint positions and velocities as the arm read them at `timestamp`
    (seconds on the arm's clock: simulation time in the simulator)."""

    q: FloatArray
    dq: FloatArray
    timestamp: float


class ExecutionStatus(enum.Enum):
    SUCCEEDED = "succeeded"  # the trajectory ran to its end
    STOPPED = "stopped"  # stop() (or a new stop request) halted it
    ABORTED = "aborted"  # tracking error beyond the path tolerance: the arm holds
    TIMED_OUT = "timed_out"  # execute()'s wall-clock timeout ran out; it stopped the arm


@dataclass(frozen=True)
class ExecutionReport:
    """How a trajectory went. Errors are |measured - desired| joint positions at
    each control tick from start to end, in rad (m for prismatic joints)."""

    status: ExecutionStatus
    duration: float  # arm-clock seconds from the first to the last tick of the trajectory
    max_error: float  # largest joint error over all ticks and joints
    rms_error: float  # RMS over all ticks and joints
    final_error: float  # largest joint error at the last tick
    max_error_per_joint: tuple[float, ...] = ()
    samples: int = 0  # control ticks it ran for
    start_time: float = math.nan  # arm clock at the first tick
    message: str = ""

    @property
    def finished(self) -> bool:
        """The trajectory ran to its end (it was not stopped, aborted or timed out)."""
        return self.status is ExecutionStatus.SUCCEEDED

    def to_dict(self) -> dict[str, Any]:
        return {
            "status": self.status.value,
            "duration": self.duration,
            "max_error": self.max_error,
            "rms_error": self.rms_error,
            "final_error": self.final_error,
            "max_error_per_joint": list(self.max_error_per_joint),
            "samples": self.samples,
            "start_time": None if math.isnan(self.start_time) else self.start_time,
            "message": self.message,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ExecutionReport:
        return cls(
            status=ExecutionStatus(d["status"]),
            duration=float(d["duration"]),
            max_error=float(d["max_error"]),
            rms_error=float(d["rms_error"]),
            final_error=float(d["final_error"]),
            max_error_per_joint=tuple(float(x) for x in d.get("max_error_per_joint", ())),
            samples=int(d.get("samples", 0)),
            start_time=math.nan if d.get("start_time") is None else float(d["start_time"]),
            message=str(d.get("message", "")),
        )


class ArmDriver(abc.ABC):
    """The seam a real or simulated arm plugs into (see the module docstring)."""

    @property
    @abc.abstractmethod
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in the order of every array this driver takes or returns."""

    @property
    @abc.abstractmethod
    def limits(self) -> JointLimits:
        """The arm's joint limits, in `joint_names` order."""

    @abc.abstractmethod
    def joint_state(self) -> ArmState:
        """The arm's state now: CommTimeout / DeviceNotConnected, never stale data."""

    @abc.abstractmethod
    def start(self, trajectory: JointTrajectory) -> None:
        """Begin executing `trajectory` (its first sample must be the current
        position) and return at once. TrajectoryRejected if it breaks limits or
        does not start where the arm is; CommandRejected if one is running."""

    @abc.abstractmethod
    def wait(self, timeout: float) -> ExecutionReport | None:
        """Wait up to `timeout` wall seconds for the started trajectory to end;
        its report, or None if it is still running."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Halt the arm where it is; returns once the arm has taken the command.
        A running trajectory ends with status STOPPED."""

    def close(self) -> None:  # noqa: B027 - optional hook, not abstract
        """Release the connection (the arm keeps holding its position)."""

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def trajectory(
        self, times: ArrayLike, positions: ArrayLike, velocities: ArrayLike | None = None
    ) -> JointTrajectory:
        """A JointTrajectory checked against this arm's limits."""
        return JointTrajectory(times, positions, velocities, limits=self.limits)

    def execute(self, trajectory: JointTrajectory, timeout: float) -> ExecutionReport:
        """Start `trajectory` and wait for it, at most `timeout` wall seconds; past
        that the arm is stopped and the report says TIMED_OUT."""
        self.start(trajectory)
        report = self.wait(timeout)
        if report is not None:
            return report
        self.stop()
        report = self.wait(1.0)
        if report is None:
            raise CommTimeout("the arm took the stop but never reported the trajectory ended")
        if report.status is not ExecutionStatus.STOPPED:
            return report  # it ended on its own just before the stop
        return replace(
            report,
            status=ExecutionStatus.TIMED_OUT,
            message=f"not done within {timeout} s (wall clock); stopped",
        )

    def __enter__(self) -> ArmDriver:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --- the simulator's arm endpoint -------------------------------------------------


_REMOTE_ERRORS: dict[str, type[Exception]] = {
    "TrajectoryRejected": TrajectoryRejected,
    "CommandRejected": CommandRejected,
    "Stalled": CommTimeout,
    "ProtocolError": ProtocolError,
}


class SimArmDriver(ArmDriver):
    """ArmDriver for the simulator's arm endpoint ('unix:/path', from the
    endpoints JSON's `arm_endpoint`). `timeout` bounds each request (wall s).

    Two connections: one for commands and state, one for `wait()`'s long polls,
    so `stop()` and `joint_state()` from another thread never queue behind a wait.
    """

    def __init__(self, endpoint: str, *, timeout: float = 1.0, connect: bool = True) -> None:
        self.endpoint = endpoint
        self.path = parse_endpoint(endpoint)
        self.timeout = timeout
        self._cmd: JsonChannel | None = None
        self._waiter: JsonChannel | None = None
        self._names: tuple[str, ...] = ()
        self._limits: JointLimits | None = None
        self._goal: int | None = None
        self.info: dict[str, Any] = {}
        if connect:
            self.connect()

    def connect(self) -> SimArmDriver:
        """(Re)connect and read the arm's joints and limits."""
        self.close()
        self._cmd = JsonChannel.open(self.path, self.timeout, ARM_LABEL)
        self._waiter = JsonChannel.open(self.path, self.timeout, ARM_LABEL)
        try:
            info = self._request("info")
            if info.get("protocol") != ARM_PROTOCOL_VERSION:
                raise VersionMismatch(
                    f"arm endpoint speaks protocol {info.get('protocol')!r}, "
                    f"this SDK {ARM_PROTOCOL_VERSION}"
                )
            self._names = tuple(str(n) for n in info["joint_names"])
            self._limits = JointLimits.from_dict(info["limits"])
        except (KeyError, TypeError, ValueError) as exc:
            self.close()
            raise ProtocolError(f"arm endpoint: bad info reply ({exc!r})") from None
        except BaseException:
            self.close()
            raise
        self.info = info
        self._goal = None
        return self

    def close(self) -> None:
        for ch in (self._cmd, self._waiter):
            if ch is not None:
                ch.close()
        self._cmd = self._waiter = None

    @property
    def connected(self) -> bool:
        return self._cmd is not None and not self._cmd.broken

    def __enter__(self) -> SimArmDriver:
        return self

    def _request(
        self,
        op: str,
        *,
        channel: JsonChannel | None = None,
        timeout: float | None = None,
        **fields: Any,
    ) -> dict[str, Any]:
        ch = channel or self._cmd
        if ch is None:
            raise DeviceNotConnected(f"arm endpoint {self.endpoint}: not connected; connect()")
        reply = ch.request({"op": op, **fields}, self.timeout if timeout is None else timeout)
        if reply.get("ok") is True:
            return reply
        kind = str(reply.get("error", "ProtocolError"))
        message = str(reply.get("message", "no message"))
        raise _REMOTE_ERRORS.get(kind, ProtocolError)(f"arm endpoint: {message}")

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def limits(self) -> JointLimits:
        if self._limits is None:
            raise DeviceNotConnected(f"arm endpoint {self.endpoint}: not connected; connect()")
        return self._limits

    def joint_state(self) -> ArmState:
        reply = self._request("state")
        try:
            q = _readonly(reply["q"], "q", (self.dof,))
            dq = _readonly(reply["dq"], "dq", (self.dof,))
            return ArmState(q=q, dq=dq, timestamp=float(reply["sim_time"]))
        except (KeyError, TypeError, ValueError, TrajectoryRejected) as exc:
            raise ProtocolError(f"arm endpoint: bad state reply ({exc})") from None

    def start(self, trajectory: JointTrajectory) -> None:
        trajectory.check_limits(self.limits)
        msg: dict[str, Any] = {
            "t": trajectory.times.tolist(),
            "q": trajectory.positions.tolist(),
        }
        if trajectory.velocities is not None:
            msg["dq"] = trajectory.velocities.tolist()
        reply = self._request("execute", timeout=max(self.timeout, 5.0), **msg)
        self._goal = int(reply["goal"])

    def wait(self, timeout: float) -> ExecutionReport | None:
        if self._goal is None:
            raise CommandRejected("wait(): no trajectory was started on this driver")
        if self._waiter is None:
            raise DeviceNotConnected(f"arm endpoint {self.endpoint}: not connected; connect()")
        deadline = time.monotonic() + timeout
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            poll = min(remaining, 0.5)
            reply = self._request(
                "goal",
                channel=self._waiter,
                timeout=poll + self.timeout,
                goal=self._goal,
                wait=poll,
            )
            if reply.get("report") is not None:
                return ExecutionReport.from_dict(reply["report"])
            if remaining <= 0.0:
                return None

    def stop(self) -> None:
        self._request("stop")

    def _raw(self, op: str, **fields: Any) -> dict[str, Any]:
        """Send a request as given (tests use it to send what the SDK never would)."""
        return self._request(op, **fields)


__all__ = [
    "ARM_PROTOCOL_VERSION",
    "ArmDriver",
    "ArmState",
    "ExecutionReport",
    "ExecutionStatus",
    "JointLimits",
    "JointTrajectory",
    "SimArmDriver",
    "TrajectoryRejected",
    "parse_endpoint",
]
