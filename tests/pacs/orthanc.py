"""A real Orthanc (Debian ``orthanc`` + ``orthanc-dicomweb``) for the PACS integration tests.

Orthanc has no bind-address option: it listens on every interface. :func:`in_private_network`
re-runs pytest inside a fresh network namespace (loopback only) so that Orthanc and the service
under test can reach each other and nothing else can reach them; :class:`Orthanc` then starts it as
user ``orthanc`` from a configuration in a folder that user owns.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx

from tests.integration.stack import Stack

BINARY = "/usr/sbin/Orthanc"
DICOMWEB_PLUGIN = "/usr/share/orthanc/plugins/libOrthancDicomWeb.so"
NAMESPACE_VARIABLE = "REGISTRAR_TEST_NETNS"


def available() -> str | None:
    """Why these tests cannot run here, or ``None`` when they can."""
    if not (Path(BINARY).exists() and Path(DICOMWEB_PLUGIN).exists()):
        return "Orthanc is not installed (apt-get install orthanc orthanc-dicomweb)"
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return "a private network namespace needs root and iproute2"
    return None


def in_private_network(test_path: str) -> subprocess.CompletedProcess:
    """Run ``pytest test_path`` inside a new network namespace (loopback up); the namespace is deleted after."""
    name = f"regpacs-{uuid.uuid4().hex[:8]}"
    subprocess.run(["ip", "netns", "add", name], check=True)
    try:
        subprocess.run(["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"], check=True)
        env = {**os.environ, NAMESPACE_VARIABLE: name}
        return subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                name,
                sys.executable,
                "-m",
                "pytest",
                "-q",
                "-x",
                "-p",
                "no:cacheprovider",
                test_path,
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=1500,
            check=False,
        )
    finally:
        subprocess.run(["ip", "netns", "delete", name], check=False)


class Orthanc:
    """One Orthanc on 127.0.0.1 (HTTP ``http_port``, DICOM ``dicom_port``, AE ``ORTHANC``) knowing ``modalities``."""

    ae_title = "ORTHANC"

    def __init__(self, *, modalities: dict[str, list], http_port: int = 8042, dicom_port: int = 4242) -> None:
        self.http_port, self.dicom_port = http_port, dicom_port
        self.folder = Path(tempfile.mkdtemp(prefix="registrar-orthanc-"))
        (self.folder / "db").mkdir()
        config = {
            "Name": "RegistrarTest",
            "StorageDirectory": str(self.folder / "db"),
            "IndexDirectory": str(self.folder / "db"),
            "HttpPort": http_port,
            "DicomPort": dicom_port,
            "DicomAet": self.ae_title,
            "RemoteAccessAllowed": False,
            "AuthenticationEnabled": False,
            "Plugins": [DICOMWEB_PLUGIN],
            "DicomModalities": modalities,
            "DicomAlwaysAllowStore": False,
            "DicomWeb": {"Enable": True, "Root": "/dicom-web/", "Host": f"127.0.0.1:{http_port}", "Ssl": False},
        }
        (self.folder / "orthanc.json").write_text(json.dumps(config))
        shutil.chown(self.folder, "orthanc", "orthanc")
        for path in self.folder.rglob("*"):
            shutil.chown(path, "orthanc", "orthanc")
        self.log = (self.folder / "orthanc.log").open("wb")
        self.process = subprocess.Popen(
            [BINARY, str(self.folder / "orthanc.json")],
            user="orthanc",
            group="orthanc",
            extra_groups=[],
            env={"TCP_NODELAY": "1"},
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=60)
        deadline = time.monotonic() + 30
        while True:
            try:
                if self.http.get("/system").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"Orthanc did not start: {(self.folder / 'orthanc.log').read_text()[-2000:]}")
            time.sleep(0.1)

    @property
    def dicomweb_url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}/dicom-web"

    def study_id(self, study_instance_uid: str) -> str | None:
        found = self.http.post("/tools/lookup", content=study_instance_uid).json()
        return next((item["ID"] for item in found if item["Type"] == "Study"), None)

    def series(self, study_instance_uid: str) -> list[dict]:
        """The study's series: ``{id, modality, series_instance_uid, instances: [Orthanc instance ids]}``."""
        study = self.study_id(study_instance_uid)
        if study is None:
            return []
        return [
            {
                "id": s["ID"],
                "modality": s["MainDicomTags"].get("Modality"),
                "series_instance_uid": s["MainDicomTags"]["SeriesInstanceUID"],
                "instances": s["Instances"],
            }
            for s in self.http.get(f"/studies/{study}/series").json()
        ]

    def instance_file(self, instance_id: str) -> bytes:
        return self.http.get(f"/instances/{instance_id}/file").content

    def send(self, modality: str, resources: list[str]) -> None:
        """Have Orthanc C-STORE studies or series (Orthanc ids) to one of its ``DicomModalities``."""
        response = self.http.post(f"/modalities/{modality}/store", json={"Resources": resources, "Synchronous": True})
        if response.status_code != 200:
            self.log.flush()
            tail = (self.folder / "orthanc.log").read_text(errors="replace")[-3000:]
            raise RuntimeError(f"Orthanc could not C-STORE to {modality}: {response.text}\n{tail}")

    def stop(self) -> None:
        self.http.close()
        self.process.terminate()
        try:
            self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.log.close()
        shutil.rmtree(self.folder, ignore_errors=True)


def pacs_stack(
    data_dir: Path, *, scp_port: int, peers: str, nodes: list | None = None, routes: list | None = None, **env: str
) -> Stack:
    """The integration stack (not started) with its storage SCP on ``scp_port``, a 1 s stability wait, PACS nodes
    and routing rules; ``env`` adds ``REGISTRAR_*`` settings."""
    extra = {
        "REGISTRAR_DICOM_PORT": str(scp_port),
        "REGISTRAR_DICOM_PEERS": peers,
        "REGISTRAR_DICOM_STABLE_S": "1",
        "REGISTRAR_PACS_NODES": json.dumps(nodes or []),
        "REGISTRAR_ROUTES": json.dumps(routes or []),
        **env,
    }
    return Stack(data_dir=data_dir, broker_url="embedded", extra_env=extra)
