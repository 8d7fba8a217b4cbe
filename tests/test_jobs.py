"""The benchmark's job runner: every job in a process of its own, forked from a
warm server; a raise, a crash, a hang or an unknown kind is a recorded failure
with its reason, never a missing result."""

from __future__ import annotations

import os

from rpgrip.host.threads import worker_threads
from rpgrip.sim.jobs import PRELOAD, run_job, run_jobs


def test_jobs_fork_from_a_warm_server_with_one_blas_thread_each():
    before = os.environ.get("OPENBLAS_NUM_THREADS")
    a, b = run_jobs("selftest", [{}, {}], workers=2, timeout=120)
    assert a["preloaded"] and b["preloaded"], PRELOAD
    assert a["blas_threads"] == "1" and a["query_threads"] == 1
    assert a["threads"] == 1  # nothing the server imported left a thread running
    assert a["pid"] != b["pid"] != os.getpid()
    assert a["pgid"] == a["pid"]  # its own process group: a time-out ends all it started
    assert os.environ.get("OPENBLAS_NUM_THREADS") == before


def test_a_job_that_raises_gives_its_message():
    r = run_job("selftest", {"raise": "boom in the job"}, timeout=120)
    assert r["crashed"].startswith("exit 1") and "boom in the job" in r["crashed"]


def test_a_job_killed_by_a_signal_is_a_failure_with_the_signal():
    r = run_job("selftest", {"crash": True}, timeout=120)
    assert r["crashed"].startswith("killed by signal 9")


def test_a_hung_job_is_killed_at_its_time_limit():
    r = run_job("selftest", {"sleep": 600}, timeout=1)
    assert r == {"crashed": "timed out after 1 s"}


def test_a_crashing_job_is_a_recorded_failure_not_a_missing_one():
    seen = []
    out = run_jobs("trial", [{"bogus": 1}, {"also": 2}], workers=2, timeout=60, attempts=2,
                   on_done=lambda i, r: seen.append(i))  # fmt: skip
    assert sorted(seen) == [0, 1]
    assert all(r["crashed"].startswith("exit 1") and "TypeError" in r["crashed"] for r in out)
    unknown = run_job("no-such-kind", {}, timeout=60)
    assert "unknown job kind 'no-such-kind'" in unknown["crashed"]


def test_library_calls_use_the_threads_omp_num_threads_allows(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert worker_threads() == 3
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert worker_threads() == len(os.sched_getaffinity(0))
