"""``/v1/images``: upload (streamed, validated), list, read and delete image records."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from service.api.deps import SessionDep, SettingsDep, StoreDep, TenantDep
from service.problems import ProblemError
from service.schemas import ImagePublic, ImagesPublic, problem_responses
from service.store import images as image_rows
from service.store.models import Image
from service.uploads import UPLOAD_MEDIA_TYPES, pending_image, receive, record_image, settle_pending

router = APIRouter(prefix="/v1/images", tags=["images"])
PROBLEMS = problem_responses(400, 401, 404, 409, 413, 415, 422, 507)

UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["files"],
                    "additionalProperties": False,  # any other field is refused (422 unexpected-field)
                    "properties": {
                        "files": {
                            "type": "array",
                            "minItems": 1,
                            "items": {"type": "string", "format": "binary", "minLength": 1},
                            "description": "one NIfTI (.nii/.nii.gz), the DICOM files of one series, or one .zip of them",
                        }
                    },
                },
                "encoding": {"files": {"contentType": ", ".join(sorted(UPLOAD_MEDIA_TYPES))}},
            }
        },
    }
}


def to_public(row: Image) -> ImagePublic:
    if row.status != "ready":  # pending or failed: no geometry
        return ImagePublic(
            id=row.id,
            status=row.status,
            error=row.error,
            kind=None,
            modality=None,
            size=None,
            spacing=None,
            origin=None,
            direction=None,
            sha256=row.sha256,
            created_at=row.created_at,
        )
    meta = row.meta
    return ImagePublic(
        id=row.id,
        kind=row.kind,
        modality=row.modality,
        size=list(meta["size"]),
        spacing=list(meta["spacing"]),
        origin=list(meta["origin"]),
        direction=list(meta["direction"]),
        sha256=row.sha256,
        series_instance_uid=row.series_instance_uid,
        study_instance_uid=row.study_instance_uid,
        number_of_frames=int(meta.get("number_of_frames", 1)),
        carm=meta.get("carm"),
        created_at=row.created_at,
    )


def wants_async(prefer: str | None) -> bool:
    """Whether a ``Prefer`` header (RFC 7240) asks for ``respond-async``."""
    tokens = (part.split(";")[0].strip().lower() for part in (prefer or "").split(","))
    return "respond-async" in tokens


@router.post(
    "",
    status_code=201,
    response_model=ImagePublic,
    responses={**PROBLEMS, 202: {"model": ImagePublic, "description": "Prefer: respond-async: a pending image"}},
    openapi_extra=UPLOAD_BODY,
    operation_id="upload_image",
)
async def upload_image(
    request: Request,
    response: Response,
    tenant: TenantDep,
    session: SessionDep,
    settings: SettingsDep,
    store: StoreDep,
    prefer: Annotated[str | None, Header()] = None,
) -> ImagePublic:
    """Upload one image: a NIfTI, the DICOM files of one series, or a zip of them (multipart field ``files``).

    With ``Prefer: respond-async`` the answer comes once the files are received: ``202``, ``Location`` and a
    ``pending`` image that becomes ``ready``, or ``failed`` with the problem this request would have answered.
    """
    staged = await receive(request, settings=settings, store=store)
    if wants_async(prefer):
        try:
            row = pending_image(staged, tenant=tenant)
            await run_in_threadpool(image_rows.commit_new, session, row, store)
        except BaseException:
            await run_in_threadpool(store.remove_staging, staged.folder)
            raise
        factory = request.app.state.sessionmaker
        task = asyncio.create_task(settle_pending(staged, row.id, factory=factory, settings=settings, store=store))
        ingests: set[asyncio.Task] = request.app.state.ingests
        ingests.add(task)  # held until done: the loop keeps only weak references to tasks
        task.add_done_callback(ingests.discard)
        response.status_code = 202
        response.headers["Location"] = f"/v1/images/{row.id}"
        response.headers["Preference-Applied"] = "respond-async"
        return to_public(row)
    try:
        row = await record_image(staged, tenant=tenant, session=session, settings=settings, store=store)
    finally:  # file work runs off the event loop: other requests keep being served
        await run_in_threadpool(store.remove_staging, staged.folder)
    return to_public(row)


@router.get("", response_model=ImagesPublic, responses=PROBLEMS, operation_id="list_images")
def list_images(
    tenant: TenantDep,
    session: SessionDep,
    study_instance_uid: Annotated[str | None, Query(max_length=64)] = None,
    series_instance_uid: Annotated[str | None, Query(max_length=64)] = None,
    modality: Annotated[str | None, Query(max_length=16)] = None,
    cursor: str | None = None,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
) -> ImagesPublic:
    """The caller's images, newest first; pass ``next_cursor`` back as ``cursor`` for the next page."""
    try:
        rows, next_cursor = image_rows.list_page(
            session,
            tenant,
            study_instance_uid=study_instance_uid,
            series_instance_uid=series_instance_uid,
            modality=modality,
            cursor=cursor,
            limit=limit,
        )
    except ValueError as exc:
        raise ProblemError(
            422, "invalid-cursor", f"cursor: {exc}", errors=[{"field": "cursor", "reason": str(exc)}]
        ) from exc
    return ImagesPublic(data=[to_public(row) for row in rows], next_cursor=next_cursor)


def _owned(session, tenant: str, image_id: str) -> Image:
    row = image_rows.get(session, tenant, image_id)
    if row is None:
        raise ProblemError(404, "not-found", f"no image {image_id}")
    return row


@router.get("/{image_id}", response_model=ImagePublic, responses=PROBLEMS, operation_id="get_image")
def get_image(image_id: str, tenant: TenantDep, session: SessionDep) -> ImagePublic:
    return to_public(_owned(session, tenant, image_id))


@router.delete("/{image_id}", status_code=204, responses=PROBLEMS, operation_id="delete_image")
def delete_image(image_id: str, tenant: TenantDep, session: SessionDep, store: StoreDep) -> Response:
    """Delete the image; refused with 409 while a queued or running job uses it."""
    row = _owned(session, tenant, image_id)
    if row.status == "pending":
        raise ProblemError(409, "image-pending", f"image {image_id} is still being validated; delete it once it is not")
    in_use = ProblemError(409, "image-in-use", f"image {image_id} is an input of a queued or running job")
    if image_rows.in_use(session, image_id):
        raise in_use
    try:
        image_rows.delete(session, row)
        session.commit()
    except image_rows.ImageInUse as exc:  # a job taking it was created since the check
        raise in_use from exc
    store.delete_image(image_id)
    return Response(status_code=204)
