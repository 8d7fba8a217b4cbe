"""The jobs on a local Ray cluster with 2 CPUs (`--backend ray`): the same job
function as the local backend, files carried through Ray's object store, every
failure a result with its reason (a Ray worker killed mid-job included), and a
small experiment whose trial chooses what the local backend chooses."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

import pytest

from rpgrip.sim import ray_backend
from rpgrip.sim.grasp_experiment import (
    TRIAL_TIMEOUT,
    ExperimentConfig,
    run_experiment,
    trial_specs,
)
from rpgrip.sim.jobs import LOCAL, JobBackend, run_jobs
from rpgrip.sim.objects import parse_object_line

ray = pytest.importorskip("ray")  # the extra `ray`, which `make test` installs
RAY = JobBackend("ray")


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """One local cluster with 2 CPUs for the module (it starts in seconds, not
    per test)."""
    ray_backend.ray_runner(None, 2)
    yield
    ray_backend.shutdown()


def test_jobs_run_as_ray_tasks_with_their_files_carried(tmp_path):
    src = tmp_path / "driver" / "model.bin"
    src.parent.mkdir()
    src.write_bytes(os.urandom(200_000))
    out = tmp_path / "driver" / "out" / "copy.bin"
    into = tmp_path / "driver" / "snapshots"
    seen: list[int] = []
    results = run_jobs(
        "selftest",
        [{"read": str(src), "write": str(out), "write_into": str(into)}, {}],
        workers=2, timeout=120, backend=RAY, on_done=lambda i, _r: seen.append(i),
    )  # fmt: skip
    a, b = results
    assert sorted(seen) == [0, 1]
    assert a["preloaded"] and a["pgid"] == a["pid"] and a["blas_threads"] == "1"
    # The job read a copy Ray carried to the node, not the driver's file, and the
    # paths in its result are the driver's again.
    assert a["read_inode"] != src.stat().st_ino
    assert a["read"] == str(src) and a["written_into"] == str(into)
    # What it wrote came back to the paths the driver asked for.
    assert out.read_bytes() == src.read_bytes()
    assert (into / "copy" / "model.bin").read_bytes() == src.read_bytes()
    assert b["read"] is None


def test_on_ray_a_failure_is_a_result_with_its_reason(tmp_path):
    raised, killed, hung, unreadable = run_jobs(
        "selftest",
        [{"raise": "boom on the node"}, {"crash": True}, {"sleep": 600},
         {"read": str(tmp_path / "missing.bin")}],
        workers=2, timeout=10, backend=RAY,
    )  # fmt: skip
    assert raised["crashed"].startswith("exit 1") and "boom on the node" in raised["crashed"]
    assert killed["crashed"].startswith("killed by signal 9")
    assert hung == {"crashed": "timed out after 10 s"}
    assert unreadable["crashed"].startswith("a file the job reads is unreadable")


def _ray_task_pids() -> list[int]:
    """The Ray workers running a job (Ray titles them after the task)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes().split(b"\0")[0]
            except OSError:
                continue
            if cmd.startswith(b"ray::node_job"):
                pids.append(int(entry.name))
    return pids


def test_a_ray_worker_killed_mid_job_is_a_failed_job_and_the_run_finishes():
    results: list[dict] = []
    runner = threading.Thread(
        target=lambda: results.extend(
            run_jobs("selftest", [{"sleep": 60}], workers=1, timeout=120, backend=RAY)
        )
    )
    runner.start()
    deadline = time.monotonic() + 120
    while not _ray_task_pids():
        assert time.monotonic() < deadline, "the job never started on a Ray worker"
        assert runner.is_alive()
        time.sleep(0.1)
    for pid in _ray_task_pids():
        os.kill(pid, signal.SIGKILL)
    runner.join(timeout=120)
    assert not runner.is_alive()
    (r,) = results
    assert r["crashed"].startswith("ray: WorkerCrashedError"), r
    # ... and the cluster goes on running jobs.
    (after,) = run_jobs("selftest", [{}], workers=1, timeout=120, backend=RAY)
    assert after["preloaded"]


def test_a_small_experiment_on_ray_chooses_what_the_local_backend_chooses(tmp_path):
    """Calibration-free (nominal sensors), one demonstration recorded on Ray, one
    trial on a mesh object that exists only as a file on the driver, and the
    same trial again on the local backend: the same candidates and grasp."""
    import trimesh

    mesh = tmp_path / "meshes" / "brick.stl"
    mesh.parent.mkdir()
    trimesh.creation.box(extents=(0.05, 0.04, 0.10)).export(mesh)
    obj = parse_object_line(f"mesh {mesh} mass=0.12 name=brick")
    # Grasp 4, the plum envelope: with nominal sensors and the balanced grip, the
    # marker pinch's (grasp 1) single-view demonstration may leave no link within
    # 10 mm of its seen points, and then there is no model to plan with.
    config = ExperimentConfig(
        objects=[obj], poses=1, seed=0, models=("optimised",), workers=2,
        work_dir=tmp_path / "work", grasps=(4,), snapshots=1, sensor_model="nominal",
        ceiling=False, backend=RAY,
    )  # fmt: skip
    report = run_experiment(config, log=lambda _m: None)
    (demo,) = report["demonstrations"]
    assert Path(demo["path"]).is_file() and demo["path"].startswith(str(tmp_path))
    (on_ray,) = report["trials"]
    assert on_ray["reason"] not in ("crashed", "device error"), on_ray
    assert all(Path(p).is_file() for p in on_ray["snapshots"])
    assert report["backend"] == {"kind": "ray", "address": None, "nodes": 1, "cpus": 2}

    (spec,) = trial_specs(replace(config, backend=LOCAL), report["model_files"])
    (here,) = run_jobs("trial", [asdict(spec)], workers=1, timeout=TRIAL_TIMEOUT, backend=LOCAL)
    assert here["fingerprints"] == on_ray["fingerprints"]
    assert (here["grasp"], here["rank"], here["candidates"]) == (
        on_ray["grasp"], on_ray["rank"], on_ray["candidates"],
    )  # fmt: skip


def test_a_node_with_other_code_fails_its_jobs_rather_than_run_them():
    runner = ray_backend.ray_runner(None, 2)
    out = ray.get(runner._task.remote("selftest", {}, {}, 60.0, "0123456789abcdef"))
    assert out["files"] == {}
    assert "runs other rpgrip code" in out["result"]["crashed"]
    assert ray_backend.code_digest() in out["result"]["crashed"]


def test_an_address_where_no_head_answers_fails_at_once_with_what_to_start(capsys):
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(ray_backend.RayBackendError, match="no Ray cluster answers at"):
        ray_backend.check_head_answers(f"127.0.0.1:{port}")
    assert time.monotonic() - t0 < ray_backend.HEAD_CONNECT_TIMEOUT_S + 5
    with pytest.raises(ray_backend.RayBackendError, match="HOST:PORT or 'auto'"):
        ray_backend.check_head_answers("my-head")
    # On the command line a wrong setting is a one-line error, before any work.
    from rpgrip.host.cli import main

    assert main(["bench", "grasp", "--backend", "local", "--ray-address", "auto"]) == 2
    assert "a Ray address needs the ray backend" in capsys.readouterr().err


def test_backend_settings_are_checked_and_a_missing_ray_says_what_to_install(monkeypatch):
    with pytest.raises(ValueError, match="unknown job backend 'slurm'"):
        JobBackend("slurm")
    with pytest.raises(ValueError, match="needs the ray backend"):
        JobBackend("local", "auto")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(ray_backend.RayBackendError, match=r"pip install -e '\.\[ray\]'"):
        ray_backend._ray()
