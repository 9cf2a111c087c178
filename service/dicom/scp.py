"""The DICOM storage SCP (pynetdicom): C-ECHO, and C-STORE from known peers into their tenants.

Off unless ``REGISTRAR_DICOM_PORT`` is set; binds ``REGISTRAR_DICOM_HOST`` (default 127.0.0.1) as AE
``REGISTRAR_DICOM_AE``. Only calling AE titles listed in ``REGISTRAR_DICOM_PEERS`` (``AE:tenant``)
or as a PACS node's ``ae_title`` may associate, and only to that called AE title; any other
association is rejected before anything is received. An instance of a series a worker's C-MOVE
waits for from that node goes, checked alike, into the retrieval's landing folder
(``worker.retrieve``), never into a received series; a node that is not a peer may send nothing else.

Each instance is streamed by pynetdicom into a temporary file (``STORE_RECV_CHUNKED_DATASET``: no
data set is held in memory), checked on its own (:func:`service.dicom.series.check_instance`) and
either refused with a failure status (nothing kept) or moved into its series' staging folder
``<data>/staging/dicom/<received series id>/<SOPInstanceUID>.dcm``; a ``received_series`` row
tracks the series. A sweeper thread turns every series that received nothing for
``REGISTRAR_DICOM_STABLE_S`` seconds into an image record through the upload path
(:func:`service.dicom.series.store_series`), then removes its staging folder; a series that fails
the series-level validation is marked ``failed`` with the reason and leaves nothing behind.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import shutil
import socket
import threading
import uuid
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path

import pydicom
from pydicom import uid as uids
from pydicom.dataset import Dataset
from pydicom.errors import InvalidDicomError
from pynetdicom import AE, _config, evt
from pynetdicom import sop_class as sop
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.dicom.series import UID_PATTERN, Instance, InstanceRejected, check_instance, store_series
from service.problems import ProblemError, image_problem_status
from service.store.artifacts import RETRIEVAL_REFUSAL, ArtifactStore
from service.store.models import ReceivedSeries, utcnow

log = logging.getLogger("registrar.dicom")

#: Storage SOP classes accepted: CT, MR, PET (and their enhanced / legacy-converted multi-frame classes), XA, XRF
#: (and enhanced), Secondary Capture (single- and multi-frame).
STORAGE_CLASSES = (
    sop.CTImageStorage,
    sop.EnhancedCTImageStorage,
    sop.LegacyConvertedEnhancedCTImageStorage,
    sop.MRImageStorage,
    sop.EnhancedMRImageStorage,
    sop.LegacyConvertedEnhancedMRImageStorage,
    sop.PositronEmissionTomographyImageStorage,
    sop.EnhancedPETImageStorage,
    sop.LegacyConvertedEnhancedPETImageStorage,
    sop.XRayAngiographicImageStorage,
    sop.EnhancedXAImageStorage,
    sop.XRayRadiofluoroscopicImageStorage,
    sop.EnhancedXRFImageStorage,
    sop.SecondaryCaptureImageStorage,
    sop.MultiFrameGrayscaleByteSecondaryCaptureImageStorage,
    sop.MultiFrameGrayscaleWordSecondaryCaptureImageStorage,
    sop.MultiFrameTrueColorSecondaryCaptureImageStorage,
)
TRANSFER_SYNTAXES = tuple(
    getattr(uids, name)
    for name in (
        "ExplicitVRLittleEndian",
        "ImplicitVRLittleEndian",
        "DeflatedExplicitVRLittleEndian",
        "JPEGBaseline8Bit",
        "JPEGExtended12Bit",
        "JPEGLossless",
        "JPEGLosslessSV1",
        "JPEGLSLossless",
        "JPEGLSNearLossless",
        "JPEG2000Lossless",
        "JPEG2000",
        "RLELossless",
    )
)
#: C-STORE failure statuses (PS3.4 B.2.3): data set does not match SOP class; cannot understand; out of resources.
STATUS_MISMATCH, STATUS_CANNOT_UNDERSTAND, STATUS_OUT_OF_RESOURCES = 0xA900, 0xC000, 0xA700


def _failure(status: int, comment: str) -> Dataset:
    ds = Dataset()
    ds.Status = status
    ds.ErrorComment = comment[:64]  # LO: at most 64 characters
    return ds


def _move(source: Path, target: Path) -> None:
    """Rename when on the same filesystem, else copy in chunks (the temporary file may live in /tmp)."""
    try:
        os.replace(source, target)
    except OSError:
        shutil.copyfile(source, target)


def _series_uid(path: Path) -> str:
    """The file's SeriesInstanceUID if it is a UID (else ``""``), read without its pixel data."""
    try:
        value = str(
            pydicom.dcmread(path, stop_before_pixels=True, specific_tags=["SeriesInstanceUID"]).get(
                "SeriesInstanceUID", ""
            )
        )
    except (InvalidDicomError, OSError, ValueError, EOFError):
        return ""
    return value if UID_PATTERN.fullmatch(value) else ""


class StorageSCP:
    """The SCP and its sweeper thread; :meth:`start` binds, :meth:`stop` shuts both down."""

    def __init__(
        self,
        settings: Settings,
        sessions: sessionmaker[Session],
        store: ArtifactStore,
        loop: asyncio.AbstractEventLoop,
        on_study_stable: Callable[[str, str, str], None] | None = None,
    ) -> None:
        """``loop`` is the API's event loop: series are stored on it, through the upload path's ingest slots.

        ``on_study_stable(tenant, study_instance_uid, calling_ae)`` is called once a stored series leaves
        its study with nothing still being received (the routing rules run there).
        """
        self.settings = settings
        self.loop = loop
        self.on_study_stable = on_study_stable
        self.sessions = sessions
        self.store = store
        self.peers = settings.dicom_peer_tenants
        self.nodes = {str(n.ae_title) for n in settings.pacs_node_list if n.ae_title}  # they answer C-MOVEs
        self.root = store.root / "staging" / "dicom"
        self._lock = threading.Lock()  # one receiving row per (tenant, series); the sweeper claims under it too
        self._stopped = threading.Event()
        self._server = None
        self._sweeper: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self._server.server_address[1]

    def start(self) -> None:
        _config.STORE_RECV_CHUNKED_DATASET = True
        self.root.mkdir(parents=True, exist_ok=True)
        with self.sessions() as session:  # a series a previous process was storing is received again
            session.execute(update(ReceivedSeries).where(ReceivedSeries.status == "storing").values(status="receiving"))
            session.commit()
        ae = AE(ae_title=self.settings.dicom_ae)
        ae.require_calling_aet = sorted(set(self.peers) | self.nodes)
        ae.require_called_aet = True  # an association addressed to another AE title is refused too
        ae.add_supported_context(sop.Verification)
        for sop_class in STORAGE_CLASSES:
            ae.add_supported_context(sop_class, list(TRANSFER_SYNTAXES))
        handlers = [(evt.EVT_C_STORE, self._on_store), (evt.EVT_CONN_OPEN, self._on_open)]
        self._server = ae.start_server(
            (self.settings.dicom_host, self.settings.dicom_port or 0), block=False, evt_handlers=handlers
        )
        self._sweeper = threading.Thread(target=self._sweep_loop, name="dicom-sweeper", daemon=True)
        self._sweeper.start()
        log.info("DICOM SCP %s listening on %s:%d", self.settings.dicom_ae, self.settings.dicom_host, self.port)

    def stop(self) -> None:
        self._stopped.set()
        if self._server is not None:
            self._server.shutdown()
        if self._sweeper is not None:
            self._sweeper.join(timeout=30)

    # -- receiving ---------------------------------------------------------------------------------
    @staticmethod
    def _on_open(event: evt.Event) -> None:
        """TCP_NODELAY: without it each C-STORE response waits ~40 ms for delayed ACKs."""
        try:
            event.assoc.dul.socket.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except (AttributeError, OSError):
            pass

    def _on_store(self, event: evt.Event) -> int | Dataset:
        calling = event.assoc.requestor.ae_title.strip()
        tenant = self.peers.get(calling)
        path = Path(event.dataset_path)
        sop_class_uid = str(event.request.AffectedSOPClassUID)
        landing = self._waiting_landing(path, calling) if calling in self.nodes else None
        if landing is not None:  # a PACS node answering a worker's C-MOVE
            return self._check_and_keep(
                path, calling, sop_class_uid, lambda i: self._land(i, landing), refused=landing / RETRIEVAL_REFUSAL
            )
        if tenant is None:  # not a peer: only a node answering a worker's C-MOVE may send
            return _failure(STATUS_CANNOT_UNDERSTAND, f"calling AE {calling} is not a peer")
        return self._check_and_keep(
            path, calling, sop_class_uid, lambda i: self._keep(i, tenant=tenant, calling=calling)
        )

    def _check_and_keep(
        self,
        path: Path,
        calling: str,
        sop_class_uid: str,
        keep: Callable[[Instance], None],
        refused: Path | None = None,
    ) -> int | Dataset:
        """:func:`check_instance`, then ``keep`` it; a refusal is a failure status (its reason also written to
        ``refused`` when given), and nothing of the instance stays."""
        scratch = self.root / f"check-{uuid.uuid4().hex}"
        try:
            keep(check_instance(path, settings=self.settings, workdir=scratch, sop_class_uid=sop_class_uid))
        except InstanceRejected as exc:
            log.info("refused an instance from %s: %s (%s)", calling, exc.detail, exc.code)
            if refused is not None:
                reason = {"status": image_problem_status(exc.code), "code": exc.code, "detail": exc.detail}
                refused.write_text(json.dumps(reason))
            status = STATUS_MISMATCH if exc.code == "sop-class-mismatch" else STATUS_CANNOT_UNDERSTAND
            return _failure(status, exc.detail)
        except OSError as exc:
            log.exception("could not keep an instance from %s", calling)
            return _failure(STATUS_OUT_OF_RESOURCES, f"could not store the instance: {exc.strerror}")
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        return 0x0000

    def _waiting_landing(self, path: Path, calling: str) -> Path | None:
        """The landing folder of a worker's C-MOVE waiting for this instance's series from ``calling``, if any.

        The Move Originator is not what tells (pynetdicom's C-MOVE SCP puts its own AE title there, Orthanc
        the requester's): the waiting landing folder of (node, series) does."""
        series = _series_uid(path)
        landing = self.store.retrieval_landing(calling, series)
        return landing if series and landing.is_dir() else None

    def _land(self, instance: Instance, landing: Path) -> None:
        """Put a retrieved instance into its landing folder (never a received series, never routed), within the
        upload limits for the series."""
        limits = self.settings.upload_limits
        held = [f for f in landing.iterdir() if f.suffix == ".dcm"]
        if len(held) >= limits.max_files:
            raise InstanceRejected("too-many-files", f"the series holds more than {limits.max_files} files")
        if sum(f.stat().st_size for f in held) + instance.size > limits.max_total_bytes:
            raise InstanceRejected("too-large", f"the series exceeds the limit of {limits.max_total_bytes} bytes")
        _move(instance.path, landing / f"{instance.sop_instance_uid}.dcm")

    def _keep(self, instance: Instance, *, tenant: str, calling: str) -> None:
        """Move the instance into its series' receiving folder and count it (a re-sent instance replaces itself)."""
        with self._lock, self.sessions() as session:
            row = session.scalar(
                select(ReceivedSeries).where(
                    ReceivedSeries.tenant == tenant,
                    ReceivedSeries.series_instance_uid == instance.series_instance_uid,
                    ReceivedSeries.status == "receiving",
                )
            )
            now = utcnow()
            if row is None:
                row = ReceivedSeries(
                    id=str(uuid.uuid4()),
                    tenant=tenant,
                    calling_ae=calling,
                    study_instance_uid=instance.study_instance_uid,
                    series_instance_uid=instance.series_instance_uid,
                    status="receiving",
                    instances=0,
                    size_bytes=0,
                    first_received_at=now,
                )
                session.add(row)
            folder = self.root / row.id
            folder.mkdir(parents=True, exist_ok=True)
            target = folder / f"{instance.sop_instance_uid}.dcm"
            if not target.exists():
                row.instances += 1
                row.size_bytes += instance.size
            _move(instance.path, target)
            row.last_received_at = now
            session.commit()

    # -- stable series -> image records ------------------------------------------------------------
    def _sweep_loop(self) -> None:
        interval = min(0.5, max(self.settings.dicom_stable_s / 4, 0.05))
        while not self._stopped.wait(interval):
            try:
                self.sweep()
            except Exception:
                log.exception("DICOM sweep failed; the next pass tries again")

    def sweep(self) -> list[ReceivedSeries]:
        """Store every series stable for ``dicom_stable_s``; returns their rows (``stored`` or ``failed``).

        A study with nothing left receiving or storing is then handed to ``on_study_stable``.
        """
        cutoff = utcnow() - timedelta(seconds=self.settings.dicom_stable_s)
        with self._lock, self.sessions() as session:
            rows = list(
                session.scalars(
                    select(ReceivedSeries).where(
                        ReceivedSeries.status == "receiving", ReceivedSeries.last_received_at < cutoff
                    )
                )
            )
            for row in rows:
                row.status = "storing"  # later instances of the series start a new row
            session.commit()
        done = [self._store(row) for row in rows]
        studies = {(r.tenant, r.study_instance_uid, r.calling_ae) for r in done if r.status == "stored"}
        for tenant, study, calling_ae in sorted(studies):
            if self.on_study_stable is not None and not self._receiving(tenant, study):
                self.on_study_stable(tenant, study, calling_ae)
        return done

    def _receiving(self, tenant: str, study: str) -> bool:
        with self.sessions() as session:
            query = select(ReceivedSeries.id).where(
                ReceivedSeries.tenant == tenant,
                ReceivedSeries.study_instance_uid == study,
                ReceivedSeries.status.in_(("receiving", "storing")),
            )
            return session.scalar(query.limit(1)) is not None

    def _store(self, row: ReceivedSeries) -> ReceivedSeries:
        folder = self.root / row.id
        files = sorted(folder.glob("*.dcm"))
        status, image_id, error = "failed", None, None
        with self.sessions() as session:
            try:
                stored = store_series(
                    files,
                    folder=folder / "upload",
                    tenant=row.tenant,
                    settings=self.settings,
                    store=self.store,
                    session=session,
                )
                image = asyncio.run_coroutine_threadsafe(stored, self.loop).result()
                status, image_id = "stored", image.id
            except ProblemError as exc:
                error = exc.body["detail"]
                log.warning(
                    "received series %s of %s failed validation: %s", row.series_instance_uid, row.calling_ae, error
                )
            finally:
                shutil.rmtree(folder, ignore_errors=True)
            session.execute(
                update(ReceivedSeries)
                .where(ReceivedSeries.id == row.id)
                .values(status=status, image_id=image_id, error=error)
            )
            session.commit()
        row.status, row.image_id, row.error = status, image_id, error
        return row
