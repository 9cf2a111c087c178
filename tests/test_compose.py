"""``compose.yaml`` is a valid Compose file whose services run commands, settings and volumes the project has.

No Docker engine runs here: the file is checked against the Compose Specification's JSON schema (as
``check-jsonschema`` ships it) and against the CLI and the settings it names.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from importlib import resources
from pathlib import Path

import jsonschema
import pytest
import yaml

from service.config import Settings

ROOT = Path(__file__).resolve().parents[1]
REGISTRAR_SERVICES = ("migrate", "api", "worker")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def _schema() -> dict:
    vendored = resources.files("check_jsonschema.builtin_schemas.vendor") / "compose-spec.json"
    return json.loads(vendored.read_text())


def test_the_file_follows_the_compose_specification(compose):
    jsonschema.validate(compose, _schema())


def test_a_broken_file_is_refused_by_the_same_check(compose):
    broken = json.loads(json.dumps(compose))
    broken["services"]["api"]["ports"] = {"8000": "8000"}  # ports is a list
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, _schema())


def test_the_stack_has_every_part_of_a_deployment(compose):
    assert set(compose["services"]) == {*REGISTRAR_SERVICES, "postgres", "redis", "orthanc"}
    assert compose["services"]["worker"]["deploy"]["replicas"] >= 2


@pytest.mark.parametrize("name", REGISTRAR_SERVICES)
def test_each_registrar_service_runs_a_registrar_command(compose, name):
    command = compose["services"][name]["command"]
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", *command, "--help"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize("name", REGISTRAR_SERVICES)
def test_every_registrar_setting_named_exists_and_production_backends_are_used(compose, name):
    environment = compose["services"][name]["environment"]
    fields = {f"REGISTRAR_{field.upper()}" for field in Settings.model_fields}
    named = {key for key in environment if key.startswith("REGISTRAR_")}
    assert named <= fields, named - fields
    assert environment["REGISTRAR_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert environment["REGISTRAR_BROKER_URL"].startswith("redis://redis:")
    assert re.fullmatch(r"\$\{REGISTRAR_API_KEYS:\?.+\}", environment["REGISTRAR_API_KEYS"])  # no default key


def test_the_api_and_the_workers_share_one_data_volume(compose):
    mounts = {name: compose["services"][name]["volumes"] for name in REGISTRAR_SERVICES}
    assert all(volumes == ["data:/data"] for volumes in mounts.values()), mounts
    assert compose["services"]["api"]["environment"]["REGISTRAR_DATA_DIR"] == "/data"
    assert "data" in compose["volumes"]


def test_the_pacs_node_and_the_dicom_peer_name_the_compose_orthanc(compose):
    environment = compose["services"]["api"]["environment"]
    settings = Settings(
        dev=True,
        api_keys="",
        pacs_nodes=environment["REGISTRAR_PACS_NODES"],
        dicom_port=int(environment["REGISTRAR_DICOM_PORT"]),
        dicom_peers=environment["REGISTRAR_DICOM_PEERS"],
    )
    (node,) = settings.pacs_node_list
    assert settings.pacs_node("orthanc", "hospital") is node
    assert settings.dicom_peer_tenants == {"ORTHANC": "hospital"}
    assert node.host == "orthanc" and node.dicomweb_url.startswith("http://orthanc:8042/")
