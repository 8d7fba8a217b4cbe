"""Newline-delimited JSON over a UNIX socket: the wire of the arm and camera endpoints.

Each request is one JSON object on one line with an integer `id`; its reply
carries the same `id`. Either side accepts lines up to `MAX_MESSAGE_BYTES`.
The servers are the simulator's (its arm and camera endpoints) or a real
device's bridge process speaking the same protocol.
"""

from __future__ import annotations

import contextlib
import errno
import json
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from rpgrip.host.errors import CommTimeout, DeviceNotConnected, ProtocolError

MAX_MESSAGE_BYTES = 32 * 1024 * 1024
"""Longest message line either side accepts (a 20 000-point trajectory is ~6 MB,
a 640 x 480 cloud ~10 MB)."""


def parse_endpoint(endpoint: str, label: str = "arm endpoint") -> str:
    """'unix:/path/arm.sock' -> '/path/arm.sock'; ValueError for anything else."""
    scheme, sep, path = endpoint.partition(":")
    if not sep or scheme != "unix" or not path:
        raise ValueError(f"{label} {endpoint!r}: expected 'unix:/path/to/socket'")
    return path


@dataclass
class JsonChannel:
    """One socket: newline-delimited JSON requests and replies, matched by id.
    A reply to an earlier request that timed out is read and dropped. `label`
    names the endpoint in errors ("arm endpoint", "camera endpoint")."""

    path: str
    sock: socket.socket
    label: str = "endpoint"
    lock: threading.Lock = field(default_factory=threading.Lock)
    buf: bytearray = field(default_factory=bytearray)
    next_id: int = 0
    broken: str = ""

    @classmethod
    def open(cls, path: str, timeout: float, label: str = "endpoint") -> JsonChannel:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(path)
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            sock.close()
            raise DeviceNotConnected(
                f"no {label} at {path} ({exc.strerror}): is the simulator (or the device's "
                "bridge) running?"
            ) from None
        except TimeoutError:
            sock.close()
            raise CommTimeout(f"{label} {path}: connect timed out") from None
        except OSError as exc:
            sock.close()
            raise DeviceNotConnected(f"{label} {path}: {exc}") from None
        return cls(path, sock, label)

    def close(self) -> None:
        self.broken = self.broken or "closed"
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()

    def _lost(self, why: str) -> DeviceNotConnected:
        self.broken = why
        with contextlib.suppress(OSError):
            self.sock.close()
        return DeviceNotConnected(f"{self.label} {self.path}: {why}; connect() again")

    def request(self, msg: dict[str, Any], timeout: float) -> dict[str, Any]:
        with self.lock:
            if self.broken:
                raise DeviceNotConnected(
                    f"{self.label} {self.path}: {self.broken}; connect() again"
                )
            self.next_id += 1
            rid = self.next_id
            line = json.dumps({**msg, "id": rid}, separators=(",", ":")).encode() + b"\n"
            deadline = time.monotonic() + timeout
            try:
                self.sock.settimeout(timeout)
                self.sock.sendall(line)
            except TimeoutError:
                # part of the line may be out: the stream cannot be trusted any more
                self._lost("a send timed out")
                raise CommTimeout(
                    f"{self.label} {self.path}: sending {msg.get('op')!r} timed out; "
                    "connect() again"
                ) from None
            except OSError as exc:
                raise self._lost(f"connection lost ({exc.strerror})") from None
            try:
                while True:
                    reply = self._read_line(deadline)
                    if reply.get("id") == rid:
                        return reply
            except TimeoutError:
                raise CommTimeout(
                    f"{self.label} {self.path}: no answer to {msg.get('op')!r} within {timeout} s"
                ) from None
            except OSError as exc:
                if exc.errno in (errno.EPIPE, errno.ECONNRESET, errno.EBADF, errno.ENOTCONN):
                    raise self._lost(f"connection lost ({exc.strerror})") from None
                raise

    def _read_line(self, deadline: float) -> dict[str, Any]:
        while True:
            nl = self.buf.find(b"\n")
            if nl >= 0:
                raw = bytes(self.buf[:nl])
                del self.buf[: nl + 1]
                try:
                    reply = json.loads(raw)
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    raise ProtocolError(f"{self.label}: not a JSON reply ({exc})") from None
                if not isinstance(reply, dict):
                    raise ProtocolError(f"{self.label}: reply is not an object: {raw[:80]!r}")
                return reply
            if len(self.buf) > MAX_MESSAGE_BYTES:
                raise self._lost("reply longer than MAX_MESSAGE_BYTES")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError
            self.sock.settimeout(remaining)
            chunk = self.sock.recv(65536)
            if not chunk:
                raise self._lost("the far end closed the connection")
            self.buf += chunk
