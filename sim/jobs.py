"""The benchmark's jobs (trials, recordings, ceiling placements, calibrations),
each in a process of its own, `workers` at a time.

A job that raises, crashes, hangs past its time limit or is killed becomes a
result with `crashed` and its reason, never a missing one.

Jobs fork from a warm server (multiprocessing's forkserver) that imported the
simulator, the planner and pybullet once, with one BLAS thread: a job starts in
a tenth of a second instead of the ~2 s a fresh interpreter spends importing
them, which is a tenth of a trial. Every job of a run also runs the code as it
was when the server started: editing the tree during a run changes nothing in
its remaining jobs. Each job leads its own process group, so a time-out also
ends what it started (the simavr board of a firmware trial).

As with any multiprocessing program, a script that runs jobs keeps its work under
`if __name__ == "__main__":` (each job imports the script's main module).
`python -m rpgrip.sim.jobs KIND IN.json OUT.json` runs one job in this process
(to debug one).

Two backends run the same `run_job`: `local` (the default, a thread per worker
here) and `ray` (`rpgrip.sim.ray_backend`: each job a one-CPU Ray task that
calls `run_job` on its node, its files carried by Ray, for a cluster). `JOB_FILES`
says which payload fields name files, so that a backend without a shared disk
can carry them.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import multiprocessing
import os
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rpgrip.host.errors import RpgripError
from rpgrip.host.files import write_json_atomic
from rpgrip.host.threads import worker_threads

# kind -> "module:function" taking the payload dict and returning a JSON-able dict.
JOB_KINDS: dict[str, str] = {
    "trial": "rpgrip.sim.grasp_experiment:trial_job",
    "record": "rpgrip.sim.grasp_experiment:record_job",
    "ceiling": "rpgrip.sim.ceiling:ceiling_job",
    "calibrate": "rpgrip.sim.calibration_session:calibration_job",
    "camera": "rpgrip.sim.grasp_experiment:camera_job",
    "selftest": "rpgrip.sim.jobs:selftest_job",
}


@dataclass(frozen=True)
class JobFiles:
    """The payload fields of a job kind that name files: what it reads, what it
    writes, the folders it writes into, and an object-list line (whose mesh file
    it reads). A field set to None names no file."""

    reads: tuple[str, ...] = ()
    writes: tuple[str, ...] = ()
    writes_into: tuple[str, ...] = ()
    object_line: str | None = None


JOB_FILES: dict[str, JobFiles] = {
    "trial": JobFiles(
        reads=("model_path", "sensor_model", "camera_correction"),
        writes_into=("snapshot_dir",),
        object_line="object_line",
    ),
    "record": JobFiles(
        reads=("sensor_model", "camera_correction"), writes=("out",), writes_into=("snapshot_dir",)
    ),
    "ceiling": JobFiles(reads=("sensor_model",), object_line="object_line"),
    "calibrate": JobFiles(writes=("out", "data")),
    "camera": JobFiles(reads=("sensor_model",), writes=("out",)),
    "selftest": JobFiles(reads=("read",), writes=("write",), writes_into=("write_into",)),
}

BACKENDS = ("local", "ray")


class JobBackendError(RpgripError, ValueError):
    """The backend settings are wrong, or the backend cannot run jobs here."""


@dataclass(frozen=True)
class JobBackend:
    """Where jobs run: "local" (processes on this machine) or "ray" (tasks on a
    Ray cluster: `address` joins one, an address or "auto"; None starts a local
    one with `workers` CPUs)."""

    kind: str = "local"
    address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in BACKENDS:
            raise JobBackendError(f"unknown job backend {self.kind!r} (use {', '.join(BACKENDS)})")
        if self.address is not None and self.kind != "ray":
            raise JobBackendError("a Ray address needs the ray backend (--backend ray)")


LOCAL = JobBackend()

# What the jobs import, loaded once by the fork server (nothing here starts a
# thread or connects to pybullet at import: forking after that would be unsafe).
PRELOAD: tuple[str, ...] = (
    "rpgrip.sim.job_preload",
    "rpgrip.sim.jobs",
    "rpgrip.sim.grasp_experiment",
    "rpgrip.sim.ceiling",
    "rpgrip.sim.calibration_session",
)

# One BLAS/OpenMP thread per job: the jobs themselves are the parallelism.
JOB_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

_server_lock = threading.Lock()
_context: Any = None


def run_job_here(kind: str, payload: dict[str, Any]) -> dict[str, Any]:
    """Run one job in this process and return its result."""
    try:
        ref = JOB_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown job kind {kind!r} (known: {sorted(JOB_KINDS)})") from None
    module, _, name = ref.partition(":")
    fn: Callable[[dict[str, Any]], dict[str, Any]] = getattr(importlib.import_module(module), name)
    return fn(payload)


def _job_process(kind: str, inp: str, out: str, log_path: str) -> None:
    """The job's process: its own group, output to the log, result to `out`."""
    os.setpgid(0, 0)
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    try:
        result = run_job_here(kind, json.loads(Path(inp).read_text()))
        write_json_atomic(out, result)
    except BaseException:
        traceback.print_exc()
        sys.stderr.flush()
        raise


def _forkserver() -> Any:
    """The fork server's context, started on first use with the jobs' environment."""
    global _context
    with _server_lock:
        if _context is None:
            from multiprocessing import forkserver

            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(list(PRELOAD))
            saved = {k: os.environ.get(k) for k in JOB_ENV}
            os.environ.update(JOB_ENV)
            try:
                forkserver.ensure_running()
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
            _context = ctx
        return _context


def _kill_group(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)


def _log_tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return ""
    return " | ".join(text.splitlines()[-lines:])


def run_job(kind: str, payload: dict[str, Any], timeout: float) -> dict[str, Any]:
    """One job in a process of its own; its result, or `{"crashed": reason}`."""
    ctx = _forkserver()
    with tempfile.TemporaryDirectory(prefix="rpgrip-job-") as tmp:
        inp, out, log = Path(tmp) / "in.json", Path(tmp) / "out.json", Path(tmp) / "log.txt"
        inp.write_text(json.dumps(payload))
        proc = ctx.Process(
            target=_job_process, args=(kind, str(inp), str(out), str(log)), daemon=True
        )
        proc.start()
        proc.join(timeout)
        if proc.is_alive():
            _kill_group(proc.pid)
            proc.join()
            return {"crashed": f"timed out after {timeout:.0f} s"}
        _kill_group(proc.pid)  # whatever it started and left behind
        code = proc.exitcode
        if code != 0 or not out.is_file():
            how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit {code}"
            tail = _log_tail(log)
            return {"crashed": f"{how}: {tail}" if tail else how}
        result: dict[str, Any] = json.loads(out.read_text())
        return result


def run_jobs(
    kind: str,
    payloads: Sequence[dict[str, Any]],
    *,
    workers: int,
    timeout: float,
    attempts: int = 1,
    on_done: Callable[[int, dict[str, Any]], None] = lambda _i, _r: None,
    backend: JobBackend = LOCAL,
) -> list[dict[str, Any]]:
    """All jobs, `workers` at a time on `backend`, results in input order. A job
    that crashes is run again up to `attempts` times in all; the crashes are kept
    in its result (`earlier_crashes`), so none goes unreported."""
    results: list[dict[str, Any]] = [{} for _ in payloads]
    lock = threading.Lock()
    run_one: Callable[[str, dict[str, Any], float], dict[str, Any]] = run_job
    if backend.kind == "ray":
        from rpgrip.sim.ray_backend import ray_runner

        run_one = ray_runner(backend.address, workers).run

    def one(i: int) -> None:
        crashes: list[str] = []
        r: dict[str, Any] = {}
        for _ in range(max(1, attempts)):
            r = run_one(kind, dict(payloads[i]), timeout)
            if "crashed" not in r:
                break
            crashes.append(str(r["crashed"]))
        if crashes and "crashed" not in r:
            r["earlier_crashes"] = crashes
        with lock:
            results[i] = r
            on_done(i, r)

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        list(pool.map(one, range(len(payloads))))
    return results


def selftest_job(payload: dict[str, Any]) -> dict[str, Any]:
    """The runner checking itself: reports the process it ran in, copies the file
    `read` to `write` and into the folder `write_into`, or misbehaves as asked
    (`sleep` seconds, `crash` by SIGKILL, `raise` a message)."""
    read = payload.get("read")
    if read:
        data = Path(read).read_bytes()
        if payload.get("write"):
            Path(payload["write"]).write_bytes(data)
        if payload.get("write_into"):
            copy = Path(payload["write_into"]) / "copy" / Path(read).name
            copy.parent.mkdir(parents=True, exist_ok=True)
            copy.write_bytes(data)
    if payload.get("raise"):
        raise RuntimeError(str(payload["raise"]))
    if payload.get("crash"):
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(float(payload.get("sleep", 0.0)))
    return {
        "pid": os.getpid(),
        "pgid": os.getpgid(0),
        "threads": threading.active_count(),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "query_threads": worker_threads(),
        "preloaded": all(m in sys.modules for m in PRELOAD),
        "read": read,
        "read_inode": os.stat(read).st_ino if read else None,  # a copy, or the file itself
        "written_into": payload.get("write_into"),
    }


def _main(argv: Sequence[str]) -> int:
    if len(argv) != 3:
        print("usage: python -m rpgrip.sim.jobs KIND IN.json OUT.json", file=sys.stderr)
        return 2
    kind, inp, out = argv
    write_json_atomic(out, run_job_here(kind, json.loads(Path(inp).read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
