"""Build STOW-RS request bodies (multipart/related; type="application/dicom")."""

from __future__ import annotations

import uuid
from pathlib import Path


def body(files: list[Path]) -> tuple[bytes, str]:
    """(body, Content-Type header) holding each file as one application/dicom part."""
    boundary = f"stow-{uuid.uuid4().hex}"
    chunks = []
    for path in files:
        chunks += [f"--{boundary}\r\nContent-Type: application/dicom\r\n\r\n".encode(), path.read_bytes(), b"\r\n"]
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f'multipart/related; type="application/dicom"; boundary={boundary}'
