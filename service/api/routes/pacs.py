"""``GET /v1/pacs``: the PACS nodes the caller may use, each with a live status."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from service.api.deps import SettingsDep, TenantDep
from service.dicom.nodes import nodes_status
from service.schemas import PacsNodePublic, PacsNodesPublic, Problem

router = APIRouter(prefix="/v1", tags=["pacs"])
PROBLEMS = {401: {"model": Problem, "content": {"application/problem+json": {}}}}


@router.get("/pacs", response_model=PacsNodesPublic, responses=PROBLEMS, operation_id="list_pacs_nodes")
async def list_pacs_nodes(tenant: TenantDep, settings: SettingsDep) -> PacsNodesPublic:
    """Nodes listed for the caller's tenant in ``REGISTRAR_PACS_NODES``; ``status`` from a QIDO-RS probe / C-ECHO now."""
    nodes = [n for n in settings.pacs_node_list if tenant in n.tenants]
    states = await run_in_threadpool(nodes_status, nodes, calling_ae=settings.dicom_ae)
    return PacsNodesPublic(
        data=[
            PacsNodePublic(
                name=n.name, dicomweb_url=n.dicomweb_url, ae_title=n.ae_title, host=n.host, port=n.port, **state
            )
            for n, state in zip(nodes, states, strict=True)
        ]
    )
