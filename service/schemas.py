"""Request and response models (``…Create``, ``…Public``, ``…sPublic``) and the task payload."""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_serializer

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


def rfc3339(value: datetime | None) -> str | None:
    """RFC 3339 UTC timestamps; SQLite hands back naive datetimes, which are UTC here."""
    if value is None:
        return None
    if value.tzinfo is None:
        value = value.replace(tzinfo=timezone.utc)
    return value.astimezone(timezone.utc).isoformat().replace("+00:00", "Z")


class Problem(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    type: str
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[dict[str, Any]] | None = None


class ImagePublic(BaseModel):
    """An uploaded image. ``size``/``spacing``/``origin`` in (x, y[, z]) order; mm; LPS as ITK reads it."""

    id: str
    kind: Literal["volume", "projection"]
    modality: str
    size: list[int]
    spacing: list[float]
    origin: list[float]
    direction: list[float]
    sha256: str
    series_instance_uid: str | None = None
    study_instance_uid: str | None = None
    number_of_frames: int = 1
    carm: dict[str, Any] | None = Field(
        default=None,
        description="X-ray view geometry read from DICOM XA/XRF: source_detector_mm (0018,1110), source_patient_mm "
        "(0018,1111), imager_pixel_spacing [dv, du] (0018,1164), primary/secondary_angle_deg (0018,1510/1511)",
    )
    created_at: datetime

    @field_serializer("created_at")
    def _ts(self, value: datetime) -> str | None:
        return rfc3339(value)


class ImagesPublic(BaseModel):
    data: list[ImagePublic]
    next_cursor: str | None = None


class PacsNodePublic(BaseModel):
    """A PACS node the caller may use; ``status`` ∈ online, degraded (some probes failed), offline."""

    name: str
    dicomweb_url: str | None = None
    ae_title: str | None = None
    host: str | None = None
    port: int | None = None
    status: Literal["online", "degraded", "offline"]
    checks: list[str] = Field(default_factory=list, description="each probe's outcome (QIDO-RS, C-ECHO)")


class PacsNodesPublic(BaseModel):
    data: list[PacsNodePublic]


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    pipeline: Literal["pet-ct", "dsa-mra"]
    inputs: dict[str, str | list[str]] = Field(
        description="pet-ct: {fixed: CT image id, moving: PET image id}; dsa-mra: {mra: id, dsa: [id, …]}"
    )
    params: dict[str, Any] = Field(default_factory=dict, description="pipeline parameters (see the contract)")
    callback_url: str | None = Field(
        default=None, description="POSTed the job record, HMAC-signed, on each final status (host must be allowed)"
    )
    export: list[str] | None = Field(
        default=None, description="PACS nodes (GET /v1/pacs) the job's DICOM outputs are sent to after success"
    )


class ExportRecord(BaseModel):
    """The job's DICOM outputs sent to one PACS node (STOW-RS or C-STORE), retried with backoff."""

    node: str
    status: Literal["pending", "sending", "sent", "retrying", "failed"]
    attempts: int
    sop_instance_uids: list[str] = Field(default_factory=list, description="instances the node stored")
    error: str | None = None


class ExportRequest(BaseModel):
    """``POST /v1/jobs/{id}/export``: send again to ``nodes`` (default: the job's failed exports)."""

    model_config = ConfigDict(extra="forbid")

    nodes: list[str] | None = None


class JobProgress(BaseModel):
    stage: str
    fraction: float


class DeliveryPublic(BaseModel):
    status: str
    attempt: int
    response_status: int | None
    error: str | None
    delivered: bool
    sent_at: datetime

    @field_serializer("sent_at")
    def _ts(self, value: datetime) -> str | None:
        return rfc3339(value)


class JobPublic(BaseModel):
    id: str
    pipeline: str
    status: JobStatus
    progress: JobProgress
    inputs: dict[str, Any]
    params: dict[str, Any]
    attempts: int
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    result: dict[str, Any] | None = None
    error: Problem | None = None
    callback_url: str | None = None
    deliveries: list[DeliveryPublic] = Field(default_factory=list)
    export: list[str] | None = None
    exports: list[ExportRecord] = Field(default_factory=list)
    route: str | None = Field(default=None, description="the routing rule that created the job")
    study_instance_uid: str | None = Field(default=None, description="the study a routed job ran on")

    @field_serializer("created_at", "started_at", "finished_at")
    def _ts(self, value: datetime | None) -> str | None:
        return rfc3339(value)


class JobsPublic(BaseModel):
    data: list[JobPublic]
    next_cursor: str | None = None


class ArtifactPublic(BaseModel):
    name: str
    media_type: str
    size: int
    sha256: str
    url: str


class ArtifactsPublic(BaseModel):
    data: list[ArtifactPublic]


class CallbackSecretPublic(BaseModel):
    """The caller's secret for checking ``X-Registrar-Signature`` on callbacks."""

    secret: str
    algorithm: Literal["HMAC-SHA256"] = "HMAC-SHA256"
    signed_message: str = "{X-Registrar-Timestamp}.{raw request body}"


class RunJob(BaseModel):
    """The only thing a task message carries: pixels never travel through the broker."""

    job_id: str


def job_public(job: Any, deliveries: Any = ()) -> JobPublic:
    """The public record of a job row (and its callback deliveries)."""
    return JobPublic(
        id=job.id,
        pipeline=job.pipeline,
        status=job.status,
        progress=JobProgress(stage=job.progress_stage, fraction=job.progress_fraction),
        inputs=job.inputs,
        params=job.params,
        attempts=job.attempts,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        result=job.result if job.status == "succeeded" else None,
        error=job.error if job.status == "failed" else None,
        callback_url=job.callback_url,
        deliveries=[
            DeliveryPublic(status=d.status, attempt=d.attempt, response_status=d.response_status, error=d.error,
                           delivered=d.delivered, sent_at=d.sent_at)
            for d in deliveries
        ],
        export=job.export,
        exports=[
            ExportRecord(node=e.node, status=e.status, attempts=e.attempts, sop_instance_uids=e.sop_instance_uids,
                         error=e.error)
            for e in job.export_rows
        ],
        route=job.route,
        study_instance_uid=job.study_instance_uid,
    )
