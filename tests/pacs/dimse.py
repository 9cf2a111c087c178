"""A pynetdicom storage SCU for the tests: C-ECHO and C-STORE of files as they are encoded."""

from __future__ import annotations

import socket
from pathlib import Path

import pydicom
from pynetdicom import AE
from pynetdicom.sop_class import Verification


def _nodelay(assoc) -> None:
    assoc.dul.socket.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def echo(port: int, *, calling: str, called: str = "REGISTRAR") -> int | None:
    """C-ECHO status, or ``None`` when the association is refused."""
    ae = AE(ae_title=calling)
    ae.add_requested_context(Verification)
    assoc = ae.associate("127.0.0.1", port, ae_title=called)
    if not assoc.is_established:
        return None
    try:
        return int(assoc.send_c_echo().Status)
    finally:
        assoc.release()


def store(port: int, files: list[Path], *, calling: str, called: str = "REGISTRAR") -> list[int] | None:
    """C-STORE each file in its own transfer syntax; the statuses, or ``None`` when the association is refused."""
    contexts = sorted(
        {
            (str(h.SOPClassUID), str(h.file_meta.TransferSyntaxUID))
            for h in (pydicom.dcmread(f, stop_before_pixels=True) for f in files)
        }
    )
    ae = AE(ae_title=calling)
    for sop_class, syntax in contexts:
        ae.add_requested_context(sop_class, syntax)
    assoc = ae.associate("127.0.0.1", port, ae_title=called)
    if not assoc.is_established:
        return None
    _nodelay(assoc)
    try:
        return [int(assoc.send_c_store(f).Status) for f in files]
    finally:
        assoc.release()
