"""``registrar.run_job`` in-process on SQLite, with a stand-in pipeline: time limits and lost claims.

The task runs as a Celery worker's pool child would run it (``run_job.run``); the stand-in pipeline
stands where the registration would, so each test can put a fault at an exact point of a job's life.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from typing import Any

import numba
import pytest
from celery.exceptions import SoftTimeLimitExceeded
from pydantic import BaseModel
from sqlalchemy import select, text
from sqlalchemy.exc import OperationalError

import worker.tasks as tasks
from service import broker, reaper
from service.broker import make_celery
from service.store import jobs as job_rows
from service.store.artifacts import ArtifactStore, sha256_file
from service.store.db import make_engine, make_sessionmaker, upgrade
from service.store.models import CallbackOutbox, Job, utcnow
from tests.service.conftest import make_settings
from worker.context import WorkerContext
from worker.heartbeat import HeartbeatProcess
from worker.pipelines import PIPELINES
from worker.pipelines.base import Artifact, PipelineResult


class _NoParams(BaseModel):
    pass


@dataclass
class _StandIn:
    """A pipeline spec whose run is ``body(out)``, returning the artifacts it names."""

    body: Callable[[Path], list[Artifact]]

    def load_params_model(self) -> type[BaseModel]:
        return _NoParams

    def result_document(self, document: dict[str, Any]) -> dict[str, Any]:
        return document  # the stand-in promises no result fields

    def load_run(self) -> Callable[..., PipelineResult]:
        def run(inputs: Any, params: Any, progress: Any, out: Path) -> PipelineResult:
            return PipelineResult(summary={}, artifacts=self.body(out))

        return run


class _Receiver(BaseHTTPRequestHandler):
    """A callback receiver answering ``status``; records ``(headers, body)`` of every POST."""

    received: list[tuple[dict[str, str], bytes]]
    status = 200

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers["Content-Length"]))
        type(self).received.append((dict(self.headers), body))
        self.send_response(type(self).status)
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        pass


@pytest.fixture
def receiver():
    _Receiver.received, _Receiver.status = [], 200
    server = HTTPServer(("127.0.0.1", 0), _Receiver)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    thread.join()


@pytest.fixture
def worker(tmp_path, monkeypatch, receiver):
    """A worker context on a migrated SQLite database (``worker[0]``; tests swap in another worker's).

    Callback messages are recorded in ``worker.sent`` instead of going to a broker.
    """
    settings = make_settings(
        tmp_path / "data",
        heartbeat_interval_s=0.1,
        heartbeat_timeout_s=60,
        callback_allowed_hosts=f"127.0.0.1:{receiver.server_port}",
    )
    settings.ensure_dirs()
    engine = make_engine(settings.resolved_database_url)
    upgrade(engine)
    heartbeat = HeartbeatProcess(settings.resolved_database_url, settings.heartbeat_interval_s)
    heartbeat.start()  # as worker_process_init does
    ctx = WorkerContext(settings, make_sessionmaker(engine), ArtifactStore(settings.data_dir), "w1", heartbeat)
    current = _Current([ctx])
    monkeypatch.setattr(tasks, "context", lambda _settings: current[0])
    monkeypatch.setattr(broker, "send_callback", lambda _app, delivery_id, **_: current.sent.append(delivery_id))
    monkeypatch.setattr(tasks, "send_callback", broker.send_callback)
    make_celery(settings)  # the current app: run_job reads its settings from it
    yield current
    heartbeat.close()
    engine.dispose()


class _Current(list):
    """``[the worker context run_job uses]``, and the callback messages sent."""

    def __init__(self, contexts: list[WorkerContext]) -> None:
        super().__init__(contexts)
        self.sent: list[str] = []


def _job(ctx: WorkerContext, callback_url: str | None = None) -> str:
    job_id = str(uuid.uuid4())
    new = job_rows.NewJob(
        tenant="t",
        pipeline="pet-ct",
        inputs={},
        params={},
        input_images={},
        callback_url=callback_url,
        idempotency_key=None,
        request_hash="h",
        max_attempts=3,
    )
    with ctx.sessionmaker() as session:
        job_rows.create(session, job_id, new)
        session.commit()
    return job_id


def _row(ctx: WorkerContext, job_id: str) -> Job:
    with ctx.sessionmaker() as session:
        return session.get(Job, job_id)


def test_the_soft_time_limit_fails_the_job_once_with_a_time_limit_problem(worker, monkeypatch):
    ctx = worker[0]
    job_id = _job(ctx)

    def overruns(out: Path) -> list[Artifact]:
        raise SoftTimeLimitExceeded

    monkeypatch.setitem(PIPELINES, "pet-ct", _StandIn(overruns))
    tasks.run_job.run(job_id=job_id)
    job = _row(ctx, job_id)
    assert job.status == "failed" and job.attempts == 1
    assert job.error["type"].endswith(":time-limit") and job.error["status"] == 504
    assert str(ctx.settings.job_time_limit_s) in job.error["detail"]
    assert not (ctx.settings.data_dir / "work" / job_id).exists()


def _writes(folder: Path, tag: str) -> Callable[[Path], list[Artifact]]:
    """A pipeline body whose one artifact, ``result.txt``, holds ``tag``."""

    def body(out: Path) -> list[Artifact]:
        path = folder / f"{tag}.txt"
        path.write_text(tag)
        return [Artifact("result.txt", path, "text/plain")]

    return body


def test_a_worker_that_lost_its_claim_cannot_replace_the_owners_artifacts(worker, monkeypatch, tmp_path):
    """w1 stalls right after reporting ``storing``; w2 takes the job over and finishes it; then w1 stores."""
    from service.api.job_results import artifact_file

    w1 = worker[0]
    w2 = replace(w1, worker_id="w2")
    job_id = _job(w1, callback_url="http://127.0.0.1:9/hook")
    outputs = tmp_path / "outputs"
    outputs.mkdir()
    monkeypatch.setitem(PIPELINES, "pet-ct", _StandIn(_writes(outputs, "attempt-1")))

    def take_over() -> None:
        with w1.sessionmaker() as session:
            session.get(Job, job_id).heartbeat_at = utcnow() - timedelta(seconds=120)
            session.commit()
        worker[0] = w2
        monkeypatch.setitem(PIPELINES, "pet-ct", _StandIn(_writes(outputs, "attempt-2")))
        tasks.run_job.run(job_id=job_id)
        worker[0] = w1

    reporter = tasks._reporter

    def stalls_after_storing(ctx, job_id_):
        report = reporter(ctx, job_id_)

        def wrapped(stage: str, fraction: float) -> None:
            report(stage, fraction)
            if ctx.worker_id == "w1" and stage == "storing":
                take_over()

        return wrapped

    monkeypatch.setattr(tasks, "_reporter", stalls_after_storing)
    tasks.run_job.run(job_id=job_id)
    job = _row(w1, job_id)
    assert job.status == "succeeded" and job.worker_id == "w2" and job.attempts == 2
    served = artifact_file(w1.store, job, "result.txt")
    assert served.read_text() == "attempt-2"
    with w1.sessionmaker() as session:
        (row,) = job_rows.artifacts(session, job_id)
    assert row.sha256 == sha256_file(outputs / "attempt-2.txt") and row.size_bytes == len("attempt-2")
    kept = sorted(p.read_text() for p in (w1.settings.data_dir / "artifacts" / job_id).rglob("*") if p.is_file())
    assert kept == ["attempt-2"]  # the zombie's set is not left behind either
    (row,) = _outbox(w1, job_id)  # one callback: the owner's; the zombie's fenced finish queued none
    assert row.status == "succeeded" and worker.sent == [row.id]


@numba.njit(cache=False)
def _holds_the_gil(n: int) -> float:
    """``n`` steps of a recurrence in nopython mode without ``nogil``: the GIL is held throughout, like the kernels."""
    x = 0.5
    for _ in range(n):
        x = 3.9 * x * (1.0 - x)
    return x


@pytest.mark.slow  # seconds: a subprocess, a compile or a timed wait; make test runs it
def test_the_heartbeat_keeps_beating_while_a_kernel_holds_the_gil(worker, monkeypatch):
    """Every heartbeat write is logged by a trigger; none may be missing for the length of the kernel call."""
    ctx = worker[0]
    job_id = _job(ctx)
    with ctx.sessionmaker() as session:
        session.execute(text("CREATE TABLE beats (at TEXT)"))
        session.execute(
            text(
                "CREATE TRIGGER log_beat AFTER UPDATE OF heartbeat_at ON jobs "
                "BEGIN INSERT INTO beats VALUES (new.heartbeat_at); END"
            )
        )
        session.commit()
    _holds_the_gil(10)  # compiled before the job starts
    start = time.perf_counter()
    _holds_the_gil(10_000_000)
    steps = int(10_000_000 * 3.0 / (time.perf_counter() - start))  # about 3 s
    window: list[datetime] = []

    def kernel(out: Path) -> list[Artifact]:
        window.append(utcnow())
        _holds_the_gil(steps)
        window.append(utcnow())
        return []

    monkeypatch.setitem(PIPELINES, "pet-ct", _StandIn(kernel))
    tasks.run_job.run(job_id=job_id)
    assert _row(ctx, job_id).status == "succeeded"
    with ctx.sessionmaker() as session:
        beats = [datetime.fromisoformat(at).replace(tzinfo=UTC) for at in session.scalars(text("SELECT at FROM beats"))]
    start_at, end_at = window
    inside = sorted(b for b in beats if start_at < b < end_at)
    marks = [start_at, *inside, end_at]
    longest_gap = max((b - a).total_seconds() for a, b in zip(marks, marks[1:], strict=False))
    call_s = (end_at - start_at).total_seconds()
    assert call_s > 1.0
    assert longest_gap < call_s / 2, (longest_gap, call_s, len(inside))


def _outbox(ctx: WorkerContext, job_id: str) -> list[CallbackOutbox]:
    with ctx.sessionmaker() as session:
        return list(session.scalars(select(CallbackOutbox).where(CallbackOutbox.job_id == job_id)))


def _hook(receiver) -> str:
    return f"http://127.0.0.1:{receiver.server_port}/hook"


def _check_signed(ctx: WorkerContext, headers: dict[str, str], body: bytes, delivery_id: str) -> None:
    """Both signatures as a receiver checks them, with the tenant's secret."""
    secret = ctx.settings.callback_secret("t").encode()
    stamp = headers["X-Registrar-Timestamp"]
    mac = hmac.new(secret, f"{stamp}.".encode() + body, hashlib.sha256).hexdigest()
    assert headers["X-Registrar-Signature"] == f"sha256={mac}"
    assert headers["X-Registrar-Delivery"] == delivery_id
    mac = hmac.new(secret, f"{stamp}.{delivery_id}.".encode() + body, hashlib.sha256).hexdigest()
    assert headers["X-Registrar-Delivery-Signature"] == f"sha256={mac}"


def _cancelled_while_queued(ctx: WorkerContext, receiver) -> tuple[str, CallbackOutbox]:
    """A job with a callback URL cancelled before any worker took it, and its one outbox row."""
    job_id = _job(ctx, callback_url=_hook(receiver))
    with ctx.sessionmaker() as session:
        job_rows.request_cancel(session, session.get(Job, job_id))
        session.commit()
    (row,) = _outbox(ctx, job_id)
    return job_id, row


def test_a_job_cancelled_while_queued_gets_its_callback_once(worker, receiver):
    ctx = worker[0]
    job_id, row = _cancelled_while_queued(ctx, receiver)
    assert row.status == "cancelled" and row.state == "pending"
    tasks.deliver_callback.run(delivery_id=row.id)
    tasks.deliver_callback.run(delivery_id=row.id)  # a duplicate message sends nothing
    (headers, body), *more = _Receiver.received
    assert more == [] and json.loads(body)["status"] == "cancelled"
    _check_signed(ctx, headers, body, row.id)
    assert [r.state for r in _outbox(ctx, job_id)] == ["delivered"]


def test_a_broker_outage_at_finish_loses_no_callback(worker, receiver, monkeypatch, tmp_path):
    ctx = worker[0]
    job_id = _job(ctx, callback_url=_hook(receiver))
    monkeypatch.setitem(PIPELINES, "pet-ct", _StandIn(lambda out: []))

    def broker_down(*args: Any, **kwargs: Any) -> None:
        raise ConnectionError("broker unreachable")

    monkeypatch.setattr(broker, "send_callback", broker_down)
    tasks.run_job.run(job_id=job_id)
    assert _row(ctx, job_id).status == "succeeded" and _Receiver.received == []
    (row,) = _outbox(ctx, job_id)
    with ctx.sessionmaker() as session:  # the broker is back after requeue_after_s
        session.get(CallbackOutbox, row.id).sent_at = utcnow() - timedelta(seconds=ctx.settings.requeue_after_s + 1)
        session.commit()
    relayed: list[str] = []
    reaper.reap_once(ctx.sessionmaker, ctx.settings, enqueue=relayed.append, notify=relayed.append, store=ctx.store)
    assert relayed == [row.id]
    reaper.reap_once(ctx.sessionmaker, ctx.settings, enqueue=relayed.append, notify=relayed.append, store=ctx.store)
    assert relayed == [row.id]  # sent again once, not on every pass
    tasks.deliver_callback.run(delivery_id=row.id)
    ((headers, body),) = _Receiver.received
    assert json.loads(body)["status"] == "succeeded" and headers["X-Registrar-Delivery"] == row.id


def test_a_failed_delivery_is_retried_with_the_same_delivery_id(worker, receiver):
    ctx = worker[0]
    job_id, row = _cancelled_while_queued(ctx, receiver)
    _Receiver.status = 503
    tasks.deliver_callback.run(delivery_id=row.id)
    assert worker.sent == [row.id]  # the retry, with its countdown
    tasks.deliver_callback.run(delivery_id=row.id)  # too early: not due yet
    assert len(_Receiver.received) == 1
    with ctx.sessionmaker() as session:
        session.get(CallbackOutbox, row.id).next_at = utcnow()
        session.commit()
    _Receiver.status = 200
    tasks.deliver_callback.run(delivery_id=row.id)
    ids = [headers["X-Registrar-Delivery"] for headers, _ in _Receiver.received]
    assert ids == [row.id, row.id]
    with ctx.sessionmaker() as session:
        history = job_rows.deliveries(session, job_id)
    assert [(d.attempt, d.response_status, d.delivered) for d in history] == [(1, 503, False), (2, 200, True)]


def _database_down() -> OperationalError:
    return OperationalError("UPDATE jobs", {}, Exception("server closed the connection unexpectedly"))


def test_a_database_outage_mid_run_costs_the_job_nothing(worker, monkeypatch, tmp_path):
    """The progress writes fail for a while (the database restarts): the job waits them out and succeeds on its
    first attempt."""
    ctx = worker[0]
    job_id = _job(ctx)
    monkeypatch.setattr(tasks, "OUTAGE_RETRY_S", 0.01)
    monkeypatch.setitem(PIPELINES, "pet-ct", _StandIn(_writes(tmp_path, "only")))
    set_progress, failures = job_rows.set_progress, []

    def restarting(*args: Any, **kwargs: Any) -> bool | None:
        if len(failures) < 5:
            failures.append(args[3])
            raise _database_down()
        return set_progress(*args, **kwargs)

    monkeypatch.setattr(job_rows, "set_progress", restarting)
    tasks.run_job.run(job_id=job_id)
    job = _row(ctx, job_id)
    assert failures and job.status == "succeeded" and job.attempts == 1 and job.error is None


def test_a_finish_committed_unheard_keeps_its_artifacts(worker, monkeypatch, tmp_path):
    """The finish commits, then the connection drops before the worker hears it: the try after it finds its own
    final state and keeps the artifact set the row names (a worker that thought it lost the job would delete it)."""
    ctx = worker[0]
    job_id = _job(ctx)
    monkeypatch.setattr(tasks, "OUTAGE_RETRY_S", 0.01)
    monkeypatch.setitem(PIPELINES, "pet-ct", _StandIn(_writes(tmp_path, "only")))
    finish, tries = job_rows.finish, []

    def commits_unheard(session: Any, *args: Any, **kwargs: Any) -> bool:
        tries.append(args[0])
        if len(tries) == 1:
            with ctx.sessionmaker() as other:
                assert finish(other, *args, **kwargs)
                other.commit()
            raise _database_down()
        return finish(session, *args, **kwargs)

    monkeypatch.setattr(job_rows, "finish", commits_unheard)
    tasks.run_job.run(job_id=job_id)
    job = _row(ctx, job_id)
    assert len(tries) == 2 and job.status == "succeeded" and job.attempts == 1
    assert (ctx.store.attempt_dir(job_id, 1) / "result.txt").read_text() == "only"


def test_an_outage_longer_than_the_heartbeat_timeout_leaves_the_attempt_to_the_reaper(worker, monkeypatch, tmp_path):
    """Past the heartbeat timeout the worker gives up without writing a failure: the job is not at fault, and
    the reaper re-queues it once the database is back."""
    ctx = replace(worker[0], settings=worker[0].settings.model_copy(update={"heartbeat_timeout_s": 0.1}))
    worker[0] = ctx
    job_id = _job(ctx)
    monkeypatch.setattr(tasks, "OUTAGE_RETRY_S", 0.01)
    monkeypatch.setitem(PIPELINES, "pet-ct", _StandIn(_writes(tmp_path, "only")))

    def down(*args: Any, **kwargs: Any) -> bool | None:
        raise _database_down()

    monkeypatch.setattr(job_rows, "set_progress", down)
    with pytest.raises(OperationalError):
        tasks.run_job.run(job_id=job_id)
    job = _row(ctx, job_id)
    assert job.status == "running" and job.attempts == 1 and job.error is None
