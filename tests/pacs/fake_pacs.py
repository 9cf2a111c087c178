"""A stand-in PACS at the edge of the tests: a pynetdicom storage SCP that accepts every storage class."""

from __future__ import annotations

import threading

from pydicom.dataset import Dataset
from pynetdicom import AE, AllStoragePresentationContexts, evt
from pynetdicom.sop_class import Verification


class FakePacs:
    """Listens on 127.0.0.1 (an ephemeral port) as ``ae_title``; ``received`` maps SOP Instance UID → data set."""

    def __init__(self, ae_title: str = "FAKEPACS") -> None:
        self.ae_title = ae_title
        self.received: dict[str, Dataset] = {}
        self._lock = threading.Lock()
        ae = AE(ae_title=ae_title)
        ae.supported_contexts = AllStoragePresentationContexts
        ae.add_supported_context(Verification)
        self._server = ae.start_server(("127.0.0.1", 0), block=False, evt_handlers=[(evt.EVT_C_STORE, self._store)])
        self.port = self._server.server_address[1]

    def _store(self, event) -> int:
        ds = event.dataset
        ds.file_meta = event.file_meta
        with self._lock:
            self.received[str(ds.SOPInstanceUID)] = ds
        return 0x0000

    def node(self, name: str, tenants: list[str]) -> dict:
        return {"name": name, "tenants": tenants, "ae_title": self.ae_title, "host": "127.0.0.1", "port": self.port}

    def stop(self) -> None:
        self._server.shutdown()
