"""Thin Celery tasks: claim the job in the database, run its pipeline in a scratch directory, store outputs.

Every task is idempotent: a redelivered message whose job is already claimed, finished or cancelled
does nothing. Job state lives in the database; the broker carries only ``{"job_id": …}``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import time
import traceback
from collections.abc import Callable
from datetime import timedelta
from typing import Any, TypeVar

from celery import current_app, shared_task
from celery.exceptions import SoftTimeLimitExceeded
from celery.signals import worker_process_init, worker_process_shutdown
from sqlalchemy.exc import DBAPIError

from service.broker import send_callback, send_callbacks, send_export
from service.problems import ProblemError, image_problem_status, problem, time_limit_problem
from service.schemas import RunJob
from service.store import jobs as job_rows
from service.store import outbox, ready_markers
from service.store.db import database_unreachable, session_scope
from service.store.models import utcnow
from worker.context import WorkerContext, context
from worker.imaging.errors import resource_error
from worker.retrieve import retrieve_inputs

log = logging.getLogger("registrar.worker")
OUTAGE_RETRY_S = 0.5  # seconds between tries of a running job's database write while the database is unreachable
T = TypeVar("T")


@worker_process_init.connect
def warm_up_kernels(**_: Any) -> None:
    """Compile, or load from the cache, every numba kernel before this pool child takes its first job.

    A first job would otherwise spend seconds (from the cache) to a minute (empty cache) compiling, and
    another second importing the pipelines' modules.
    Runs after the fork, in the child that will run the jobs (numba's threads never start before a
    fork), and starts this child's heartbeat process. Then leaves ``<host>-<pid>.ready`` in the data folder's
    ``workers/`` (:mod:`service.store.ready_markers`), which ``/readyz`` of ``registrar serve`` waits for.
    """
    from worker.kernels.warmup import warm_up
    from worker.pipelines import PIPELINES

    seconds = warm_up()
    for spec in PIPELINES.values():  # their imports (SimpleITK, scipy, matplotlib …) not in the first job either
        spec.load_run()
    log.info(
        "numba kernels warm in %.1f s (%s)",
        seconds["total"],
        ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items() if k != "total"),
    )
    settings = current_app.conf.registrar_settings
    context(settings).heartbeat.start()  # before the first job, so its first beat is not late
    ready_markers.write_marker(settings.workers_dir, seconds["total"])


@worker_process_shutdown.connect
def remove_ready_marker(**_: Any) -> None:
    """This pool child exits cleanly: its readiness marker goes with it (a killed one's stops counting)."""
    ready_markers.remove_marker(current_app.conf.registrar_settings.workers_dir)


def _through_outage(ctx: WorkerContext, job_id: str, write: Callable[[bool], T]) -> T:
    """``write(retrying)``, a running job's database write, tried again every ``OUTAGE_RETRY_S`` while the database
    is unreachable, for up to the heartbeat timeout after the first failure (then, or on any other error, it raises).

    An outage shorter than that costs the job nothing: its heartbeat process beats again once the database is
    back, before the reaper may call the attempt lost. ``retrying`` is False on the first try only.
    """
    give_up: float | None = None  # monotonic seconds, set at the first failure
    while True:
        try:
            return write(give_up is not None)
        except DBAPIError as exc:
            if not database_unreachable(exc):
                raise
            if give_up is None:
                give_up = time.monotonic() + ctx.settings.heartbeat_timeout_s
                log.warning("job %s: database unreachable (%s); trying again", job_id, type(exc.orig).__name__)
            elif time.monotonic() > give_up:
                raise
            time.sleep(OUTAGE_RETRY_S)


def _reporter(ctx: WorkerContext, job_id: str):
    from worker.pipelines.errors import Cancelled

    def report(stage: str, fraction: float) -> None:
        def write(_retrying: bool) -> bool | None:
            with session_scope(ctx.sessionmaker) as session:
                return job_rows.set_progress(session, job_id, ctx.worker_id, stage, fraction)

        cancel = _through_outage(ctx, job_id, write)
        if cancel is None or cancel:
            raise Cancelled(stage)

    return report


def _load_inputs(ctx: WorkerContext, job_id: str, job_inputs: dict[str, Any]):
    from worker.imaging.canonical import load_canonical
    from worker.imaging.meta import meta_from_json
    from worker.pipelines.base import PipelineInput

    with session_scope(ctx.sessionmaker) as session:
        links = job_rows.input_images(session, job_id)

    def one(role: str) -> PipelineInput:
        if role not in links:
            raise LookupError(role)
        image_id, meta = links[role]
        return PipelineInput(
            image=load_canonical(ctx.store.image_path(image_id)),
            meta=meta_from_json(meta),
            dicom_files=ctx.store.image_dicom_files(image_id),
        )

    inputs: dict[str, Any] = {}
    for name, value in job_inputs.items():
        inputs[name] = [one(f"{name}[{i}]") for i in range(len(value))] if isinstance(value, list) else one(name)
    return inputs


def _finish(ctx: WorkerContext, job_id: str, attempt: int, **values: Any) -> bool:
    """Write the final state with its callback's outbox row (if this worker's ``attempt`` still owns the job), then
    send it. Lasts through a short database outage (:func:`_through_outage`); a try after a failed one also owns
    the job when the failed one's commit went through unheard."""

    def write(retrying: bool) -> tuple[bool, list[str]]:
        with session_scope(ctx.sessionmaker) as session:
            owned = job_rows.finish(session, job_id, ctx.worker_id, **values) or (
                retrying and job_rows.finished_by(session, job_id, ctx.worker_id, attempt)
            )
            return owned, outbox.pending(session, [job_id]) if owned else []

    owned, due = _through_outage(ctx, job_id, write)
    send_callbacks(current_app, due)
    return owned


@shared_task(name="registrar.run_job", acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def run_job(**payload: Any) -> None:
    """Run one job by id (payload: :class:`service.schemas.RunJob`)."""
    from worker.pipelines import PIPELINES
    from worker.pipelines.base import Progress
    from worker.pipelines.errors import Cancelled, PipelineError

    job_id = RunJob.model_validate(payload).job_id
    settings = current_app.conf.registrar_settings
    ctx = context(settings)
    stale_before = utcnow() - timedelta(seconds=settings.heartbeat_timeout_s)
    with session_scope(ctx.sessionmaker) as session:
        job = job_rows.claim(
            session, job_id, ctx.worker_id, stale_before=stale_before, hard_limit_s=settings.job_hard_time_limit_s
        )
        if job is None:
            log.info("job %s not claimable (taken, finished, cancelled or out of attempts); message dropped", job_id)
            return
        pipeline, inputs_json, params_json, attempt = job.pipeline, job.inputs, job.params, job.attempts
        export = bool(job.export)
    log.info("job %s attempt %d: %s", job_id, attempt, pipeline)
    ctx.heartbeat.beat_for(job_id, ctx.worker_id)
    workdir = ctx.store.work_dir(job_id, attempt)
    console = io.StringIO()
    progress = Progress(_reporter(ctx, job_id))
    cwd = os.getcwd()
    finished = False
    try:
        spec = PIPELINES[pipeline]
        params = spec.load_params_model().model_validate(params_json)
        retrieve_inputs(ctx, job_id, progress)  # inputs named by PACS reference (stage "retrieving")
        progress("loading", 0.0)
        inputs = _load_inputs(ctx, job_id, inputs_json)
        os.chdir(workdir)  # anything that writes into the working directory (elastix) writes into scratch
        out = workdir / "out"
        out.mkdir()
        with contextlib.redirect_stdout(console):
            outcome = spec.load_run()(inputs, params, progress, out)
        result = spec.result_document({**outcome.summary, "artifacts": [a.name for a in outcome.artifacts]})
        progress("storing", 0.99)
        files = [(a.name, a.path, a.media_type) for a in outcome.artifacts]
        stored = ctx.store.put_job_artifacts(job_id, attempt, files)
        finished = _finish(
            ctx,
            job_id,
            attempt,
            status="succeeded",
            result=result,
            log=console.getvalue()[-200_000:],
            stage_seconds=progress.stage_seconds,
            artifacts=(attempt, stored),
        )
        if finished:  # the row names this set now: earlier attempts' sets go
            ctx.store.keep_only_attempt(job_id, attempt)
        else:  # another attempt owns the job: what this one stored is never served
            ctx.store.delete_attempt(job_id, attempt)
        if finished and export:
            send_export(current_app, job_id, None)
    except Cancelled:
        finished = _finish(ctx, job_id, attempt, status="cancelled", log=console.getvalue()[-200_000:])
    except SoftTimeLimitExceeded:
        log.warning("job %s failed: it reached its time limit of %d s", job_id, settings.job_time_limit_s)
        finished = _finish(
            ctx,
            job_id,
            attempt,
            status="failed",
            error=time_limit_problem(settings.job_time_limit_s),
            log=console.getvalue()[-200_000:],
        )
    except ProblemError as exc:  # a PACS input could not be retrieved (worker.retrieve)
        finished = _finish(ctx, job_id, attempt, status="failed", log=console.getvalue()[-200_000:], error=exc.body)
    except PipelineError as exc:
        errors = [{"field": exc.field, "reason": exc.detail}] if exc.field else []
        finished = _finish(
            ctx,
            job_id,
            attempt,
            status="failed",
            log=console.getvalue()[-200_000:],
            error=problem(422, exc.code, exc.detail, errors=errors + exc.errors),
        )
    except Exception as exc:
        if isinstance(exc, DBAPIError) and database_unreachable(exc):
            # the outage outlasted _through_outage: no failed state is written (the job is not at fault); the
            # reaper re-queues the attempt once the database is back and the heartbeat is stale
            raise
        refusal = resource_error(exc) if isinstance(exc, OSError) else None
        if refusal is None:
            log.exception("job %s failed unexpectedly", job_id)
            error = problem(500, "internal-error", "the pipeline failed unexpectedly; see the job log")
        else:  # the disk or the descriptors ran out: the job fails with a clear problem, not a bug report
            log.warning("job %s failed: %s", job_id, refusal.detail)
            error = problem(image_problem_status(refusal.code), refusal.code, refusal.detail)
        finished = _finish(
            ctx,
            job_id,
            attempt,
            status="failed",
            error=error,
            log=(console.getvalue() + "\n" + traceback.format_exc())[-200_000:],
        )
    finally:
        os.chdir(cwd)
        ctx.heartbeat.stop()
        # The owner of the final state also clears scratch left by earlier attempts whose worker died.
        shutil.rmtree(workdir.parent if finished else workdir, ignore_errors=True)


@shared_task(name="registrar.deliver_callback", bind=True, acks_late=True, ignore_result=True)
def deliver_callback(self, *, delivery_id: str) -> None:
    """POST the final job record of outbox row ``delivery_id`` to its ``callback_url``, signed; retried with backoff."""
    from worker.callbacks import deliver

    ctx = context(current_app.conf.registrar_settings)
    retry_in = deliver(ctx, delivery_id)
    if retry_in is not None:
        send_callback(current_app, delivery_id, countdown=retry_in)


__all__ = ["deliver_callback", "run_job"]
