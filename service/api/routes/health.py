"""Liveness, readiness (database, broker, storage) and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.concurrency import run_in_threadpool

from service import metrics
from service.problems import ProblemError
from service.store.db import ping

router = APIRouter(tags=["health"])


@router.get("/healthz", operation_id="healthz")
def healthz() -> dict[str, str]:
    """The process is up."""
    return {"status": "ok"}


@router.get("/readyz", operation_id="readyz", responses={503: {"description": "a dependency is unreachable"}})
async def readyz(request: Request) -> dict[str, dict[str, str]]:
    """Ready when the database answers, the broker accepts a connection and the store is writable."""
    state = request.app.state

    def check() -> dict[str, str]:
        out: dict[str, str] = {}
        try:
            ping(state.engine)
            out["database"] = "ok"
        except Exception as exc:  # noqa: BLE001
            out["database"] = f"unreachable: {type(exc).__name__}"
        try:
            with state.celery.connection_for_write() as conn:
                conn.ensure_connection(max_retries=1, timeout=2)
            out["broker"] = "ok"
        except Exception as exc:  # noqa: BLE001
            out["broker"] = f"unreachable: {type(exc).__name__}"
        out["storage"] = "ok" if state.store.writable() else "not writable"
        return out

    checks = await run_in_threadpool(check)
    if any(value != "ok" for value in checks.values()):
        detail = ", ".join(f"{k}: {v}" for k, v in checks.items() if v != "ok")
        raise ProblemError(503, "not-ready", detail, errors=[{"field": k, "reason": v} for k, v in checks.items()])
    return {"checks": checks}


@router.get("/metrics", operation_id="metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}})
async def prometheus(request: Request) -> Response:
    body = await run_in_threadpool(metrics.render, request.app.state.sessionmaker)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
