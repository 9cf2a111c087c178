"""``GET /v1/pacs``: the caller's nodes only, each with a live status from C-ECHO and a QIDO-RS probe."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.main import create_app
from tests.integration.stack import free_port
from tests.pacs.conftest import auth, make_settings


class _Qido(BaseHTTPRequestHandler):
    """A DICOMweb origin that answers QIDO-RS study searches with no match."""

    def do_GET(self) -> None:
        self.send_response(204 if self.path.startswith("/dicom-web/studies") else 404)
        self.end_headers()

    def log_message(self, *args) -> None:
        pass


@pytest.fixture
def qido_url():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Qido)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/dicom-web"
    server.shutdown()


def test_nodes_listed_per_tenant_with_live_status(tmp_path: Path, qido_url: str) -> None:
    dimse_port, dead_port = free_port(), free_port()
    nodes = [
        {"name": "self", "tenants": ["alpha"], "ae_title": "REGISTRAR", "host": "127.0.0.1", "port": dimse_port},
        {"name": "web", "tenants": ["alpha", "beta"], "dicomweb_url": qido_url},
        {
            "name": "both",
            "tenants": ["alpha"],
            "dicomweb_url": qido_url,
            "ae_title": "NOBODY",
            "host": "127.0.0.1",
            "port": dead_port,
        },
        {"name": "gone", "tenants": ["alpha"], "dicomweb_url": f"http://127.0.0.1:{dead_port}/dicom-web"},
    ]
    settings = make_settings(
        tmp_path / "data", dicom_port=dimse_port, dicom_peers="REGISTRAR:alpha", pacs_nodes=json.dumps(nodes)
    )
    with TestClient(create_app(settings, run_reaper=False)) as api:
        alpha = {n["name"]: n for n in api.get("/v1/pacs", headers=auth("alpha")).json()["data"]}
        beta = api.get("/v1/pacs", headers=auth("beta")).json()["data"]
        assert api.get("/v1/pacs").status_code == 401
    assert {name: n["status"] for name, n in alpha.items()} == {
        "self": "online",
        "web": "online",
        "both": "degraded",
        "gone": "offline",
    }
    assert alpha["self"]["checks"] == ["C-ECHO: status 0x0000"]
    assert alpha["web"]["checks"] == ["QIDO-RS: HTTP 204"]
    assert [n["name"] for n in beta] == ["web"]  # a node is listed only to the tenants it names


def test_malformed_nodes_refuse_to_start(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="REGISTRAR_PACS_NODES"):
        make_settings(tmp_path, pacs_nodes='[{"name": "x", "tenants": ["alpha"]}]')
    path = tmp_path / "nodes.json"
    path.write_text(json.dumps([{"name": "x", "tenants": ["alpha"], "dicomweb_url": "http://h/dicom-web"}]))
    assert make_settings(tmp_path, pacs_nodes=str(path)).pacs_node("x", "alpha").dicomweb_url == "http://h/dicom-web"
    assert make_settings(tmp_path, pacs_nodes=str(path)).pacs_node("x", "beta") is None
