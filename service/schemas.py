"""Request and response models (``…Create``, ``…Public``, ``…sPublic``) and the task payload."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    SerializeAsAny,
    SkipValidation,
    Tag,
    TypeAdapter,
    field_serializer,
    field_validator,
    model_validator,
)

from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.result import DsaMraResult
from worker.pipelines.pet_ct.params import PetCtParams
from worker.pipelines.pet_ct.result import PetCtResult

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


def rfc3339(value: datetime | None) -> str | None:
    """RFC 3339 UTC timestamps; SQLite hands back naive datetimes, which are UTC here."""
    if value is None:
        return None
    if value.tzinfo is None:
        value = value.replace(tzinfo=UTC)
    return value.astimezone(UTC).isoformat().replace("+00:00", "Z")


class Problem(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    type: str
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[dict[str, Any]] | None = None


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """A route's OpenAPI ``responses``: a :class:`Problem` document for each of ``statuses``, and for 503,
    which every route that reads or writes the database answers while it is unreachable
    (``database-unavailable``, with ``Retry-After``)."""
    return {code: {"model": Problem, "content": {"application/problem+json": {}}} for code in sorted({*statuses, 503})}


class ImagePublic(BaseModel):
    """An uploaded image. ``size``/``spacing``/``origin`` in (x, y[, z]) order; mm; LPS as ITK reads it.

    ``status`` ``ready``; an upload sent with ``Prefer: respond-async`` is ``pending`` (no geometry yet) until
    it becomes ``ready`` or ``failed`` (``error``: the problem the synchronous upload would have answered).
    """

    id: str
    status: Literal["pending", "ready", "failed"] = "ready"
    error: dict[str, Any] | None = Field(default=None, description="a failed image's problem (RFC 9457)")
    kind: Literal["volume", "projection"] | None
    modality: str | None
    size: list[int] | None
    spacing: list[float] | None
    origin: list[float] | None
    direction: list[float] | None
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


ImageId = Annotated[str, Field(min_length=1, max_length=64, description="an image id from POST /v1/images")]
#: DSA views one job may register at once.
MAX_VIEWS = 8
#: Parameters given once per DSA view, in the order of ``inputs.dsa``.
PER_VIEW_PARAMS = ("geometry", "initial_transform", "dsa_seed")


class _JobCreateBase(BaseModel):
    model_config = ConfigDict(extra="forbid")

    callback_url: str | None = Field(
        default=None,
        max_length=2048,
        description="POSTed the job record, HMAC-signed, on each final status (host must be allowed)",
    )
    export: list[str] | None = Field(
        default=None, description="PACS nodes (GET /v1/pacs) the job's DICOM outputs are sent to after success"
    )


class ExportRecord(BaseModel):
    """The job's DICOM outputs sent to one PACS node (STOW-RS or C-STORE), retried with backoff."""

    model_config = ConfigDict(from_attributes=True)

    node: str
    status: Literal["pending", "sending", "sent", "retrying", "failed"]
    attempts: int
    sop_instance_uids: list[str] = Field(default_factory=list, description="instances the node stored")
    error: str | None = None


class ExportRequest(BaseModel):
    """``POST /v1/jobs/{id}/export``: send again to ``nodes`` (default: the job's failed exports)."""

    model_config = ConfigDict(extra="forbid")

    nodes: list[str] | None = None


DicomUid = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[0-9]+(\.[0-9]+)*$")]
PacsName = Annotated[str, Field(min_length=1, max_length=64, description="a PACS node (GET /v1/pacs)")]


class PacsSeries(BaseModel):
    """A series on a PACS node, by reference: checked on the node when the job is created, retrieved by the worker
    (WADO-RS, or C-MOVE to the service's SCP for a DIMSE-only node) and validated like an upload before it runs."""

    model_config = ConfigDict(extra="forbid")

    pacs: PacsName
    series_instance_uid: DicomUid


class PacsStudy(BaseModel):
    """A study on a PACS node whose series fill the roles by modality."""

    model_config = ConfigDict(extra="forbid")

    pacs: PacsName
    study_instance_uid: DicomUid


def _image_input_tag(value: Any) -> str:
    return "pacs-series" if isinstance(value, dict | PacsSeries) else "image-id"


#: Anywhere a job takes an image: an image id, or a series on a PACS node. (The union's tags, like those of
#: the inputs unions below, are dropped from validation errors' field names: ``service.problems.INPUT_UNION_TAGS``.)
ImageInput = Annotated[
    Annotated[ImageId, Tag("image-id")] | Annotated[PacsSeries, Tag("pacs-series")],
    Discriminator(_image_input_tag),
]


class StudyInputs(BaseModel):
    """Every role from one study on a PACS node, by modality: pet-ct CT → fixed, PT → moving; dsa-mra MR → mra,
    every XA/RF → dsa in acquisition order. A study that does not give one series per role is a 422
    ``ambiguous-study`` listing the candidates."""

    model_config = ConfigDict(extra="forbid")

    study: PacsStudy


def _inputs_tag(value: Any) -> str:
    return "by-study" if isinstance(value, StudyInputs) or (isinstance(value, dict) and "study" in value) else "by-role"


class PetCtInputs(BaseModel):
    model_config = ConfigDict(extra="forbid")

    fixed: ImageInput = Field(description="the CT volume")
    moving: ImageInput = Field(description="the PET volume")


class DsaMraInputs(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mra: ImageInput = Field(description="the MR angiography volume")
    dsa: list[ImageInput] = Field(min_length=1, max_length=MAX_VIEWS, description="the DSA projections, one per view")


class PetCtJobCreate(_JobCreateBase):
    """A ``pet-ct`` job: register the PET (``moving``) onto the CT (``fixed``)."""

    pipeline: Literal["pet-ct"]
    inputs: Annotated[
        Annotated[PetCtInputs, Tag("by-role")] | Annotated[StudyInputs, Tag("by-study")], Discriminator(_inputs_tag)
    ]
    params: PetCtParams = Field(default_factory=PetCtParams)


class DsaMraJobCreate(_JobCreateBase):
    """A ``dsa-mra`` job: register the MRA to each DSA view's C-arm frame."""

    pipeline: Literal["dsa-mra"]
    inputs: Annotated[
        Annotated[DsaMraInputs, Tag("by-role")] | Annotated[StudyInputs, Tag("by-study")], Discriminator(_inputs_tag)
    ]
    params: DsaMraParams = Field(default_factory=DsaMraParams)


#: ``POST /v1/jobs``: one model per pipeline, told apart by ``pipeline``; ``params`` fully typed.
JobCreate = Annotated[PetCtJobCreate | DsaMraJobCreate, Field(discriminator="pipeline")]
#: Validates a job body built in the service itself (a routing rule's job).
JOB_CREATE: TypeAdapter[PetCtJobCreate | DsaMraJobCreate] = TypeAdapter(JobCreate)


class JobProgress(BaseModel):
    stage: str
    fraction: float


class DeliveryPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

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
    """The public job record, read straight from the job row (``JobPublic.model_validate(row, from_attributes=True)``).

    ``result`` is shown only once the job succeeded and ``error`` only when it failed. Its schema is the
    pipeline's typed result model; a read returns what the worker stored, which that model already accepted
    when it was stored (``PipelineSpec.result_document``), so a read neither validates it again nor fails on it.
    """

    model_config = ConfigDict(from_attributes=True)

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
    result: SkipValidation[SerializeAsAny[PetCtResult | DsaMraResult]] | None = Field(
        default=None, description="PetCtResult for pet-ct jobs, DsaMraResult for dsa-mra jobs"
    )
    error: Problem | None = None
    callback_url: str | None = None
    deliveries: list[DeliveryPublic] = Field(default_factory=list)
    export: list[str] | None = None
    exports: list[ExportRecord] = Field(default_factory=list, validation_alias="export_rows")
    route: str | None = Field(default=None, description="the routing rule that created the job")
    study_instance_uid: str | None = Field(
        default=None, description="the study a routed job, or a job given a study input, ran on"
    )

    @field_serializer("created_at", "started_at", "finished_at")
    def _ts(self, value: datetime | None) -> str | None:
        return rfc3339(value)

    @model_validator(mode="after")
    def _final_fields(self) -> JobPublic:
        if self.status != "succeeded":
            self.result = None
        if self.status != "failed":
            self.error = None
        return self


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


# -- viewer: slices and navigation ----------------------------------------------------------------


class SlicePlane(BaseModel):
    count: int = Field(description="slices in this plane: the CT size along the plane's normal index axis")
    centre: int = Field(description="slice index through the fusion centre (what fusion_<plane>.png shows)")
    url: str = Field(description="URL template of one slice; replace {index}")


class SlicesPublic(BaseModel):
    """What ``/v1/jobs/{id}/slices/{plane}/{index}`` can show for this pet-ct job."""

    planes: dict[str, SlicePlane]
    layers: list[str]
    alpha_ct: float
    alpha_pet: float


Pixel = Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)]


class NavigateCreate(BaseModel):
    """A pixel ``[u, v]`` (column, row; 0-based, centres at integers) of DSA view ``view``, optionally its match in ``match_view``.

    ``match_px`` is one pixel ``[u, v]`` (``[[u, v]]`` is accepted too); ``match_view`` may be left out
    when the job has exactly two views.
    """

    model_config = ConfigDict(extra="forbid")

    view: int = Field(ge=0)
    point_px: Pixel
    match_px: Pixel | Annotated[list[Pixel], Field(min_length=1, max_length=1)] | None = None
    match_view: int | None = Field(default=None, ge=0)

    @field_validator("match_px")
    @classmethod
    def _one_pixel(cls, value: list | None) -> list[float] | None:
        return value[0] if value and isinstance(value[0], list) else value


class EpipolarLine(BaseModel):
    """Line ``a·u + b·v + c = 0`` in view ``view``'s pixels, ``a² + b² = 1`` (so ``|a·u + b·v + c|`` is a distance in pixels)."""

    view: int
    a: float
    b: float
    c: float


class ViewPixel(BaseModel):
    view: int
    u: float
    v: float


class NavigatePublic(BaseModel):
    """Where a DSA pixel leads: its epipolar line in every other view, the MRA point along its ray, the triangulated match."""

    epipolar_lines: list[EpipolarLine]
    mra_point_mm: list[float] | None = Field(
        default=None,
        description="most intense MRA voxel along the pixel's ray (LPS mm); absent when the ray misses the MRA",
    )
    mra_point_index: list[float] | None = Field(
        default=None, description="that point as a continuous MRA voxel index (i, j, k)"
    )
    mra_point_px: list[ViewPixel] | None = Field(default=None, description="that point projected into every view")
    mra_point_mip_px: list[float] | None = Field(
        default=None, description="that point on the job's MIP (mip_selection.png), [u, v] pixels"
    )
    triangulated_mm: list[float] | None = Field(
        default=None, description="DLT triangulation of point_px and match_px (LPS mm)"
    )
    residual_px: list[float] | None = Field(
        default=None, description="re-projection error of triangulated_mm in view and match_view (pixels)"
    )
