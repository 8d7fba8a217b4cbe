"""The arm seam without physics: trajectory validation and sampling, report and
limit round trips, and SimArmDriver against sockets that misbehave."""

from __future__ import annotations

import json
import math
import os
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from rpgrip.host.arm_driver import (
    ExecutionReport,
    ExecutionStatus,
    JointLimits,
    JointTrajectory,
    SimArmDriver,
    TrajectoryRejected,
    parse_endpoint,
)
from rpgrip.host.errors import CommandRejected, CommTimeout, DeviceNotConnected, ProtocolError

LIMITS = JointLimits(lower=[-1.0, -2.0], upper=[1.0, 2.0], velocity=[1.0, 2.0], effort=[5, 5])


def test_trajectory_accepts_a_good_one_and_is_read_only():
    traj = JointTrajectory([0.0, 0.5, 1.0], [[0, 0], [0.2, 0.5], [0.4, 1.0]], limits=LIMITS)
    assert len(traj) == 3 and traj.dof == 2 and traj.duration == 1.0
    with pytest.raises(ValueError):
        traj.positions[0, 0] = 1.0


@pytest.mark.parametrize(
    ("times", "positions", "velocities", "needle"),
    [
        ([0.0, math.nan], [[0, 0], [0, 0]], None, "times: not finite"),
        ([0.0, 1.0], [[0, 0], [math.nan, 0]], None, "positions: not finite at sample 1"),
        ([0.0, 1.0], [[0, 0], [0, 0]], [[0, 0], [math.inf, 0]], "velocities: not finite"),
        ([0.0, 1.0, 0.5], [[0, 0]] * 3, None, "not strictly increasing at sample 2"),
        ([0.0, 1.0, 1.0], [[0, 0]] * 3, None, "not strictly increasing"),
        ([0.1, 1.0], [[0, 0]] * 2, None, "must start at 0"),
        ([0.0], [[0, 0]], None, ">= 2 samples"),
        ([0.0, 1.0], [[0, 0], [0, 0], [0, 0]], None, "positions: shape"),
        ([0.0, 1.0], [[0, 0]] * 2, [[0, 0]], "velocities: shape"),
        ([0.0, 1.0], [[0, "a"]] * 2, None, "not an array of numbers"),
        ([0.0, 1.0], [[0, 0], [1.5, 0]], None, "above the upper limit at sample 1, joint 0"),
        ([0.0, 1.0], [[0, 0], [0, -2.1]], None, "below the lower limit at sample 1, joint 1"),
        ([0.0, 0.1], [[0, 0], [0.5, 0]], None, "mean segment velocity over the limit"),
        ([0.0, 1.0], [[0, 0], [0.1, 0]], [[0, 0], [0, 2.5]], "velocity over the limit"),
        ([0.0, 1.0], [[0, 0, 0]] * 2, None, "trajectory has 3 joints, the arm 2"),
    ],
)
def test_trajectory_rejects_bad_input(times, positions, velocities, needle):
    with pytest.raises(TrajectoryRejected, match=needle):
        JointTrajectory(times, positions, velocities, limits=LIMITS)


def test_limit_check_allows_values_right_at_the_limit():
    JointTrajectory([0.0, 1.0], [[0.0, 0.0], [1.0 + 1e-12, 2.0]], limits=LIMITS)


def test_linear_sampling_hits_knots_and_interpolates():
    traj = JointTrajectory([0.0, 1.0, 3.0], [[0.0], [1.0], [0.0]])
    q, dq = traj.sample(0.5)
    assert q[0] == pytest.approx(0.5) and dq[0] == pytest.approx(1.0)
    q, dq = traj.sample(2.0)
    assert q[0] == pytest.approx(0.5) and dq[0] == pytest.approx(-0.5)
    assert traj.sample(1.0)[0][0] == pytest.approx(1.0)
    q, dq = traj.sample(10.0)
    assert q[0] == 0.0 and dq[0] == 0.0
    assert traj.sample(-1.0)[0][0] == 0.0


def test_hermite_sampling_reproduces_a_cubic():
    def f(t):
        return 0.3 * t**3 - t**2 + 0.5 * t

    def df(t):
        return 0.9 * t**2 - 2 * t + 0.5

    knots = np.array([0.0, 0.7, 2.0])
    traj = JointTrajectory(knots, f(knots)[:, None], df(knots)[:, None])
    for t in np.linspace(0, 2, 23):
        q, dq = traj.sample(float(t))
        assert q[0] == pytest.approx(f(t), abs=1e-12)
        assert dq[0] == pytest.approx(df(t), abs=1e-12)


def test_limits_and_reports_round_trip_through_json():
    lim = JointLimits([-math.inf, -1], [math.inf, 1])
    back = JointLimits.from_dict(json.loads(json.dumps(lim.to_dict(), allow_nan=False)))
    assert np.array_equal(back.lower, lim.lower) and np.array_equal(back.velocity, lim.velocity)
    rep = ExecutionReport(ExecutionStatus.STOPPED, 1.0, 0.1, 0.05, 0.02, (0.1, 0.0), 240, 3.0, "x")
    assert ExecutionReport.from_dict(json.loads(json.dumps(rep.to_dict()))) == rep
    assert not rep.finished
    with pytest.raises(ValueError, match="lower > upper"):
        JointLimits([1.0], [0.0])
    with pytest.raises(ValueError, match="NaN"):
        JointLimits([math.nan], [0.0])


def test_endpoint_strings():
    assert parse_endpoint("unix:/tmp/x/arm.sock") == "/tmp/x/arm.sock"
    for bad in ("/tmp/arm.sock", "tcp:localhost:1", "unix:"):
        with pytest.raises(ValueError):
            parse_endpoint(bad)


# --- SimArmDriver against scripted sockets -------------------------------------------

Script = Callable[[socket.socket], None]


@pytest.fixture
def scripted() -> Iterator[Callable[[Script], str]]:
    """A UNIX socket whose every connection runs `script(conn)`; returns its endpoint."""
    folder = tempfile.mkdtemp(prefix="rpgrip-test-arm-")
    path = os.path.join(folder, "arm.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(4)
    conns: list[socket.socket] = []

    def make(script: Script) -> str:
        def accept() -> None:
            while True:
                try:
                    conn, _ = listener.accept()
                except OSError:
                    return
                conns.append(conn)
                threading.Thread(target=script, args=(conn,), daemon=True).start()

        threading.Thread(target=accept, daemon=True).start()
        return f"unix:{path}"

    yield make
    listener.shutdown(socket.SHUT_RDWR)
    listener.close()
    for c in conns:
        c.close()
    os.unlink(path)
    os.rmdir(folder)


def _lines(conn: socket.socket) -> Iterator[dict]:
    buf = b""
    while True:
        try:
            chunk = conn.recv(65536)
        except OSError:
            return
        if not chunk:
            return
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            yield json.loads(line)


INFO = {
    "ok": True,
    "sim_time": 0.0,
    "protocol": 1,
    "joint_names": ["a", "b"],
    "limits": LIMITS.to_dict(),
}


def _reply(conn: socket.socket, req: dict, **body) -> None:
    conn.sendall(json.dumps({"id": req["id"], **body}).encode() + b"\n")


def test_no_server_is_device_not_connected():
    running = r"is the simulator \(or the device.s bridge\) running"
    with pytest.raises(DeviceNotConnected, match=running):
        SimArmDriver("unix:/nonexistent/rpgrip/arm.sock")


def test_a_server_that_never_answers_is_comm_timeout(scripted):
    def silent(conn):
        for _ in _lines(conn):
            pass

    endpoint = scripted(silent)
    t0 = time.monotonic()
    with pytest.raises(CommTimeout, match=r"no answer to 'info' within 0\.2 s"):
        SimArmDriver(endpoint, timeout=0.2)
    assert 0.15 < time.monotonic() - t0 < 2.0


def test_a_late_answer_is_dropped_not_taken_for_the_next(scripted):
    def late(conn):
        pending = []
        for req in _lines(conn):
            if req["op"] == "info":
                _reply(conn, req, **INFO)
            elif req["op"] == "state" and not pending:
                pending.append(req)  # do not answer this one in time
            else:
                _reply(conn, pending[0], ok=True, sim_time=1.0, q=[9, 9], dq=[9, 9])
                _reply(conn, req, ok=True, sim_time=2.0, q=[1, 2], dq=[0, 0])

    arm = SimArmDriver(scripted(late), timeout=0.2)
    with pytest.raises(CommTimeout):
        arm.joint_state()
    state = arm.joint_state()
    assert state.timestamp == 2.0 and state.q.tolist() == [1.0, 2.0]
    arm.close()


def test_typed_error_replies_and_garbage(scripted):
    def server(conn):
        for req in _lines(conn):
            if req["op"] == "info":
                _reply(conn, req, **INFO)
            elif req["op"] == "stop":
                _reply(conn, req, ok=False, error="CommandRejected", message="no")
            elif req["op"] == "state":
                conn.sendall(b"this is not json\n")

    arm = SimArmDriver(scripted(server), timeout=0.5)
    with pytest.raises(CommandRejected, match="no"):
        arm.stop()
    with pytest.raises(ProtocolError, match="not a JSON reply"):
        arm.joint_state()
    arm.close()


def test_a_server_that_hangs_up_is_device_not_connected(scripted):
    def hang_up(conn):
        for req in _lines(conn):
            if req["op"] == "info":
                _reply(conn, req, **INFO)
            else:
                conn.shutdown(socket.SHUT_RDWR)
                return

    arm = SimArmDriver(scripted(hang_up), timeout=0.5)
    with pytest.raises(DeviceNotConnected, match="closed the connection"):
        arm.joint_state()
    assert not arm.connected
    with pytest.raises(DeviceNotConnected, match="connect"):
        arm.joint_state()
