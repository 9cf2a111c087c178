"""The install is what the project says: elastix-enabled SimpleITK, pinned deps, committed OpenAPI up to date."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import SimpleITK

from service.cli import openapi_document

ROOT = Path(__file__).resolve().parent.parent


def test_simpleitk_has_elastix():
    assert hasattr(SimpleITK, "ElastixImageFilter"), (
        "plain SimpleITK replaced SimpleITK-SimpleElastix (docs/hazards.md)"
    )
    assert hasattr(SimpleITK, "TransformixImageFilter")


def _lock() -> dict[str, str]:
    """``{name: version}`` of every pin in requirements.lock."""
    pins: dict[str, str] = {}
    for raw in (ROOT / "requirements.lock").read_text().splitlines():
        line = raw.strip()
        if "==" in line and not line.startswith(("#", "--")):
            name, _, rest = line.partition("==")
            pins[name.split("[")[0].strip().lower().replace("_", "-")] = rest.split()[0].rstrip("\\").strip()
    return pins


def test_the_lock_pins_every_dependency_with_hashes_and_keeps_plain_simpleitk_out():
    text = (ROOT / "requirements.lock").read_text()
    pins = _lock()
    assert "simpleitk" not in pins and "simpleitk-simpleelastix" in pins
    assert text.count("==") <= text.count("--hash=sha256:"), "every pin carries its hashes"
    assert "SimpleITK<0" in (ROOT / "constraints.txt").read_text()  # what keeps plain SimpleITK out of the lock
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    for dep in project["dependencies"] + extras["test"] + extras["dev"]:
        name = dep.split("[")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower().replace("_", "-")
        assert pins.get(name), f"{name} is not pinned in requirements.lock (run make lock)"


def test_committed_openapi_matches_the_app():
    committed = (ROOT / "openapi" / "openapi.json").read_text()
    assert json.loads(committed) == json.loads(openapi_document()), "run `make openapi` and commit openapi/openapi.json"


@pytest.mark.slow  # seconds: a subprocess, a compile or a timed wait; make test runs it
def test_the_api_validates_every_pipelines_params_without_loading_numba():
    """The API process imports parameter models only: numba (compiled kernels, threads) stays in the workers."""
    script = (
        "import sys\n"
        "import service.main\n"
        "from worker.pipelines import PIPELINES\n"
        "for spec in PIPELINES.values():\n"
        "    spec.load_params_model().model_validate({})\n"
        "print(sorted(m for m in ('numba', 'matplotlib') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stderr[-2000:]
