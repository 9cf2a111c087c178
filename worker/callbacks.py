"""Signed job callbacks: the final job record POSTed to ``callback_url``, each attempt recorded.

Signature: ``X-Registrar-Signature: sha256=<hex HMAC-SHA256(tenant secret, f"{timestamp}." + body)>``
with ``X-Registrar-Timestamp`` (Unix seconds). ``X-Registrar-Delivery`` is the delivery id (the same on every
retry of one announcement: receivers drop repeats by it), signed with the body in
``X-Registrar-Delivery-Signature: sha256=<hex HMAC-SHA256(secret, f"{timestamp}.{delivery id}." + body)>``.
Redirects are not followed and the host must still be in ``REGISTRAR_CALLBACK_ALLOWED_HOSTS`` when the
callback is sent (no open SSRF); the connection goes to the very address that check resolved
(:func:`service.callback_urls.pinned`), so DNS rebinding between the check and the connection cannot reach
an internal address.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from datetime import timedelta

import httpx

from service import callback_urls
from service.schemas import JobPublic
from service.store import jobs as job_rows
from service.store import outbox
from service.store.db import session_scope
from service.store.models import Delivery, utcnow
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


def sign_delivery(secret: str, timestamp: int, delivery_id: str, body: bytes) -> str:
    """``X-Registrar-Delivery-Signature``: the delivery id signed with the timestamp and the body."""
    return sign(secret, timestamp, f"{delivery_id}.".encode() + body)


def deliver(ctx: WorkerContext, delivery_id: str) -> float | None:
    """One attempt at the outbox row ``delivery_id``; returns the seconds until the next attempt, None when done.

    Nothing is sent when the row is delivered, failed, not due or taken by another attempt (a duplicate
    message); the lease covers the POST, so a worker dying during it leaves the row to the relay.
    """
    settings = ctx.settings
    with session_scope(ctx.sessionmaker) as session:
        row = outbox.take(session, delivery_id, lease_s=settings.callback_timeout_s + 30)
        job = job_rows.by_id(session, row.job_id) if row is not None else None
        if row is None or job is None or not job.callback_url:
            return None
        body = JobPublic.model_validate(job).model_dump_json().encode()
        url, tenant, attempt = job.callback_url, job.tenant, row.attempts
    record = Delivery(job_id=row.job_id, status=row.status)
    retry = True
    start = time.perf_counter()
    verdict = callback_urls.vet(url, settings.allowed_callback_hosts)
    if verdict.refusal is not None or verdict.address is None:
        record.error = f"not sent: {verdict.refusal}"
        retry = False
    else:
        timestamp = int(time.time())
        secret = settings.callback_secret(tenant)
        headers = {
            "Content-Type": "application/json",
            "User-Agent": "registrar-callback/1",
            "X-Registrar-Timestamp": str(timestamp),
            "X-Registrar-Signature": sign(secret, timestamp, body),
            "X-Registrar-Delivery": delivery_id,
            "X-Registrar-Delivery-Signature": sign_delivery(secret, timestamp, delivery_id, body),
            "X-Registrar-Job": row.job_id,
            "X-Registrar-Attempt": str(attempt),
        }
        try:
            response = post_pinned(url, verdict.address, body, headers, timeout_s=settings.callback_timeout_s)
            record.response_status = response.status_code
            if 200 <= response.status_code < 300:
                record.delivered = True
            else:
                record.error = f"HTTP {response.status_code}"
        except httpx.HTTPError as exc:
            record.error = f"{type(exc).__name__}: {exc}"[:500]
        except Exception as exc:  # noqa: BLE001 - whatever happens, the attempt is recorded and not retried
            record.error = f"{type(exc).__name__}: {exc}"[:500]
            retry = False
    record.seconds = time.perf_counter() - start
    retry_in = settings.callback_backoff_s * 2 ** (attempt - 1)
    again = retry and not record.delivered and attempt < settings.callback_max_attempts
    with session_scope(ctx.sessionmaker) as session:
        outbox.settle(session, row, record, retry_at=utcnow() + timedelta(seconds=retry_in) if again else None)
    return retry_in if again else None
