"""Signed job callbacks: the final job record POSTed to ``callback_url``, each attempt recorded.

Signature: ``X-Registrar-Signature: sha256=<hex HMAC-SHA256(tenant secret, f"{timestamp}." + body)>``
with ``X-Registrar-Timestamp`` (Unix seconds). Redirects are not followed and the host must still be
in ``REGISTRAR_CALLBACK_ALLOWED_HOSTS`` when the callback is sent (no open SSRF); the connection goes to
the very address that check resolved (:func:`service.callback_urls.pinned`), so DNS rebinding between the
check and the connection cannot reach an internal address.
"""

from __future__ import annotations

import hashlib
import hmac
import time

import httpx

from service import callback_urls
from service.schemas import JobPublic
from service.store import jobs as job_rows
from service.store.db import session_scope
from service.store.models import Delivery
from worker.context import WorkerContext


def sign(secret: str, timestamp: int, body: bytes) -> str:
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256)
    return f"sha256={mac.hexdigest()}"


def post_pinned(url: str, address: str, body: bytes, headers: dict[str, str], *, timeout_s: float) -> httpx.Response:
    """POST ``body`` to ``url`` over a connection to ``address`` (checked by the policy), redirects not followed."""
    request = callback_urls.pinned(url, address)
    with httpx.Client(timeout=timeout_s, follow_redirects=False) as client:
        return client.post(
            request.url,
            content=body,
            headers={**headers, "Host": request.host_header},
            extensions={"sni_hostname": request.sni_hostname},
        )


def deliver(ctx: WorkerContext, job_id: str, *, attempt: int) -> str:
    """One delivery attempt: ``"done"``, ``"retry"`` (transient failure) or ``"skip"`` (nothing to send)."""
    with session_scope(ctx.sessionmaker) as session:
        job = job_rows.by_id(session, job_id)
        if job is None or not job.callback_url or job.status not in job_rows.FINAL:
            return "skip"
        history = job_rows.deliveries(session, job_id)
        if any(d.delivered and d.status == job.status for d in history):
            return "skip"
        body = JobPublic.model_validate(job).model_dump_json().encode()
        url, status, tenant = job.callback_url, job.status, job.tenant
    record = Delivery(job_id=job_id, status=status, attempt=attempt)
    outcome = "retry"
    start = time.perf_counter()
    verdict = callback_urls.vet(url, ctx.settings.allowed_callback_hosts)
    if verdict.refusal is not None or verdict.address is None:
        record.error = f"not sent: {verdict.refusal}"
        outcome = "skip"
    else:
        timestamp = int(time.time())
        headers = {
            "Content-Type": "application/json",
            "User-Agent": "registrar-callback/1",
            "X-Registrar-Timestamp": str(timestamp),
            "X-Registrar-Signature": sign(ctx.settings.callback_secret(tenant), timestamp, body),
            "X-Registrar-Job": job_id,
            "X-Registrar-Attempt": str(attempt),
        }
        try:
            response = post_pinned(url, verdict.address, body, headers, timeout_s=ctx.settings.callback_timeout_s)
            record.response_status = response.status_code
            if 200 <= response.status_code < 300:
                record.delivered, outcome = True, "done"
            else:
                record.error = f"HTTP {response.status_code}"
        except httpx.HTTPError as exc:
            record.error = f"{type(exc).__name__}: {exc}"[:500]
        except Exception as exc:  # noqa: BLE001 - whatever happens, the attempt is recorded and not retried
            record.error = f"{type(exc).__name__}: {exc}"[:500]
            outcome = "skip"
    record.seconds = time.perf_counter() - start
    with session_scope(ctx.sessionmaker) as session:
        job_rows.record_delivery(session, record)
    return outcome
