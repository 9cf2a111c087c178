"""Liveness, readiness (database, broker, storage) and Prometheus metrics."""

from __future__ import annotations

import hmac
import time

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.concurrency import run_in_threadpool

from service import metrics
from service.problems import ProblemError
from service.schemas import problem_responses
from service.store.db import ping
from service.store.ready_markers import any_warm

router = APIRouter(tags=["health"])


@router.get("/healthz", operation_id="healthz")
async def healthz() -> dict[str, str]:  # async: answered on the event loop, no thread-pool hop
    """The process is up."""
    return {"status": "ok"}


#: Seconds a readiness answer is reused: probes every few seconds from several balancers must not each
#: open a broker connection and write a probe file.
READY_CACHE_S = 1.0


@router.get("/readyz", operation_id="readyz", responses=problem_responses())
async def readyz(request: Request) -> dict[str, dict[str, str]]:
    """Ready when the database answers, the broker accepts a connection and the store is writable."""
    state = request.app.state
    cached = getattr(state, "ready_cache", None)
    if cached is not None and time.monotonic() - cached[0] < READY_CACHE_S:
        checks = cached[1]
    else:
        checks = await run_in_threadpool(_check, state)
        state.ready_cache = (time.monotonic(), checks)
    if any(value != "ok" for value in checks.values()):
        detail = ", ".join(f"{k}: {v}" for k, v in checks.items() if v != "ok")
        raise ProblemError(503, "not-ready", detail, errors=[{"field": k, "reason": v} for k, v in checks.items()])
    return {"checks": checks}


def _check(state) -> dict[str, str]:
    """Each dependency's state: ``"ok"`` or why not (the exception's type, never its text)."""

    out: dict[str, str] = {}
    try:
        ping(state.engine)
        out["database"] = "ok"
    except Exception as exc:  # noqa: BLE001 - any failure means not ready
        out["database"] = f"unreachable: {type(exc).__name__}"
    try:
        with state.celery.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=2)
        out["broker"] = "ok"
    except Exception as exc:  # noqa: BLE001 - any failure means not ready
        out["broker"] = f"unreachable: {type(exc).__name__}"
    out["storage"] = "ok" if state.store.writable() else "not writable"
    if state.settings.ready_needs_worker:
        # a live worker process marked itself warm (kernels compiled or loaded): service.store.ready_markers
        out["worker"] = "ok" if any_warm(state.settings.workers_dir, state.started_at) else "warming up"
    return out


@router.get(
    "/metrics",
    operation_id="metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}},
)
async def prometheus(request: Request) -> Response:
    """Job counts per status, queue depth and stage durations; behind ``REGISTRAR_METRICS_TOKEN`` when set."""
    token = request.app.state.settings.metrics_token
    if token is not None:
        scheme, _, presented = request.headers.get("authorization", "").partition(" ")
        expected = token.get_secret_value().encode()
        if scheme.lower() != "bearer" or not hmac.compare_digest(presented.strip().encode(), expected):
            raise ProblemError(
                401,
                "unauthorized",
                "send Authorization: Bearer <metrics token>",
                headers={"WWW-Authenticate": "Bearer"},
            )
    body = await run_in_threadpool(metrics.render, request.app.state.sessionmaker)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
