"""``/v1/dicomweb``: STOW-RS — DICOM instances stored as image records of the caller's tenant."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from service.api.deps import SessionDep, SettingsDep, StoreDep, TenantDep
from service.dicom.routing import route_received
from service.dicom.stow import DICOM_JSON, receive_instances, store_instances, stow_response
from service.schemas import problem_responses

router = APIRouter(prefix="/v1/dicomweb", tags=["dicomweb"])
PROBLEMS = problem_responses(400, 401, 413, 415, 507)
STOW_BODY = {
    "requestBody": {
        "required": True,
        "content": {'multipart/related; type="application/dicom"': {"schema": {"type": "string", "format": "binary"}}},
    }
}
STOW_ANSWERS: dict[int | str, dict[str, Any]] = {
    **PROBLEMS,
    **{
        code: {"description": text, "content": {DICOM_JSON: {}}}
        for code, text in (
            (200, "every instance stored"),
            (202, "some instances stored, the others failed"),
            (409, "no instance stored"),
        )
    },
}


async def _stow(
    request: Request, tenant: str, session, settings, store, study_instance_uid: str | None
) -> JSONResponse:
    folder = await run_in_threadpool(store.new_staging_dir)
    try:
        files = await receive_instances(request, settings=settings, folder=folder)
        outcome = await store_instances(
            files,
            folder=folder,
            tenant=tenant,
            settings=settings,
            store=store,
            session=session,
            study_instance_uid=study_instance_uid,
        )
    finally:
        await run_in_threadpool(store.remove_staging, folder)
    for study in sorted(outcome.studies):  # the series of one request are complete: its studies are stable
        await run_in_threadpool(route_received, request.app.state, tenant, study, None)
    status, body = stow_response(outcome)
    return JSONResponse(body, status_code=status, media_type=DICOM_JSON)


@router.post(
    "/studies", responses=STOW_ANSWERS, openapi_extra=STOW_BODY, operation_id="stow_rs", response_class=JSONResponse
)
async def stow_rs(
    request: Request, tenant: TenantDep, session: SessionDep, settings: SettingsDep, store: StoreDep
) -> JSONResponse:
    """Store DICOM instances (PS3.18 STOW-RS); each complete series becomes an image record, validated as an upload."""
    return await _stow(request, tenant, session, settings, store, None)


@router.post(
    "/studies/{study_instance_uid}",
    responses=STOW_ANSWERS,
    openapi_extra=STOW_BODY,
    operation_id="stow_rs_study",
    response_class=JSONResponse,
)
async def stow_rs_study(
    study_instance_uid: str,
    request: Request,
    tenant: TenantDep,
    session: SessionDep,
    settings: SettingsDep,
    store: StoreDep,
) -> JSONResponse:
    """STOW-RS into one study: instances of any other study fail (FailureReason A900)."""
    return await _stow(request, tenant, session, settings, store, study_instance_uid)
