"""Readiness markers (``service.store.ready_markers``) and ``/readyz``'s worker check over them.

Real processes stand for the workers: a marker counts only while its process lives, so a killed
worker's marker left in ``workers/`` does not keep ``/readyz`` at 'ok' while its replacement warms up.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from fastapi.testclient import TestClient

from service.main import create_app
from service.store import ready_markers
from tests.service.conftest import make_settings


def _exited_pid() -> int:
    """The pid of a process of this host that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _marker(folder: Path, host: str, pid: int, mtime: float | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{host}-{pid}.ready"
    path.write_text("0.5\n")
    if mtime is not None:
        os.utime(path, (mtime, mtime))
    return path


def test_this_process_marker_counts_until_removed(tmp_path):
    path = ready_markers.write_marker(tmp_path, 1.25)
    assert path.name == f"{socket.gethostname()}-{os.getpid()}.ready"
    assert path.read_text() == "1.250\n"
    assert ready_markers.any_warm(tmp_path, since=time.time() + 3600)  # a live local process: its age is no matter
    ready_markers.remove_marker(tmp_path)
    assert not ready_markers.any_warm(tmp_path, since=0.0)


def test_a_dead_local_process_marker_does_not_count_and_is_removed(tmp_path):
    dead = _marker(tmp_path, socket.gethostname(), _exited_pid())
    assert not ready_markers.any_warm(tmp_path, since=0.0)
    live = ready_markers.write_marker(tmp_path, 0.5)
    assert ready_markers.remove_dead_markers(tmp_path) == [dead]
    assert not dead.exists() and live.exists()


def test_a_killed_but_unreaped_process_marker_does_not_count(tmp_path):
    """A SIGKILLed pool child whose parent died too lingers as a zombie until its new parent reaps it."""
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    while Path(f"/proc/{zombie.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
        time.sleep(0.01)  # exited, not waited for
    try:
        _marker(tmp_path, socket.gethostname(), zombie.pid)
        assert not ready_markers.any_warm(tmp_path, since=0.0)
    finally:
        zombie.wait()


def test_a_marker_older_than_its_pid_process_does_not_count(tmp_path):
    """A reused pid: the marker was written by an earlier process with this process's pid."""
    _marker(tmp_path, socket.gethostname(), os.getpid(), mtime=time.time() - 10 * 24 * 3600)
    assert not ready_markers.any_warm(tmp_path, since=0.0)
    assert len(ready_markers.remove_dead_markers(tmp_path)) == 1


def test_another_hosts_marker_counts_when_written_after_since(tmp_path):
    now = time.time()
    _marker(tmp_path, "worker-container-7", 12, mtime=now - 60)
    assert ready_markers.any_warm(tmp_path, since=now - 120)
    assert not ready_markers.any_warm(tmp_path, since=now)
    assert ready_markers.remove_dead_markers(tmp_path) == []  # not this host's to judge


def test_names_that_are_not_markers_do_not_count(tmp_path):
    for name in ("no-pid.ready", f"{socket.gethostname()}-.ready", f"{socket.gethostname()}-12.txt"):
        (tmp_path / name).write_text("")
    assert not ready_markers.any_warm(tmp_path, since=time.time() + 60)
    assert not ready_markers.any_warm(tmp_path / "missing", since=0.0)


def test_readyz_waits_again_after_the_warm_worker_is_killed(tmp_path):
    settings = make_settings(tmp_path / "data", ready_needs_worker=True)
    app = create_app(settings, run_reaper=False)
    worker = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        with TestClient(app) as client:
            assert client.get("/readyz").json()["errors"] == [
                {"field": "database", "reason": "ok"},
                {"field": "broker", "reason": "ok"},
                {"field": "storage", "reason": "ok"},
                {"field": "worker", "reason": "warming up"},
            ]
            _marker(settings.workers_dir, socket.gethostname(), worker.pid)
            app.state.ready_cache = None  # the next probe checks again (answers are reused for a second)
            assert client.get("/readyz").status_code == 200
            worker.kill()
            worker.wait()
            app.state.ready_cache = None
            answer = client.get("/readyz")
            assert answer.status_code == 503
            assert {"field": "worker", "reason": "warming up"} in answer.json()["errors"]
    finally:
        worker.kill()
        worker.wait()
