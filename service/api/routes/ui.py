"""``/ui/``: the results viewer, static files shipped in the package (``service/ui``), no build step.

Every answer carries a strict Content-Security-Policy — scripts, styles and connections only from
this origin, images also from ``blob:`` URLs (the viewer fetches images with the bearer header
and shows them as blobs), no inline script, no framing — and ``X-Content-Type-Options: nosniff``.
The page keeps the API key in ``sessionStorage`` and sends it as a bearer header; no cookies.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

from service.problems import ProblemError

UI_DIR = Path(__file__).resolve().parents[2] / "ui"
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
}
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob:; connect-src 'self'; "
    "object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cache-Control": "no-cache",
}

router = APIRouter(include_in_schema=False)


@router.get("/ui")
def ui_redirect() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=308)


@router.get("/ui/{name:path}")
def ui_file(name: str) -> FileResponse:
    """A file of the viewer (``index.html`` for ``/ui/``); only plain names of the shipped kinds."""
    name = name or "index.html"
    path = (UI_DIR / name).resolve()
    if path.parent != UI_DIR or path.suffix not in MEDIA_TYPES or not path.is_file():
        raise ProblemError(404, "not-found", f"the viewer has no file {name!r}")
    return FileResponse(path, media_type=MEDIA_TYPES[path.suffix], headers=HEADERS)
