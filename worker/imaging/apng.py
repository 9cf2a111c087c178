"""A small animated-PNG (APNG) writer: every frame whole, one frame of the file per frame given.

Pillow writes APNG too (``save_all=True``), but it merges a frame identical to the one before
into that frame's duration and crops the others to their changed box, so frame k of its file is
not frame k of the input. A cine whose frames a slider addresses by index needs a one-to-one
file, so this writer stores each frame in full (``fcTL`` at offset 0, ``APNG_DISPOSE_OP_NONE``,
``APNG_BLEND_OP_SOURCE``): any PNG decoder shows frame 0, an APNG decoder every frame, and each
frame's data is a complete image stream of its own. Rows use the PNG "Up" filter (type 2).
Specification: https://wiki.mozilla.org/APNG_Specification (PNG 3rd edition, W3C).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPE = {1: 0, 3: 2, 4: 6}  # channels → PNG colour type: grey, RGB, RGBA
#: Largest frame delay, ms: the fcTL delay is a 16-bit numerator over a denominator of 1000.
MAX_DELAY_MS = 65_535


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _image_stream(frame: np.ndarray) -> bytes:
    """zlib stream of the frame's scanlines, each "Up"-filtered: byte − the byte above, mod 256."""
    rows = frame.reshape(frame.shape[0], -1)
    up = np.diff(rows, axis=0, prepend=np.zeros((1, rows.shape[1]), dtype=np.uint8))  # uint8 wraps mod 256
    filtered = np.concatenate([np.full((rows.shape[0], 1), 2, dtype=np.uint8), up], axis=1)
    return zlib.compress(filtered.tobytes(), 6)


def write_apng(path: Path, frames: Sequence[np.ndarray], *, delay_ms: int, loops: int = 0) -> Path:
    """Write ``frames`` (each (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA uint8, all one shape) to ``path``.

    ``delay_ms``: how long each frame shows, 1 to :data:`MAX_DELAY_MS` ms; ``loops``: plays of the
    animation, 0 = forever. Returns ``path``.
    """
    arrays = [np.asarray(frame) for frame in frames]
    if not arrays:
        msg = "an APNG needs at least one frame, got none"
        raise ValueError(msg)
    first = arrays[0]
    channels = 1 if first.ndim == 2 else (first.shape[2] if first.ndim == 3 else 0)
    if channels not in _COLOUR_TYPE or first.dtype != np.uint8 or first.size == 0:
        msg = f"frames must be non-empty uint8 (H, W), (H, W, 3) or (H, W, 4) arrays, got {first.dtype} {first.shape}"
        raise ValueError(msg)
    if any(a.shape != first.shape or a.dtype != np.uint8 for a in arrays):
        msg = f"every frame must have the first frame's shape {first.shape} and dtype uint8"
        raise ValueError(msg)
    if not 1 <= delay_ms <= MAX_DELAY_MS or loops < 0:
        msg = f"delay_ms must be in [1, {MAX_DELAY_MS}] and loops ≥ 0, got {delay_ms} and {loops}"
        raise ValueError(msg)
    height, width = first.shape[:2]
    parts = [
        SIGNATURE,
        _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, _COLOUR_TYPE[channels], 0, 0, 0)),
        _chunk(b"acTL", struct.pack(">II", len(arrays), loops)),
    ]
    sequence = 0
    for index, frame in enumerate(arrays):
        control = struct.pack(">IIIIIHHBB", sequence, width, height, 0, 0, delay_ms, 1000, 0, 0)
        parts.append(_chunk(b"fcTL", control))
        sequence += 1
        stream = _image_stream(frame)
        if index == 0:
            parts.append(_chunk(b"IDAT", stream))
        else:
            parts.append(_chunk(b"fdAT", struct.pack(">I", sequence) + stream))
            sequence += 1
    parts.append(_chunk(b"IEND", b""))
    path = Path(path)
    path.write_bytes(b"".join(parts))
    return path
