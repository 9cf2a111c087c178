"""ASGI middleware: security headers on every answer, and a size limit on request bodies that are not uploads."""

from __future__ import annotations

import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problems import PROBLEM_MEDIA_TYPE, problem

#: Headers every answer carries unless the route set its own (the viewer sets its page CSP).
SECURITY_HEADERS = {
    b"x-content-type-options": b"nosniff",
    b"referrer-policy": b"no-referrer",
    b"x-frame-options": b"DENY",
    b"content-security-policy": b"default-src 'none'; frame-ancestors 'none'",
}
#: API answers can carry patient data: no cache may keep them.
NO_STORE = (b"cache-control", b"no-store")


class SecurityHeaders:
    """Adds :data:`SECURITY_HEADERS` to every response, and ``Cache-Control: no-store`` under ``/v1``."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        api = scope["path"].startswith("/v1/")

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers += [(k, v) for k, v in SECURITY_HEADERS.items() if k not in present]
                if api and b"cache-control" not in present:
                    headers.append(NO_STORE)
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, send_with_headers)


class _BodyTooLarge(Exception):
    pass


async def _drain(receive: Receive, limit: int) -> None:
    """Read and drop the request body's remaining chunks, stopping after ``limit`` bytes or at its end."""
    dropped = 0
    while dropped <= limit:
        message = await receive()
        if message["type"] != "http.request" or not message.get("more_body", False):
            return
        dropped += len(message.get("body", b""))


# a refused body of up to this many bytes is read and dropped before the 413 goes out: a client still
# sending it then reads the answer, where closing on unread data resets the connection under it (seen
# once in a full test run: ConnectionResetError instead of the 413 of a 2 MiB JSON body)
DRAIN_BYTES = 8 * 2**20


class BodyLimit:
    """Refuses a request body over ``max_bytes`` with ``413``, unless it is an upload (``multipart/*``).

    Uploads stream to disk under their own limits (``REGISTRAR_MAX_UPLOAD_BYTES``). The declared
    ``Content-Length`` is checked first; a body without one is counted as it arrives, so no route ever
    holds more than ``max_bytes`` of a JSON body in memory. Before the 413, the rest of a refused body is
    read and dropped chunk by chunk up to ``DRAIN_BYTES`` in all (a body declared longer is refused
    unread), and the connection is closed.
    """

    def __init__(self, app: ASGIApp, *, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self._is_upload(scope):
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            if declared.isdigit() and int(declared) <= DRAIN_BYTES:
                await _drain(receive, DRAIN_BYTES)
            await self._refuse(send)
            return
        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise _BodyTooLarge
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except _BodyTooLarge:
            if not started:
                await _drain(receive, DRAIN_BYTES - received)
                await self._refuse(send)

    @staticmethod
    def _is_upload(scope: Scope) -> bool:
        content_type = dict(scope.get("headers", [])).get(b"content-type", b"")
        return content_type.lower().startswith(b"multipart/")

    async def _refuse(self, send: Send) -> None:
        body = json.dumps(problem(413, "too-large", f"request bodies are limited to {self.max_bytes} bytes")).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
