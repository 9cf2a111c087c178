"""A stand-in PACS at the edge of the tests: a pynetdicom SCP that stores every storage class, and answers a Study
Root C-FIND and C-MOVE at SERIES level from the series it was given (``add``)."""

from __future__ import annotations

import threading
from pathlib import Path

import pydicom
from pydicom.dataset import Dataset
from pynetdicom import AE, AllStoragePresentationContexts, StoragePresentationContexts, evt
from pynetdicom.sop_class import (
    StudyRootQueryRetrieveInformationModelFind,
    StudyRootQueryRetrieveInformationModelMove,
    Verification,
)


class FakePacs:
    """Listens on 127.0.0.1 (an ephemeral port) as ``ae_title``; ``received`` maps SOP Instance UID → data set.

    ``move_destinations`` maps an AE title to ``(host, port)`` for C-MOVE.
    """

    def __init__(self, ae_title: str = "FAKEPACS") -> None:
        self.ae_title = ae_title
        self.received: dict[str, Dataset] = {}
        self.series: dict[str, list[Path]] = {}
        self.move_destinations: dict[str, tuple[str, int]] = {}
        self._lock = threading.Lock()
        ae = AE(ae_title=ae_title)
        ae.supported_contexts = AllStoragePresentationContexts
        ae.add_supported_context(Verification)
        ae.add_supported_context(StudyRootQueryRetrieveInformationModelFind)
        ae.add_supported_context(StudyRootQueryRetrieveInformationModelMove)
        for context in StoragePresentationContexts:  # the C-STORE sub-operations of a C-MOVE
            ae.add_requested_context(context.abstract_syntax)
        handlers = [(evt.EVT_C_STORE, self._store), (evt.EVT_C_FIND, self._find), (evt.EVT_C_MOVE, self._move)]
        self._server = ae.start_server(("127.0.0.1", 0), block=False, evt_handlers=handlers)
        self.port = self._server.server_address[1]

    def _store(self, event) -> int:
        ds = event.dataset
        ds.file_meta = event.file_meta
        with self._lock:
            self.received[str(ds.SOPInstanceUID)] = ds
        return 0x0000

    def add(self, files: list[Path]) -> str:
        """Hold the series of ``files`` for C-FIND and C-MOVE; returns its SeriesInstanceUID."""
        uid = str(pydicom.dcmread(files[0], stop_before_pixels=True).SeriesInstanceUID)
        self.series[uid] = list(files)
        return uid

    def _matching(self, query: Dataset) -> list[tuple[Dataset, list[Path]]]:
        found = []
        for files in self.series.values():
            header = pydicom.dcmread(files[0], stop_before_pixels=True)
            keys = ("StudyInstanceUID", "SeriesInstanceUID")
            if all(not query.get(k) or str(query.get(k)) == str(header.get(k)) for k in keys):
                found.append((header, files))
        return found

    def _find(self, event):
        query = event.identifier
        for header, files in self._matching(query):
            answer = Dataset()
            answer.QueryRetrieveLevel = "SERIES"
            for keyword in query.dir():
                if keyword != "QueryRetrieveLevel":
                    setattr(answer, keyword, header.get(keyword, ""))
            answer.NumberOfSeriesRelatedInstances = len(files)
            yield 0xFF00, answer

    def _move(self, event):
        called = str(event.move_destination).strip()
        destination = self.move_destinations.get(called)
        if destination is None:
            yield None, None
            return
        files = [f for _, paths in self._matching(event.identifier) for f in paths]
        yield (*destination, {"ae_title": called})
        yield len(files)
        for path in files:
            yield 0xFF00, pydicom.dcmread(path)

    def node(self, name: str, tenants: list[str]) -> dict:
        return {"name": name, "tenants": tenants, "ae_title": self.ae_title, "host": "127.0.0.1", "port": self.port}

    def stop(self) -> None:
        self._server.shutdown()
