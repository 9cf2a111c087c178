"""Live status of the configured PACS nodes: a QIDO-RS probe for DICOMweb, a C-ECHO for DIMSE.

A node is ``online`` when every way it is configured with answers, ``degraded`` when only some do,
``offline`` when none does; ``checks`` holds each probe's outcome. Probes are bounded by
``timeout_s`` and run in parallel, one thread per probe.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
from pynetdicom import AE
from pynetdicom.sop_class import Verification

from service.config import PacsNode


def qido_probe(url: str, *, timeout_s: float) -> tuple[bool, str]:
    """``GET {url}/studies?limit=1``: a 200 or 204 answer means the DICOMweb service is there."""
    try:
        response = httpx.get(
            f"{url.rstrip('/')}/studies",
            params={"limit": 1},
            timeout=timeout_s,
            headers={"Accept": "application/dicom+json"},
        )
    except httpx.HTTPError as exc:
        return False, f"QIDO-RS: {type(exc).__name__}"
    return response.status_code in (200, 204), f"QIDO-RS: HTTP {response.status_code}"


def c_echo(*, calling_ae: str, ae_title: str, host: str, port: int, timeout_s: float) -> tuple[bool, str]:
    """A C-ECHO from ``calling_ae`` to the node; True when it answers with status 0x0000."""
    ae = AE(ae_title=calling_ae)
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = timeout_s
    ae.add_requested_context(Verification)
    assoc = ae.associate(host, port, ae_title=ae_title)
    if not assoc.is_established:
        return False, "C-ECHO: association refused or unreachable"
    try:
        status = assoc.send_c_echo()
    finally:
        assoc.release()
    code = int(status.Status) if "Status" in status else None
    return code == 0, f"C-ECHO: status {code:#06x}" if code is not None else "C-ECHO: no answer"


def node_status(node: PacsNode, *, calling_ae: str, timeout_s: float) -> dict[str, Any]:
    """``{status, checks}`` for one node."""
    checks = []
    if node.dicomweb_url:
        checks.append(qido_probe(node.dicomweb_url, timeout_s=timeout_s))
    if node.ae_title:
        checks.append(
            c_echo(calling_ae=calling_ae, ae_title=node.ae_title, host=node.host, port=node.port, timeout_s=timeout_s)
        )
    answered = sum(ok for ok, _ in checks)
    status = "online" if answered == len(checks) else "degraded" if answered else "offline"
    return {"status": status, "checks": [detail for _, detail in checks]}


def nodes_status(nodes: list[PacsNode], *, calling_ae: str, timeout_s: float = 3.0) -> list[dict[str, Any]]:
    """:func:`node_status` of each node, probed in parallel, in the order given."""
    if not nodes:
        return []
    with ThreadPoolExecutor(max_workers=min(8, len(nodes))) as pool:
        return list(pool.map(lambda n: node_status(n, calling_ae=calling_ae, timeout_s=timeout_s), nodes))
