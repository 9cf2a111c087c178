"""Inputs from a PACS: before a job runs, the worker retrieves every series its ``inputs`` name by reference.

A reference ``{pacs, series_instance_uid, study_instance_uid, …}`` (checked on the node when the job
was created, ``service.dicom.inputs``) is retrieved with no image link yet, in the progress stage
``retrieving``:

- WADO-RS (:func:`wado_rs_series`) when the node speaks DICOMweb: ``GET
  {dicomweb_url}/studies/{study}/series/{series}`` as ``multipart/related; type="application/dicom"``,
  each part streamed into its own file (never held in memory);
- else C-MOVE (:func:`c_move_series`), Study Root at SERIES level, with the service's own AE title as
  the move destination: the node C-STOREs the instances to the service's storage SCP, which puts them
  into this retrieval's landing folder (``ArtifactStore.retrieval_landing``) instead of routing them.

Either way the series is bounded like an upload (``Settings.upload_limits``: files and bytes, checked
while it arrives), then validated and made canonical by the upload's ingest in its disposable child
process (``worker.imaging.sandbox``). Once every series passed, their image rows and the job's input
links are committed in one transaction. Any failure raises ``ProblemError`` (``422``, ``413``,
``502 pacs-unreachable``, ``504 pacs-timeout``): the job fails with it and nothing is left behind.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
from pydicom.dataset import Dataset
from pynetdicom import AE
from pynetdicom.sop_class import StudyRootQueryRetrieveInformationModelMove  # type: ignore[attr-defined]  # made at import
from python_multipart.multipart import MultipartParser, parse_options_header

from service.config import PacsNode, Settings
from service.pacs_errors import association_problem, http_problem, timed_out, unreachable
from service.problems import ProblemError, image_problem_status
from service.store import images as image_rows
from service.store import jobs as job_rows
from service.store.artifacts import RETRIEVAL_REFUSAL, ArtifactStore, image_sha256, sha256_file
from service.store.db import session_scope
from service.store.models import Job
from worker.context import WorkerContext
from worker.imaging.errors import ImageValidationError
from worker.imaging.meta import ImageMeta, meta_to_json
from worker.imaging.multipart import DICOM, DicomParts
from worker.imaging.sandbox import ingest_isolated, ingest_timeout_s
from worker.pipelines import PIPELINES
from worker.pipelines.base import Progress

log = logging.getLogger("registrar.retrieve")
_CHUNK = 1 << 20


def references(inputs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Link role (``"fixed"``, ``"dsa[1]"``, named as the job's input links are) → PACS reference, for every
    input of the job given by reference (the others are image ids)."""
    refs = {}
    for name, value in inputs.items():
        for index, item in enumerate(value if isinstance(value, list) else [value]):
            if isinstance(item, dict):
                refs[f"{name}[{index}]" if isinstance(value, list) else name] = item
    return refs


# -- WADO-RS ----------------------------------------------------------------------------------------------------------
def wado_rs_series(node: PacsNode, ref: dict[str, Any], folder: Path, *, settings: Settings) -> list[Path]:
    """The series' instances from ``{dicomweb_url}/studies/{study}/series/{series}`` (WADO-RS, PS3.18 10.4), streamed
    into ``folder``, in any transfer syntax the node stores (``transfer-syntax=*``)."""
    url = (
        f"{str(node.dicomweb_url).rstrip('/')}/studies/{ref['study_instance_uid']}/series/{ref['series_instance_uid']}"
    )
    accept = f'multipart/related; type="{DICOM}"; transfer-syntax=*'
    parts = DicomParts(folder, settings.upload_limits)
    timeout_s = settings.pacs_timeout_s
    try:
        with httpx.stream("GET", url, headers={"Accept": accept}, timeout=timeout_s) as response:
            if response.status_code == 404:
                raise ProblemError(
                    422, "unknown-series", f"PACS node {node.name!r} no longer has series {ref['series_instance_uid']}"
                )
            if response.status_code != 200:
                raise unreachable(node, "WADO-RS", f"HTTP {response.status_code}")
            media_type, options = parse_options_header(response.headers.get("content-type", ""))
            if media_type != b"multipart/related" or not options.get(b"boundary"):
                raise unreachable(node, "WADO-RS", f"the answer is {media_type.decode('latin-1')[:100]}, not multipart")
            parser = MultipartParser(options[b"boundary"], parts.callbacks())
            for chunk in response.iter_bytes(_CHUNK):
                parser.write(chunk)
            parser.finalize()
            if not parts.complete:
                raise unreachable(node, "WADO-RS", "the answer ended before its closing boundary")
    except httpx.HTTPError as exc:
        raise http_problem(node, "WADO-RS", exc, timeout_s) from None
    except ImageValidationError as exc:
        if exc.code == "unsupported-media-type":  # the node's fault, not the series'
            raise unreachable(node, "WADO-RS", exc.detail) from None
        raise
    finally:
        parts.close()
    return parts.files


# -- C-MOVE -----------------------------------------------------------------------------------------------------------
def c_move_series(
    node: PacsNode, ref: dict[str, Any], folder: Path, *, settings: Settings, store: ArtifactStore
) -> list[Path]:
    """C-MOVE the series (Study Root, SERIES level) from the node to the service's AE ``REGISTRAR_DICOM_AE``; the
    storage SCP lands its instances in the retrieval's landing folder, moved into ``folder`` once the move ends.

    One C-MOVE per node waits at a time (an exclusive lock on the node's landing folder, across worker
    processes): the SCP takes every instance of the series the node sends while its folder exists.
    """
    landing = store.retrieval_landing(str(node.ae_title), ref["series_instance_uid"])
    landing.parent.mkdir(parents=True, exist_ok=True)
    timeout_s = settings.pacs_timeout_s
    lock = os.open(landing.parent, os.O_RDONLY)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        shutil.rmtree(landing, ignore_errors=True)
        landing.mkdir()
        final = _c_move(node, ref, settings=settings, timeout_s=timeout_s)
        refusal = landing / RETRIEVAL_REFUSAL
        if refusal.exists():  # the SCP refused an instance: its reason is the job's
            reason = json.loads(refusal.read_text())
            raise ProblemError(reason["status"], reason["code"], reason["detail"])
        if final != 0x0000:
            detail = (
                f"it does not know AE {settings.dicom_ae} as a move destination"
                if final == 0xA801
                else f"the C-MOVE ended with status {final:#06x}"
            )
            raise unreachable(node, "C-MOVE", detail)
        return [path.rename(folder / f"{i:05d}.dcm") for i, path in enumerate(sorted(landing.glob("*.dcm")))]
    finally:
        shutil.rmtree(landing, ignore_errors=True)
        os.close(lock)  # releases the lock


def _c_move(node: PacsNode, ref: dict[str, Any], *, settings: Settings, timeout_s: float) -> int:
    """Send the C-MOVE and wait for its final status (each message within ``timeout_s``)."""
    ae = AE(ae_title=settings.dicom_ae)
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = ae.connection_timeout = timeout_s
    ae.add_requested_context(StudyRootQueryRetrieveInformationModelMove)
    assoc = ae.associate(str(node.host), int(node.port or 0), ae_title=str(node.ae_title))
    if not assoc.is_established:
        raise association_problem(node, "C-MOVE", rejected=assoc.is_rejected, timeout_s=timeout_s)
    query = Dataset()
    query.QueryRetrieveLevel = "SERIES"
    query.StudyInstanceUID = ref["study_instance_uid"]
    query.SeriesInstanceUID = ref["series_instance_uid"]
    final = None
    try:
        for status, _ in assoc.send_c_move(query, settings.dicom_ae, StudyRootQueryRetrieveInformationModelMove):
            if "Status" not in status:  # no answer in time: pynetdicom aborted the association
                raise timed_out(node, "C-MOVE", timeout_s)
            final = int(status.Status)
    finally:
        if assoc.is_established:
            assoc.release()
    if final is None:
        raise unreachable(node, "C-MOVE", "no final status")
    return final


# -- the whole retrieval ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Prepared:
    role: str
    image_id: str
    folder: Path  # the canonical image and DICOM originals, ready to move into the store
    meta: ImageMeta
    sha256: str
    size_bytes: int
    n_files: int


def _prepare(ctx: WorkerContext, role: str, kind: str, ref: dict[str, Any], node: PacsNode, scratch: Path) -> _Prepared:
    """Retrieve one series into ``scratch`` and run it through the upload's ingest."""
    received = scratch / "received"
    received.mkdir(parents=True)
    if node.dicomweb_url:
        files = wado_rs_series(node, ref, received, settings=ctx.settings)
    else:
        files = c_move_series(node, ref, received, settings=ctx.settings, store=ctx.store)
    if not files:
        raise ProblemError(
            422, "unknown-series", f"PACS node {node.name!r} sent no instance of series {ref['series_instance_uid']}"
        )
    total = sum(f.stat().st_size for f in files)
    digests = [sha256_file(f) for f in files]
    meta = ingest_isolated(
        files,
        dest=scratch / "prepared",
        workdir=scratch / "extracted",
        limits=ctx.settings.upload_limits,
        timeout_s=ingest_timeout_s(total),
    )
    if meta.series_instance_uid != ref["series_instance_uid"]:
        raise ProblemError(
            422,
            "unknown-series",
            f"PACS node {node.name!r} sent series {meta.series_instance_uid} for {ref['series_instance_uid']}",
        )
    if meta.kind != kind:
        raise ProblemError(422, "wrong-image-kind", f"inputs.{role}: must be a {kind} image, got a {meta.kind}")
    return _Prepared(role, str(uuid.uuid4()), scratch / "prepared", meta, image_sha256(digests), total, len(files))


def retrieve_inputs(ctx: WorkerContext, job_id: str, progress: Progress) -> int:
    """Retrieve every input of the job that is a PACS reference without an image yet; returns how many.

    Announced on ``progress`` as stage ``retrieving`` (at job fraction 0: the pipeline has not started), and
    timed into its ``stage_seconds``; a job with nothing to retrieve has no such stage.
    """
    with session_scope(ctx.sessionmaker) as session:
        job = session.get(Job, job_id)
        if job is None:
            return 0
        tenant, pipeline = job.tenant, job.pipeline
        linked = job_rows.input_images(session, job_id)
        pending = {role: ref for role, ref in references(job.inputs).items() if role not in linked}
    if not pending:
        return 0
    with progress.stage("retrieving", 0.0):
        return _retrieve(ctx, job_id, tenant, pipeline, pending)


def _retrieve(ctx: WorkerContext, job_id: str, tenant: str, pipeline: str, pending: dict[str, dict[str, Any]]) -> int:
    kinds = {role.name: role.kind for role in PIPELINES[pipeline].roles}
    staging = ctx.store.new_staging_dir()
    prepared: list[_Prepared] = []
    committed = False
    try:
        for index, (role, ref) in enumerate(pending.items()):
            node = ctx.settings.pacs_node(ref["pacs"], tenant)
            if node is None:
                raise ProblemError(422, "unknown-pacs-node", f"inputs.{role}: no PACS node {ref['pacs']!r}")
            try:
                prepared.append(_prepare(ctx, role, kinds[role.partition("[")[0]], ref, node, staging / f"{index:02d}"))
            except ImageValidationError as exc:
                raise ProblemError(
                    image_problem_status(exc.code), exc.code, f"inputs.{role} from {node.name!r}: {exc.detail}"
                ) from exc
            log.info("job %s: %s retrieved from %s (%d files)", job_id, role, node.name, prepared[-1].n_files)
        rows = {
            p.role: image_rows.new(
                image_id=p.image_id,
                tenant=tenant,
                meta=p.meta,
                meta_json=meta_to_json(p.meta),
                sha256=p.sha256,
                size_bytes=p.size_bytes,
                n_files=p.n_files,
            )
            for p in prepared
        }
        for p in prepared:
            ctx.store.commit_image_dir(p.image_id, p.folder)
        with ctx.sessionmaker() as session:
            image_rows.commit_with_links(session, job_id, rows, ctx.store)
        committed = True
    except BaseException:
        for p in prepared:
            if not committed and not p.folder.exists():  # moved into the store, but no row was committed
                ctx.store.delete_image(p.image_id)
        raise
    finally:
        ctx.store.remove_staging(staging)
    return len(prepared)
