"""Results to a PACS: a succeeded job's DICOM outputs sent to its ``export`` nodes, each attempt recorded.

What is sent (:func:`dicom_outputs`): pet-ct — the Spatial Registration (``registration.dcm``), the
resampled PET series (``pet_on_ct_dicom.zip``, unpacked) and the fused Secondary Capture
(``fusion_montage_sc.dcm``); dsa-mra — each view's overlay images (``virtual_dsa_overlay_<i>.png``,
``vessel_contour_<i>.png``) as RGB Secondary Captures of one series in the MRA's study (written here,
from the MRA's stored DICOM header; UIDs derived from the job, so a repeated export sends the same
instances). How (:func:`send`): STOW-RS to ``dicomweb_url`` when the node has one, else C-STORE to ``ae_title@host:port``. A failed attempt is retried with exponential backoff like
callbacks (``REGISTRAR_CALLBACK_BACKOFF_S`` × 2^(attempt−1), at most ``REGISTRAR_CALLBACK_MAX_ATTEMPTS``);
every attempt updates the job's ``exports`` row for that node.
"""

from __future__ import annotations

import json
import logging
import socket
import tempfile
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pydicom
from celery import current_app, shared_task
from PIL import Image
from pydicom.uid import generate_uid
from pynetdicom import AE

from service.config import PacsNode
from service.store import exports as export_rows
from service.store import jobs as job_rows
from service.store.db import session_scope
from service.store.models import Job
from worker.context import WorkerContext, context
from worker.imaging.dicom_out import write_secondary_capture

log = logging.getLogger("registrar.pacs")
_PET_CT_FILES = ("registration.dcm", "fusion_montage_sc.dcm")
_DSA_OVERLAYS = ("virtual_dsa_overlay", "vessel_contour")
_CHUNK = 1 << 20


def dicom_outputs(ctx: WorkerContext, job: Job, folder: Path) -> list[Path]:
    """The job's DICOM outputs as files (unpacked or written into ``folder``); empty when its inputs were not DICOM."""
    names = (job.result or {}).get("artifacts", [])
    artifacts = {name: ctx.store.artifact_path(job.id, job.artifact_attempt, name) for name in names}
    if job.pipeline == "pet-ct":
        files = [artifacts[name] for name in _PET_CT_FILES if artifacts.get(name)]
        if artifacts.get("pet_on_ct_dicom.zip"):
            with zipfile.ZipFile(artifacts["pet_on_ct_dicom.zip"]) as archive:
                for member in archive.namelist():
                    target = folder / f"pt_{Path(member).name}"
                    with archive.open(member) as source, target.open("wb") as out:
                        while chunk := source.read(_CHUNK):
                            out.write(chunk)
                    files.append(target)
        return files
    with session_scope(ctx.sessionmaker) as session:
        mra = job_rows.input_images(session, job.id).get("mra")  # job.inputs may name a PACS series
    mra_files = ctx.store.image_dicom_files(mra[0]) if mra else ()
    if not mra_files:
        return []
    # One series of the job's overlays, its UIDs derived from the job and its attempt: a retried or
    # repeated export sends the same instances again, which a PACS stores once (not a copy per export).
    entropy = [job.id, str(job.artifact_attempt)]
    series_uid = generate_uid(entropy_srcs=[*entropy, "dsa-mra overlays"])
    overlays = [
        (name, path)
        for name, path in sorted(artifacts.items())
        if path is not None and name.endswith(".png") and name.startswith(_DSA_OVERLAYS)
    ]
    files = []
    for number, (name, path) in enumerate(overlays, start=1):
        with Image.open(path) as png:
            rgb = np.asarray(png.convert("RGB"))
        files.append(
            write_secondary_capture(
                rgb=rgb,
                fixed_files=mra_files,
                path=folder / f"{Path(name).stem}.dcm",
                description="Registrar dsa-mra overlays",
                series_uid=series_uid,
                sop_instance_uid=generate_uid(entropy_srcs=[*entropy, name]),
                instance_number=number,
                comment=Path(name).stem,
            )
        )
    return files


def _stow_body(files: list[Path], boundary: str) -> Iterator[bytes]:
    for path in files:
        yield f"--{boundary}\r\nContent-Type: application/dicom\r\n\r\n".encode()
        with path.open("rb") as handle:
            while chunk := handle.read(_CHUNK):
                yield chunk
        yield b"\r\n"
    yield f"--{boundary}--\r\n".encode()


def stow_rs(url: str, files: list[Path], *, timeout_s: float) -> tuple[list[str], str | None]:
    """STOW-RS ``files`` to ``{url}/studies``: (SOP instance UIDs the origin stored, error or ``None``)."""
    boundary = f"registrar-{uuid.uuid4().hex}"
    headers = {
        "Content-Type": f'multipart/related; type="application/dicom"; boundary={boundary}',
        "Accept": "application/dicom+json",
    }
    try:
        response = httpx.post(
            f"{url.rstrip('/')}/studies", content=_stow_body(files, boundary), headers=headers, timeout=timeout_s
        )
    except httpx.HTTPError as exc:
        return [], f"STOW-RS: {type(exc).__name__}: {exc}"[:500]
    try:
        body = response.json() if response.content else {}
    except json.JSONDecodeError:
        body = {}
    stored = [item["00081155"]["Value"][0] for item in body.get("00081199", {}).get("Value", [])]
    failed = body.get("00081198", {}).get("Value", [])
    if response.status_code >= 300 or failed or len(stored) < len(files):
        return stored, f"STOW-RS: HTTP {response.status_code}, {len(stored)} of {len(files)} instances stored"
    return stored, None


def c_store(node: PacsNode, files: list[Path], *, calling_ae: str, timeout_s: float) -> tuple[list[str], str | None]:
    """C-STORE ``files`` (each in its own transfer syntax) to the node: (stored SOP instance UIDs, error or ``None``)."""
    headers = [pydicom.dcmread(f, stop_before_pixels=True) for f in files]
    ae = AE(ae_title=calling_ae)
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = timeout_s
    for sop_class, syntax in sorted({(str(h.SOPClassUID), str(h.file_meta.TransferSyntaxUID)) for h in headers}):
        ae.add_requested_context(sop_class, syntax)
    assoc = ae.associate(node.host, node.port, ae_title=node.ae_title)
    if not assoc.is_established:
        return [], f"C-STORE: association with {node.ae_title}@{node.host}:{node.port} refused or unreachable"
    assoc.dul.socket.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    stored, failures = [], 0
    try:
        for header, path in zip(headers, files, strict=True):
            status = assoc.send_c_store(path)
            code = int(status.Status) if "Status" in status else None
            if code is not None and (code == 0 or 0xB000 <= code <= 0xBFFF):  # success or warning
                stored.append(str(header.SOPInstanceUID))
            else:
                failures += 1
    finally:
        assoc.release()
    return stored, (f"C-STORE: {failures} of {len(files)} instances refused" if failures else None)


def send(node: PacsNode, files: list[Path], *, calling_ae: str, timeout_s: float) -> tuple[list[str], str | None]:
    """STOW-RS when the node speaks DICOMweb, else C-STORE."""
    if node.dicomweb_url:
        return stow_rs(node.dicomweb_url, files, timeout_s=timeout_s)
    return c_store(node, files, calling_ae=calling_ae, timeout_s=timeout_s)


def export_job(ctx: WorkerContext, job_id: str, nodes: list[str] | None = None) -> list[str]:
    """One export attempt to each sendable node of the job; returns the nodes to retry."""
    settings = ctx.settings
    with session_scope(ctx.sessionmaker) as session:
        job = session.get(Job, job_id)
        if job is None or job.status != "succeeded":
            return []
        rows = {row.node: row.attempts for row in export_rows.sendable(session, job_id, nodes)}
        claimed = [node for node in rows if export_rows.claim(session, job_id, node)]
    if not claimed:
        return []
    retry = []
    with tempfile.TemporaryDirectory(dir=ctx.store.root / "staging") as scratch:
        files = dicom_outputs(ctx, job, Path(scratch))
        for name in claimed:
            node = next((n for n in settings.pacs_node_list if n.name == name and job.tenant in n.tenants), None)
            if node is None:
                uids, error = [], f"node {name!r} is not configured for this tenant"
            elif not files:
                uids, error = [], "the job has no DICOM outputs (its inputs were not DICOM)"
            else:
                uids, error = send(node, files, calling_ae=settings.dicom_ae, timeout_s=settings.pacs_timeout_s)
            hopeless = node is None or not files or rows[name] + 1 >= settings.callback_max_attempts
            status = "sent" if error is None else "failed" if hopeless else "retrying"
            with session_scope(ctx.sessionmaker) as session:
                export_rows.record(session, job_id, name, status=status, uids=uids, error=error)
            if status == "retrying":
                retry.append(name)
            log.info("job %s export to %s: %s", job_id, name, error or f"{len(uids)} instances stored")
    return retry


@shared_task(name="registrar.export_results", acks_late=True, ignore_result=True)
def export_results(*, job_id: str, nodes: list[str] | None = None, attempt: int = 1) -> None:
    """Send a succeeded job's DICOM outputs to its pending export nodes; failed nodes are retried with backoff."""
    settings = current_app.conf.registrar_settings
    retry = export_job(context(settings), job_id, nodes)
    if retry:
        delay = settings.callback_backoff_s * 2 ** (attempt - 1)
        export_results.apply_async(kwargs={"job_id": job_id, "nodes": retry, "attempt": attempt + 1}, countdown=delay)
