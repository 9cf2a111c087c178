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
import socket
import threading
import traceback
from datetime import timedelta
from typing import Any

from celery import current_app, shared_task
from celery.signals import worker_process_init

from service.broker import send_callback, send_export
from service.problems import ProblemError, image_problem_status, problem
from service.schemas import RunJob
from service.store import jobs as job_rows
from service.store.db import session_scope
from service.store.models import utcnow
from worker.context import WorkerContext, context
from worker.imaging.errors import resource_error
from worker.retrieve import retrieve_inputs

log = logging.getLogger("registrar.worker")


class _Heartbeat(threading.Thread):
    """Refreshes the job's heartbeat every ``interval`` seconds while the pipeline runs."""

    def __init__(self, ctx: WorkerContext, job_id: str) -> None:
        super().__init__(daemon=True, name=f"heartbeat-{job_id}")
        self.ctx, self.job_id = ctx, job_id
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.ctx.settings.heartbeat_interval_s):
            try:
                with session_scope(self.ctx.sessionmaker) as session:
                    job_rows.heartbeat(session, self.job_id, self.ctx.worker_id)
            except Exception:
                log.warning("heartbeat failed for job %s", self.job_id, exc_info=True)


@worker_process_init.connect
def warm_up_kernels(**_: Any) -> None:
    """Compile, or load from the cache, every numba kernel before this pool child takes its first job.

    A first job would otherwise spend seconds (from the cache) to a minute (empty cache) compiling.
    Runs after the fork, in the child that will run the jobs (numba's threads never start before a
    fork). Then leaves ``<host>-<pid>.ready`` in the data folder's ``workers/``, which ``/readyz`` of
    ``registrar serve`` waits for.
    """
    from worker.kernels.warmup import warm_up

    seconds = warm_up()
    log.info(
        "numba kernels warm in %.1f s (%s)",
        seconds["total"],
        ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items() if k != "total"),
    )
    folder = current_app.conf.registrar_settings.workers_dir
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{socket.gethostname()}-{os.getpid()}.ready").write_text(f"{seconds['total']:.3f}\n")


def _reporter(ctx: WorkerContext, job_id: str):
    from worker.pipelines.errors import Cancelled

    def report(stage: str, fraction: float) -> None:
        with session_scope(ctx.sessionmaker) as session:
            cancel = job_rows.set_progress(session, job_id, ctx.worker_id, stage, fraction)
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


def _finish(ctx: WorkerContext, job_id: str, **values: Any) -> bool:
    """Write the final state (if this worker still owns the job) and queue its callback."""
    with session_scope(ctx.sessionmaker) as session:
        owned = job_rows.finish(session, job_id, ctx.worker_id, **values)
    send_callback(current_app, job_id)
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
        job = job_rows.claim(session, job_id, ctx.worker_id, stale_before=stale_before)
        if job is None:
            log.info("job %s not claimable (taken, finished, cancelled or out of attempts); message dropped", job_id)
            return
        pipeline, inputs_json, params_json, attempt = job.pipeline, job.inputs, job.params, job.attempts
        export = bool(job.export)
    log.info("job %s attempt %d: %s", job_id, attempt, pipeline)
    beat = _Heartbeat(ctx, job_id)
    beat.start()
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
        progress("storing", 0.99)
        stored = ctx.store.put_job_artifacts(job_id, [(a.name, a.path, a.media_type) for a in outcome.artifacts])
        with session_scope(ctx.sessionmaker) as session:
            job_rows.replace_artifacts(session, job_id, stored)
        result = {**outcome.summary, "artifacts": [f.name for f in stored]}
        finished = _finish(
            ctx,
            job_id,
            status="succeeded",
            result=result,
            log=console.getvalue()[-200_000:],
            stage_seconds=progress.stage_seconds,
        )
        if finished and export:
            send_export(current_app, job_id, None)
    except Cancelled:
        finished = _finish(ctx, job_id, status="cancelled", log=console.getvalue()[-200_000:])
    except ProblemError as exc:  # a PACS input could not be retrieved (worker.retrieve)
        finished = _finish(ctx, job_id, status="failed", log=console.getvalue()[-200_000:], error=exc.body)
    except PipelineError as exc:
        errors = [{"field": exc.field, "reason": exc.detail}] if exc.field else []
        finished = _finish(
            ctx,
            job_id,
            status="failed",
            log=console.getvalue()[-200_000:],
            error=problem(422, exc.code, exc.detail, errors=errors + exc.errors),
        )
    except Exception as exc:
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
            status="failed",
            error=error,
            log=(console.getvalue() + "\n" + traceback.format_exc())[-200_000:],
        )
    finally:
        os.chdir(cwd)
        beat.stopped.set()
        # The owner of the final state also clears scratch left by earlier attempts whose worker died.
        shutil.rmtree(workdir.parent if finished else workdir, ignore_errors=True)


@shared_task(name="registrar.deliver_callback", bind=True, acks_late=True, ignore_result=True)
def deliver_callback(self, *, job_id: str, attempt: int = 1) -> None:
    """POST the final job record to its ``callback_url``, signed; retried with exponential backoff."""
    from worker.callbacks import deliver

    settings = current_app.conf.registrar_settings
    ctx = context(settings)
    outcome = deliver(ctx, job_id, attempt=attempt)
    if outcome == "retry" and attempt < settings.callback_max_attempts:
        delay = settings.callback_backoff_s * 2 ** (attempt - 1)
        send_callback(current_app, job_id, attempt=attempt + 1, countdown=delay)


__all__ = ["deliver_callback", "run_job"]
