"""``/v1/jobs``: create (idempotent), list, read, follow (SSE), artifacts, cancel."""

from __future__ import annotations

import hashlib
import json
import logging
import uuid
from functools import partial
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import FileResponse, StreamingResponse
from sqlalchemy.exc import IntegrityError

from service import callback_urls
from service.api.deps import SessionDep, SettingsDep, StoreDep, TenantDep
from service.api.events import JobStreams
from service.api.reads import json_answer
from service.broker import send_callbacks, send_export
from service.config import Settings
from service.dicom.inputs import resolve_pacs_inputs
from service.problems import ProblemError
from service.schemas import (
    PER_VIEW_PARAMS,
    ArtifactPublic,
    ArtifactsPublic,
    CallbackSecretPublic,
    DsaMraJobCreate,
    ExportRequest,
    JobCreate,
    JobPublic,
    JobsPublic,
    JobStatus,
    StudyInputs,
    problem_responses,
)
from service.store import exports as export_rows
from service.store import images as image_rows
from service.store import job_reads, outbox
from service.store import jobs as job_rows
from service.store.artifacts import MEDIA_TYPES
from service.store.models import Job
from worker.pipelines import PIPELINES

router = APIRouter(prefix="/v1", tags=["jobs"])
log = logging.getLogger("registrar.jobs")
PROBLEMS = problem_responses(400, 401, 404, 409, 413, 422, 429, 502, 504)
#: Seconds a client told ``429 too-many-jobs`` waits before trying again.
RETRY_AFTER_S = 30


def _invalid(field: str, reason: str, code: str = "invalid-job") -> ProblemError:
    return ProblemError(422, code, f"{field}: {reason}", errors=[{"field": field, "reason": reason}])


def _idempotency_conflict() -> ProblemError:
    return ProblemError(409, "idempotency-conflict", "this Idempotency-Key was used with a different request")


def _check_callback(url: str, settings: Settings) -> None:
    reason = callback_urls.refusal(url, settings.allowed_callback_hosts)
    if reason is not None:
        code = "callback-not-allowed" if "REGISTRAR_CALLBACK" in reason or "internal" in reason else "invalid-job"
        raise _invalid("callback_url", reason, code)


def _check_active_jobs(session, tenant: str, settings: Settings) -> None:
    """At most ``max_active_jobs_per_tenant`` queued + running jobs per tenant: more waits (429)."""
    active = job_rows.count_active(session, tenant)
    if active >= settings.max_active_jobs_per_tenant:
        raise ProblemError(
            429,
            "too-many-jobs",
            f"{active} jobs are queued or running (the limit is {settings.max_active_jobs_per_tenant}); "
            "retry when some have finished",
            headers={"Retry-After": str(RETRY_AFTER_S)},
        )


def _resolve_inputs(pipeline: str, inputs: dict[str, Any], session, tenant: str) -> dict[str, str]:
    """Check ownership and image kinds of every image id among ``inputs`` (PACS references were checked on their
    node); returns role (``"dsa[0]"`` for views) -> image id."""
    spec = PIPELINES[pipeline]
    links: dict[str, str] = {}
    for role in spec.roles:
        value = inputs[role.name]
        ids = value if role.many else [value]
        for index, image_id in enumerate(ids):
            if not isinstance(image_id, str):
                continue  # a PACS series: the worker retrieves it and links its image
            field = f"inputs.{role.name}[{index}]" if role.many else f"inputs.{role.name}"
            row = image_rows.get(session, tenant, image_id)
            if row is None:
                raise _invalid(field, f"no image {image_id}", "unknown-image")
            if row.status != "ready":
                raise _invalid(field, f"image {image_id} is {row.status}, not ready", "image-not-ready")
            if row.kind != role.kind:
                raise _invalid(field, f"must be a {role.kind} image, got a {row.kind}", "wrong-image-kind")
            links[f"{role.name}[{index}]" if role.many else role.name] = image_id
    return links


def _check_views(body: DsaMraJobCreate, dsa: list[Any], session, tenant: str) -> None:
    """Per-view parameters have one entry per view (``dsa``, the job's views), and each stored view has its
    geometry (DICOM tags or params; a view still on a PACS is checked by the pipeline once retrieved)."""
    views = len(dsa)
    for name in PER_VIEW_PARAMS:
        value = getattr(body.params, name)
        if isinstance(value, list) and len(value) != views:
            raise _invalid(f"params.{name}", f"needs one entry per DSA view ({views}), got {len(value)}")
    markers = body.params.markers
    if markers is not None and len(markers.dsa_px) != views:
        raise _invalid("params.markers.dsa_px", f"needs one list per DSA view ({views}), got {len(markers.dsa_px)}")
    if body.params.geometry:
        return
    for index, image_id in enumerate(dsa):
        if not isinstance(image_id, str):
            continue
        carm = (image_rows.get(session, tenant, image_id).meta or {}).get("carm") or {}
        missing = [
            tag
            for key, tag in (
                ("source_detector_mm", "DistanceSourceToDetector (0018,1110)"),
                ("imager_pixel_spacing", "ImagerPixelSpacing (0018,1164)"),
            )
            if carm.get(key) is None
        ]
        if missing:
            reason = f"view {index} has no {' and no '.join(missing)}; give params.geometry (one entry per view)"
            raise ProblemError(
                422, "missing-geometry", reason, errors=[{"field": f"params.geometry[{index}]", "reason": reason}]
            )


def _check_export(nodes: list[str] | None, settings: Settings, tenant: str) -> None:
    """Every export node must be one the tenant may use (an unknown and a forbidden node answer alike)."""
    for index, name in enumerate(nodes or []):
        if settings.pacs_node(name, tenant) is None:
            raise _invalid(f"export[{index}]", f"no PACS node {name!r} (see GET /v1/pacs)", "unknown-pacs-node")


def submit(
    body: JobCreate,
    *,
    session,
    settings: Settings,
    tenant: str,
    enqueue,
    idempotency_key: str | None = None,
    route: str | None = None,
    study_instance_uid: str | None = None,
) -> Job:
    """Check ``body`` against the store (and its PACS references against their nodes: this blocks, so callers
    run it off the event loop) and queue the job (a ``POST /v1/jobs``, or a routing rule's job).

    The same ``idempotency_key`` with the same body returns the first job; ``enqueue(job_id)`` sends it.
    """
    inputs = resolve_pacs_inputs(body.pipeline, body.inputs, settings=settings, tenant=tenant)
    links = _resolve_inputs(body.pipeline, inputs, session, tenant)
    if isinstance(body, DsaMraJobCreate):
        _check_views(body, inputs["dsa"], session, tenant)
    if body.callback_url is not None:
        _check_callback(body.callback_url, settings)
    _check_export(body.export, settings, tenant)
    if isinstance(body.inputs, StudyInputs):
        study_instance_uid = study_instance_uid or body.inputs.study.study_instance_uid
    if idempotency_key is None or job_rows.by_idempotency_key(session, tenant, idempotency_key) is None:
        _check_active_jobs(session, tenant, settings)
    canonical = json.dumps(body.model_dump(mode="json", exclude_unset=True), sort_keys=True, separators=(",", ":"))
    new = job_rows.NewJob(
        tenant=tenant,
        pipeline=body.pipeline,
        inputs=inputs,
        params=body.params.model_dump(mode="json", exclude_unset=True),
        input_images=links,
        callback_url=body.callback_url,
        idempotency_key=idempotency_key,
        request_hash=hashlib.sha256(canonical.encode()).hexdigest(),
        max_attempts=settings.job_max_attempts,
        export=body.export,
        route=route,
        study_instance_uid=study_instance_uid,
    )
    try:
        job, created = job_rows.create(session, str(uuid.uuid4()), new)
        if created and body.export:
            export_rows.request(session, job.id, list(dict.fromkeys(body.export)))
        session.commit()
    except IntegrityError:
        # An input image deleted since it was checked (its foreign key failed): 422 naming it.
        # Or a concurrent request with the same Idempotency-Key inserted first: replay its job (or 409).
        session.rollback()
        _resolve_inputs(body.pipeline, inputs, session, tenant)
        if idempotency_key is None:
            raise
        first = job_rows.by_idempotency_key(session, tenant, idempotency_key)
        if first is None:
            raise
        if first.request_hash != new.request_hash:
            raise _idempotency_conflict() from None
        job, created = first, False
    except job_rows.IdempotencyConflict as exc:
        raise _idempotency_conflict() from exc
    if created:
        try:
            enqueue(job.id)
        except Exception:
            log.exception("could not enqueue job %s; the reaper will retry", job.id)
    return job


@router.post("/jobs", status_code=202, response_model=JobPublic, responses=PROBLEMS, operation_id="create_job")
def create_job(
    body: JobCreate,
    request: Request,
    response: Response,
    tenant: TenantDep,
    session: SessionDep,
    settings: SettingsDep,
    idempotency_key: Annotated[str | None, Header(max_length=255)] = None,
) -> JobPublic:
    """Queue a registration job. The same ``Idempotency-Key`` with the same body returns the same job."""
    job = submit(
        body,
        session=session,
        settings=settings,
        tenant=tenant,
        enqueue=request.app.state.enqueue,
        idempotency_key=idempotency_key,
    )
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return JobPublic.model_validate(job)


@router.post(
    "/jobs/{job_id}/export", status_code=202, response_model=JobPublic, responses=PROBLEMS, operation_id="export_job"
)
def export_job(
    job_id: str, body: ExportRequest, request: Request, tenant: TenantDep, session: SessionDep, settings: SettingsDep
) -> JobPublic:
    """Send a succeeded job's DICOM outputs again: to ``nodes``, or by default to its failed exports."""
    job = _owned(session, tenant, job_id)
    if job.status != "succeeded":
        raise ProblemError(409, "job-not-succeeded", f"job {job_id} is {job.status}; only a succeeded job exports")
    if body.nodes is None:
        nodes = [row.node for row in job.export_rows if row.status == "failed"]
    else:
        _check_export(body.nodes, settings, tenant)
        nodes = list(dict.fromkeys(body.nodes))
    if not nodes:
        raise ProblemError(409, "nothing-to-export", f"job {job_id} has no failed export; name nodes to send to")
    export_rows.request(session, job.id, nodes)
    session.commit()
    send_export(request.app.state.celery, job.id, nodes)
    session.refresh(job)
    return JobPublic.model_validate(job)


@router.get("/jobs", response_model=JobsPublic, responses=PROBLEMS, operation_id="list_jobs")
async def list_jobs(
    request: Request,
    tenant: TenantDep,
    status: JobStatus | None = None,
    pipeline: str | None = None,
    cursor: str | None = None,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
) -> Response:
    """The caller's jobs, newest first; pass ``next_cursor`` back as ``cursor`` for the next page."""
    try:
        records, next_cursor = await request.app.state.reads.run(
            partial(job_reads.page, tenant=tenant, status=status, pipeline=pipeline, cursor=cursor, limit=limit)
        )
    except ValueError as exc:
        raise _invalid("cursor", str(exc)) from exc
    return json_answer(JobsPublic(data=[JobPublic.model_validate(r) for r in records], next_cursor=next_cursor))


def _owned(session, tenant: str, job_id: str) -> Job:
    job = job_rows.get(session, tenant, job_id)
    if job is None:
        raise ProblemError(404, "not-found", f"no job {job_id}")
    return job


async def _read_owned(request: Request, tenant: str, job_id: str) -> dict[str, Any]:
    """The caller's job as a public-record dict, read on the read pool; ``404`` when it is not theirs."""
    record = await request.app.state.reads.run(job_reads.one, tenant, job_id)
    if record is None:
        raise ProblemError(404, "not-found", f"no job {job_id}")
    return record


@router.get("/jobs/{job_id}", response_model=JobPublic, responses=PROBLEMS, operation_id="get_job")
async def get_job(job_id: str, request: Request, tenant: TenantDep) -> Response:
    return json_answer(JobPublic.model_validate(await _read_owned(request, tenant, job_id)))


@router.delete(
    "/jobs/{job_id}",
    status_code=202,
    response_model=JobPublic,
    operation_id="cancel_job",
    responses={**PROBLEMS, 204: {"description": "a finished job: deleted with its result and artifacts"}},
)
def cancel_job(
    job_id: str, request: Request, tenant: TenantDep, session: SessionDep, store: StoreDep
) -> JobPublic | Response:
    """Cancel a queued job now or a running one at its next stage boundary (``202``); delete a finished one (``204``)."""
    job = _owned(session, tenant, job_id)
    if job.status in job_rows.FINAL:
        job_rows.delete(session, job)
        session.commit()
        store.delete_job(job_id)
        return Response(status_code=204)
    job = job_rows.request_cancel(session, job)
    session.commit()
    send_callbacks(request.app.state.celery, outbox.pending(session, [job_id]))  # cancelled while queued
    return JobPublic.model_validate(job)


@router.get(
    "/jobs/{job_id}/events",
    responses={
        **PROBLEMS,
        200: {"content": {"text/event-stream": {}}, "description": "status/progress events"},
        204: {"description": "Last-Event-ID names the final event of this job: nothing more will come"},
    },
    operation_id="job_events",
    response_class=StreamingResponse,
)
async def job_events(
    job_id: str,
    request: Request,
    tenant: TenantDep,
    last_event_id: Annotated[str | None, Header(max_length=255)] = None,
) -> Response:
    """Server-Sent Events: an ``update`` event per status/progress change, ending after a final status.

    A stream lasts at most ``REGISTRAR_SSE_MAX_DURATION_S``; reconnect with ``Last-Event-ID`` to go on
    from the last event seen. More than ``REGISTRAR_SSE_MAX_STREAMS_PER_TENANT`` open streams: ``429``.
    """
    await _read_owned(request, tenant, job_id)
    streams: JobStreams = request.app.state.streams
    streams.admit(tenant)
    try:
        watched = await streams.watch(job_id)
    except BaseException:
        streams.release(tenant, job_id)
        raise
    if watched.gone or (watched.final and watched.event_id == last_event_id):
        streams.release(tenant, job_id)
        if watched.gone:
            raise ProblemError(404, "not-found", f"no job {job_id}")
        return Response(status_code=204)
    return StreamingResponse(
        streams.stream(tenant, watched, job_id, last_event_id),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache"},
    )


@router.get(
    "/jobs/{job_id}/artifacts", response_model=ArtifactsPublic, responses=PROBLEMS, operation_id="list_artifacts"
)
def list_artifacts(job_id: str, tenant: TenantDep, session: SessionDep) -> ArtifactsPublic:
    _owned(session, tenant, job_id)
    rows = job_rows.artifacts(session, job_id)
    return ArtifactsPublic(
        data=[
            ArtifactPublic(
                name=r.name,
                media_type=r.media_type,
                size=r.size_bytes,
                sha256=r.sha256,
                url=f"/v1/jobs/{job_id}/artifacts/{r.name}",
            )
            for r in rows
        ]
    )


@router.get(
    "/jobs/{job_id}/artifacts/{name}",
    responses={
        **PROBLEMS,
        200: {
            "content": {media_type: {} for media_type in sorted(set(MEDIA_TYPES.values()))},
            "description": "the file, in the media type its name implies",
        },
    },
    response_class=FileResponse,
    operation_id="get_artifact",
)
def get_artifact(job_id: str, name: str, tenant: TenantDep, session: SessionDep, store: StoreDep) -> FileResponse:
    job = _owned(session, tenant, job_id)
    row = job_rows.artifact(session, job_id, name)
    path = store.artifact_path(job_id, job.artifact_attempt, name) if row is not None else None
    if path is None:
        raise ProblemError(404, "not-found", f"job {job_id} has no artifact {name!r}")
    return FileResponse(path, media_type=row.media_type, filename=name)


@router.get("/callback-secret", response_model=CallbackSecretPublic, responses=PROBLEMS, operation_id="callback_secret")
def callback_secret(tenant: TenantDep, settings: SettingsDep) -> CallbackSecretPublic:
    """The secret your callback receiver checks ``X-Registrar-Signature`` with (per tenant)."""
    return CallbackSecretPublic(secret=settings.callback_secret(tenant))
