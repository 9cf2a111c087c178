"""Private PostgreSQL and Redis servers on 127.0.0.1 at free ports, which a fault test or benchmark may stop and
start again (the machine's shared servers on 5432 and 6379 are never touched), and a small tmpfs to fill up."""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import psycopg
import redis

from tests.integration.stack import free_port


def _pg_tool(name: str) -> str:
    """``initdb`` / ``pg_ctl``: from PATH, else from Debian's versioned folder (not on PATH by default)."""
    versioned = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    found = shutil.which(name) or (versioned[-1] if versioned else None)
    if found is None:
        msg = f"{name} not found (install PostgreSQL's server package)"
        raise FileNotFoundError(msg)
    return found


def _as_postgres(cmd: list[str]) -> list[str]:
    """PostgreSQL refuses to run as root: run its tools as the ``postgres`` user then."""
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


class PrivatePostgres:
    """A throwaway cluster on 127.0.0.1:``port`` (trust auth, fsync off); its socket in its own folder.

    ``root``'s parents must be searchable by the ``postgres`` user when run as root (mode 0o755).
    """

    def __init__(self, root: Path) -> None:
        self.dir, self.port = root / "pg", free_port()
        root.mkdir(parents=True, exist_ok=True)
        if os.geteuid() == 0:
            shutil.chown(root, "postgres")
        subprocess.run(
            _as_postgres([_pg_tool("initdb"), "-D", str(self.dir), "-U", "postgres", "--auth=trust", "-E", "UTF8"]),
            check=True,
            capture_output=True,
        )
        self.start()

    def start(self) -> None:
        """Start the cluster (again) on its port; returns once it accepts connections (``pg_ctl -w``)."""
        options = f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.dir} -c fsync=off -c max_connections=300"
        start = [_pg_tool("pg_ctl"), "-D", str(self.dir), "-o", options, "-l", str(self.dir / "log"), "-w", "start"]
        subprocess.run(_as_postgres(start), check=True, capture_output=True)

    def dsn(self, database: str) -> str:
        return f"host=127.0.0.1 port={self.port} user=postgres dbname={database}"

    def url(self, database: str) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def create(self, database: str) -> str:
        """Create ``database``; returns its SQLAlchemy URL."""
        with psycopg.connect(self.dsn("postgres"), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{database}"')
        return self.url(database)

    def stop(self) -> None:
        """``pg_ctl stop -m fast``: open sessions are ended, the data stays."""
        subprocess.run(
            _as_postgres([_pg_tool("pg_ctl"), "-D", str(self.dir), "-m", "fast", "-w", "stop"]), capture_output=True
        )


class PrivateRedis:
    """A throwaway Redis on 127.0.0.1:``port``, nothing persisted: a restart loses every queued message."""

    def __init__(self, root: Path) -> None:
        self.root, self.port = root, free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        """Start the server (again) on its port; returns once it answers PING (30 s at most)."""
        args = ["--bind", "127.0.0.1", "--port", str(self.port), "--save", "", "--appendonly", "no"]
        self.proc = subprocess.Popen(
            ["redis-server", *args, "--dir", str(self.root)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + 30
        while True:
            try:
                redis.Redis.from_url(self.url).ping()
                return
            except redis.ConnectionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def stop(self) -> None:
        """SIGTERM (no save: persistence is off) and wait for the exit."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


@contextlib.contextmanager
def small_tmpfs(mount: Path, size_bytes: int) -> Iterator[Path]:
    """A tmpfs of ``size_bytes`` mounted at ``mount`` (created) for the block, lazily unmounted after (its files
    go with it). Raises ``PermissionError`` when not root, ``OSError`` when ``mount`` refuses."""
    if os.geteuid() != 0:
        raise PermissionError("mounting a tmpfs needs root")
    mount.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(mount)], capture_output=True
    )
    if done.returncode != 0:
        raise OSError(f"mount -t tmpfs failed: {done.stderr.decode(errors='replace').strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)
