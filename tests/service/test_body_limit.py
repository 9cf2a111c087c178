"""``BodyLimit`` answers 413 after reading what a client is still sending, up to ``DRAIN_BYTES``."""

import asyncio

from service.api.middleware import DRAIN_BYTES, BodyLimit

CHUNK = 64 * 1024


def _run(declared: int | None, chunks: int, max_bytes: int = 1024) -> tuple[int, int]:
    """(response status, body chunks the middleware read) for a JSON request of ``chunks`` chunks."""
    messages = [{"type": "http.request", "body": b"x" * CHUNK, "more_body": k < chunks - 1} for k in range(chunks)]
    read, sent = [], []

    async def receive():
        message = messages[len(read)] if len(read) < len(messages) else {"type": "http.disconnect"}
        read.append(message)
        return message

    async def send(message):
        sent.append(message)

    async def app(scope, receive, send):
        while (await receive()).get("more_body"):
            pass
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})

    headers = [(b"content-type", b"application/json")]
    if declared is not None:
        headers.append((b"content-length", str(declared).encode()))
    scope = {"type": "http", "method": "POST", "path": "/v1/jobs", "headers": headers}
    asyncio.run(BodyLimit(app, max_bytes=max_bytes)(scope, receive, send))
    return sent[0]["status"], len(read)


def test_a_declared_oversized_body_is_read_to_its_end_before_the_413():
    assert _run(declared=32 * CHUNK, chunks=32) == (413, 32)


def test_a_counted_oversized_body_is_read_to_its_end_before_the_413():
    assert _run(declared=None, chunks=32) == (413, 32)


def test_a_body_declared_over_the_drain_limit_is_refused_unread():
    assert _run(declared=DRAIN_BYTES + 1, chunks=200) == (413, 0)


def test_reading_a_refused_body_stops_at_the_drain_limit():
    chunks = DRAIN_BYTES // CHUNK + 50  # a body without a declared length, longer than the limit
    status, read = _run(declared=None, chunks=chunks)
    assert status == 413 and read <= DRAIN_BYTES // CHUNK + 2
