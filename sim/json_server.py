"""A UNIX-socket server of newline-delimited JSON requests: the simulator's side of
`rpgrip.host.json_channel` (the arm endpoint, the camera endpoint).

A subclass answers each request line with `handle_line`; every connection has
its own thread, so a slow request never blocks another client or the physics.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import tempfile
import threading
from typing import Any

from rpgrip.host.json_channel import MAX_MESSAGE_BYTES


class JsonLineServer:
    """Listens on `path` (default: a fresh temporary folder's `<name>.sock`)."""

    def __init__(self, name: str, path: str | None = None) -> None:
        self._name = name
        self._dir: str | None = None
        if path is None:
            self._dir = tempfile.mkdtemp(prefix=f"rpgrip-{name}-")
            path = os.path.join(self._dir, f"{name}.sock")
        self.path = path
        self._conn_lock = threading.Lock()
        self._listening = True
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._listener.bind(path)
        self._listener.listen(8)
        self._clients: set[socket.socket] = set()
        self._accept_thread = threading.Thread(
            target=self._accept, name=f"{name}-accept", daemon=True
        )
        self._accept_thread.start()

    @property
    def endpoint(self) -> str:
        return f"unix:{self.path}"

    def handle_line(self, line: bytes) -> dict[str, Any]:
        """The reply to one request line (a subclass's protocol)."""
        raise NotImplementedError

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            with self._conn_lock:
                if not self._listening:
                    conn.close()
                    return
                self._clients.add(conn)
            threading.Thread(
                target=self._serve, args=(conn,), name=f"{self._name}-conn", daemon=True
            ).start()

    def _serve(self, conn: socket.socket) -> None:
        buf = bytearray()
        try:
            while True:
                nl = buf.find(b"\n")
                if nl < 0:
                    if len(buf) > MAX_MESSAGE_BYTES:
                        self.send(conn, {"id": None, "ok": False, "error": "ProtocolError",
                                         "message": "message too long"})  # fmt: skip
                        return
                    chunk = conn.recv(1 << 20)
                    if not chunk:
                        return
                    buf += chunk
                    continue
                line = bytes(buf[:nl])
                del buf[: nl + 1]
                if line.strip():
                    self.send(conn, self.handle_line(line))
        except OSError:
            return
        finally:
            with self._conn_lock:
                self._clients.discard(conn)
            conn.close()

    @staticmethod
    def send(conn: socket.socket, reply: dict[str, Any]) -> None:
        try:
            data = json.dumps(reply, separators=(",", ":"), allow_nan=False)
        except ValueError:  # a NaN in a reply: say so rather than send bad JSON
            data = json.dumps(
                {
                    "id": reply.get("id"),
                    "ok": False,
                    "error": "ProtocolError",
                    "message": "the server produced a non-finite number",
                }
            )
        conn.sendall(data.encode() + b"\n")

    def close_listener(self) -> None:
        """Stop listening and drop every client (they see DeviceNotConnected)."""
        with self._conn_lock:
            if not self._listening:
                return
            self._listening = False
            clients = list(self._clients)
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)
        self._listener.close()
        for c in clients:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        self._accept_thread.join(timeout=2.0)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
