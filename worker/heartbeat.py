"""The job heartbeat in a process of its own, one beside each pool child, so a kernel holding the GIL cannot starve it.

The numba kernels run in nopython mode without ``nogil`` and SimpleITK's filters keep the GIL too: a thread
in the pool child cannot run while one of them does, and a 10 s kernel call would make a live job look
abandoned (stale ``heartbeat_at``) to the reaper. A child process has its own interpreter.

Protocol on the child's stdin, one line each: first a JSON object ``{"database_url", "interval_s"}`` (the
child answers ``ready`` on its stdout once it can write); then ``"<job id> <worker id>"`` to beat for that
claim every ``interval_s`` seconds, or an empty line to stop beating. End of input (the pool child exited, or was killed by the hard time limit) ends the process: a
heartbeat never outlives the process that runs the job.
"""

from __future__ import annotations

import json
import logging
import os
import select
import subprocess
import sys

from service.store import jobs as job_rows
from service.store.db import make_engine, make_sessionmaker, session_scope

log = logging.getLogger("registrar.heartbeat")


class HeartbeatProcess:
    """The pool child's side: starts the heartbeat process on first use and tells it which claim to beat for."""

    def __init__(self, database_url: str, interval_s: float) -> None:
        self.config = json.dumps({"database_url": database_url, "interval_s": interval_s})
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> None:
        """Start the process unless it runs, and wait until it is ready (its imports take a second or more)."""
        if self.proc is not None and self.proc.poll() is None:
            return
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "worker.heartbeat"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            close_fds=True,
        )
        self._write(self.config)
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != "ready":
            msg = f"the heartbeat process exited with {self.proc.wait()}"
            raise RuntimeError(msg)

    def _send(self, line: str) -> None:
        self.start()
        self._write(line)

    def _write(self, line: str) -> None:
        assert self.proc is not None and self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def beat_for(self, job_id: str, worker_id: str) -> None:
        """Refresh ``job_id``'s heartbeat as ``worker_id`` from now on (until :meth:`stop`)."""
        self._send(f"{job_id} {worker_id}")

    def stop(self) -> None:
        """Stop beating (the job ended); the process stays for the next job."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                self._write("")
            except OSError:
                log.warning("heartbeat process gone", exc_info=True)

    def close(self) -> None:
        """End the process (end of input) and reap it."""
        if self.proc is not None and self.proc.stdin is not None and self.proc.stdout is not None:
            self.proc.stdin.close()
            self.proc.wait(timeout=10)
            self.proc.stdout.close()


def serve(fd: int) -> None:
    """The heartbeat process: read commands from ``fd``, beat in between, return at end of input."""
    pending = b""
    config: dict | None = None
    claim: tuple[str, str] | None = None
    factory = None
    while True:
        interval = config["interval_s"] if config else None
        readable, _, _ = select.select([fd], [], [], interval)
        if readable:
            chunk = os.read(fd, 4096)
            if not chunk:
                return  # the pool child is gone
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for line in lines:
                if config is None:
                    config = json.loads(line)
                    factory = make_sessionmaker(make_engine(config["database_url"], pool_size=1))
                    try:
                        os.write(1, b"ready\n")
                    except BrokenPipeError:
                        return  # the pool child died while starting it
                else:
                    parts = line.decode().split()
                    claim = (parts[0], parts[1]) if len(parts) == 2 else None
            continue
        if claim is not None and factory is not None:
            try:
                with session_scope(factory) as session:
                    job_rows.heartbeat(session, *claim)
            except Exception:
                log.warning("heartbeat failed for job %s", claim[0], exc_info=True)


if __name__ == "__main__":
    serve(sys.stdin.fileno())
