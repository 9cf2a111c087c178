"""``registrar serve`` with its embedded worker: ready only once the worker's numba kernels are warm."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import httpx

from tests.integration.stack import Stack, free_port, reset_dir


def test_readiness_waits_for_the_workers_kernels(tmp_path):
    stack = Stack(
        data_dir=reset_dir(tmp_path / "s") / "data", broker_url="embedded", numba_cache_dir=tmp_path / "numba-cache"
    )
    port = free_port()
    stack.data_dir.mkdir(parents=True)
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
        env=stack.env(),
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            try:
                answer = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5)
            except httpx.HTTPError:
                time.sleep(0.2)
                continue
            if answer.status_code == 200:
                assert answer.json()["checks"]["worker"] == "ok"
                break
            worker = {e["field"]: e["reason"] for e in answer.json()["errors"]}.get("worker")
            seen.append(worker)
            time.sleep(0.2)
        else:
            raise AssertionError(f"never ready: {seen[-3:]}")
        markers = list((stack.data_dir / "workers").glob("*.ready"))
        assert markers, "the worker left no readiness marker"
        assert float(markers[0].read_text()) >= 0  # seconds its warm-up took
        assert "warming up" in seen or seen == [], seen
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(timeout=60)
