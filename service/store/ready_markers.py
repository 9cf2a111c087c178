"""Readiness markers: ``<host>-<pid>.ready`` files a worker pool process leaves once its numba kernels are warm.

The folder is the data folder's ``workers/`` (:attr:`service.config.Settings.workers_dir`), shared by
the API and every worker. A pool process writes its marker after the warm-up and removes it when it
exits cleanly; a killed one leaves it behind, so a marker counts only while it can still be true:

- a marker of this host counts while its process lives and was written after that process started
  (so neither a killed worker's marker nor one whose pid a new process reuses counts);
- a marker of another host (a worker container) cannot be checked from here: it counts when written
  after ``since`` (the API's start), and a worker main process removes the dead markers of its own
  host when it starts (a restarted container reuses host name and pids).
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

SUFFIX = ".ready"


def marker_path(folder: Path, pid: int | None = None) -> Path:
    """The marker file of process ``pid`` (default: this one) of this host."""
    return folder / f"{socket.gethostname()}-{os.getpid() if pid is None else pid}{SUFFIX}"


def write_marker(folder: Path, warm_up_s: float) -> Path:
    """Mark this process warm; the file holds the seconds its warm-up took."""
    folder.mkdir(parents=True, exist_ok=True)
    path = marker_path(folder)
    path.write_text(f"{warm_up_s:.3f}\n")
    return path


def remove_marker(folder: Path) -> None:
    """Remove this process's marker (it is about to exit, or starts warming up again)."""
    marker_path(folder).unlink(missing_ok=True)


def _parse(path: Path) -> tuple[str, int] | None:
    """``(host, pid)`` from a marker's name; None for a name that is not ``<host>-<pid>.ready``."""
    host, _, pid = path.name.removesuffix(SUFFIX).rpartition("-")
    return (host, int(pid)) if host and pid.isdigit() else None


def _process_started(pid: int) -> float | None:
    """Unix seconds at which process ``pid`` of this host started: None if it does not exist or has exited
    (a zombie: killed, not yet reaped by its new parent); 0.0 if alive but its start is unknown (no ``/proc``)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass  # alive, another user's
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()  # from field 3, state
        boot = next(int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines() if line[:5] == "btime")
    except (OSError, IndexError, ValueError, StopIteration):
        return 0.0
    if fields[0] in ("Z", "X"):
        return None
    return boot + int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: starttime, clock ticks after boot


#: Seconds of slack between a process's start (``/proc``: whole seconds of boot time plus clock ticks) and
#: its marker's modification time.
START_SLACK_S = 1.0


def marker_counts(path: Path, since: float) -> bool:
    """Whether the marker at ``path`` stands for a warm worker process now (rules in the module docstring)."""
    parsed = _parse(path)
    try:
        written = path.stat().st_mtime
    except OSError:
        return False
    if parsed is None or parsed[0] != socket.gethostname():
        return written >= since
    started = _process_started(parsed[1])
    return started is not None and written >= started - START_SLACK_S


def any_warm(folder: Path, since: float) -> bool:
    """Whether any worker process's marker in ``folder`` counts (``since``: the API's start, Unix s)."""
    try:
        return any(marker_counts(entry, since) for entry in folder.glob(f"*{SUFFIX}"))
    except OSError:
        return False


def remove_dead_markers(folder: Path) -> list[Path]:
    """Remove the markers of this host whose process is gone; returns them."""
    removed = []
    for entry in folder.glob(f"*{SUFFIX}"):
        parsed = _parse(entry)
        if parsed is not None and parsed[0] == socket.gethostname() and not marker_counts(entry, since=0.0):
            entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed
