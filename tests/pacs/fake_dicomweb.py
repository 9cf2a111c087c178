"""A stand-in DICOMweb origin at the edge of the tests: QIDO-RS ``/series`` and WADO-RS series retrieval of files.

``add(files)`` publishes a series; ``delay_s`` holds every answer back (to provoke timeouts).
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import pydicom

_TAGS = {
    "StudyInstanceUID": ("0020000D", "UI"),
    "SeriesInstanceUID": ("0020000E", "UI"),
    "Modality": ("00080060", "CS"),
    "SeriesNumber": ("00200011", "IS"),
    "SeriesDescription": ("0008103E", "LO"),
    "SeriesTime": ("00080031", "TM"),
}


class FakeDicomWeb:
    """Listens on 127.0.0.1 (an ephemeral port); ``url`` is its DICOMweb root; ``requests`` the paths asked."""

    def __init__(self) -> None:
        self.series: dict[str, list[Path]] = {}
        self.delay_s = 0.0
        self.requests: list[str] = []
        origin = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_GET(self) -> None:
                origin.requests.append(self.path)
                time.sleep(origin.delay_s)
                url = urlparse(self.path)
                parts = url.path.strip("/").split("/")
                if parts == ["series"]:
                    self._json(origin.qido(parse_qs(url.query)))
                elif len(parts) == 4 and parts[0] == "studies" and parts[2] == "series" and parts[3] in origin.series:
                    self._multipart(origin.series[parts[3]])
                else:
                    self.send_response(404)
                    self.send_header("Content-Length", "0")
                    self.end_headers()

            def _json(self, body: list) -> None:
                data = json.dumps(body).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/dicom+json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def _multipart(self, files: list[Path]) -> None:
                boundary = uuid.uuid4().hex
                self.send_response(200)
                self.send_header("Content-Type", f'multipart/related; type="application/dicom"; boundary={boundary}')
                self.end_headers()
                for path in files:
                    self.wfile.write(f"--{boundary}\r\nContent-Type: application/dicom\r\n\r\n".encode())
                    self.wfile.write(path.read_bytes() + b"\r\n")
                self.wfile.write(f"--{boundary}--\r\n".encode())

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}"

    def add(self, files: list[Path]) -> str:
        """Publish the series of ``files``; returns its SeriesInstanceUID."""
        uid = str(pydicom.dcmread(files[0], stop_before_pixels=True).SeriesInstanceUID)
        self.series[uid] = list(files)
        return uid

    def qido(self, query: dict[str, list[str]]) -> list[dict]:
        """QIDO-RS series matching the StudyInstanceUID / SeriesInstanceUID asked (exact match)."""
        found = []
        for files in self.series.values():
            header = pydicom.dcmread(files[0], stop_before_pixels=True)
            if all(str(header.get(k, "")) == v[0] for k, v in query.items() if k in _TAGS):
                item = {
                    tag: {"vr": vr, "Value": [str(header.get(k))]}
                    for k, (tag, vr) in _TAGS.items()
                    if header.get(k) not in (None, "")
                }
                item["00201209"] = {"vr": "IS", "Value": [len(files)]}
                found.append(item)
        return found

    def node(self, name: str, tenants: list[str]) -> dict:
        return {"name": name, "tenants": tenants, "dicomweb_url": self.url}

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
