"""``/v1/images``: upload (streamed, validated), read and delete image records."""

from __future__ import annotations

import shutil

from fastapi import APIRouter, Request, Response

from service.api.deps import SessionDep, SettingsDep, StoreDep, TenantDep
from service.problems import ProblemError
from service.schemas import ImagePublic, Problem
from service.store import images as image_rows
from service.store.models import Image
from service.uploads import ingest_upload, receive

router = APIRouter(prefix="/v1/images", tags=["images"])
PROBLEMS = {code: {"model": Problem, "content": {"application/problem+json": {}}} for code in (400, 401, 404, 409, 413, 415, 422)}

UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["files"],
                    "properties": {
                        "files": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "one NIfTI (.nii/.nii.gz), the DICOM files of one series, or one .zip of them",
                        }
                    },
                }
            }
        },
    }
}


def to_public(row: Image) -> ImagePublic:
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
        number_of_frames=int(meta.get("number_of_frames", 1)),
        carm=meta.get("carm"),
        created_at=row.created_at,
    )


@router.post("", status_code=201, response_model=ImagePublic, responses=PROBLEMS, openapi_extra=UPLOAD_BODY,
             operation_id="upload_image")
async def upload_image(request: Request, tenant: TenantDep, session: SessionDep, settings: SettingsDep,
                       store: StoreDep) -> ImagePublic:
    """Upload one image: a NIfTI, the DICOM files of one series, or a zip of them (multipart field ``files``)."""
    from worker.imaging.meta import meta_to_json

    staged = await receive(request, settings=settings, store=store)
    try:
        stored = await ingest_upload(staged, settings=settings, store=store)
    finally:
        shutil.rmtree(staged.folder, ignore_errors=True)
    meta = stored.meta
    row = Image(
        id=stored.image_id,
        tenant=tenant,
        kind=meta.kind,
        modality=meta.modality,
        meta=meta_to_json(meta),
        sha256=staged.sha256,
        size_bytes=staged.total_bytes,
        n_files=stored.n_files,
        series_instance_uid=meta.series_instance_uid,
    )
    try:
        session.add(row)
        session.commit()
    except BaseException:
        session.rollback()
        store.delete_image(stored.image_id)
        raise
    return to_public(row)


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
    if image_rows.in_use(session, image_id):
        raise ProblemError(409, "image-in-use", f"image {image_id} is an input of a queued or running job")
    image_rows.delete(session, row)
    session.commit()
    store.delete_image(image_id)
    return Response(status_code=204)
