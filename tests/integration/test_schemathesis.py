"""schemathesis against a live stack (API + worker) from ``/openapi.json``: every check, a fixed seed,
20 examples per operation, every phase the document allows; no failure, no error.

Hooks (``schemathesis_hooks.py``) give the stateful phase real volumes to upload and a STOW-RS body
encoding; the OpenAPI links (``service/api/openapi_links.py``) lead it from an image to a job and from a job
to every job route. ``schemathesis.toml`` says where schema-valid data may still be refused and why.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.stack import KEYS, Stack, reset_dir

pytestmark = pytest.mark.integration

HERE = Path(__file__).parent
SEED = 20261222
EXAMPLES = 20


@pytest.fixture(scope="module")
def fuzz_stack(tmp_path_factory):
    root = reset_dir(tmp_path_factory.mktemp("schemathesis"))
    # one active job per tenant: the jobs the stateful phase creates queue behind it (429), not for minutes
    stack = Stack(
        data_dir=root / "data", broker_url="embedded", extra_env={"REGISTRAR_MAX_ACTIVE_JOBS_PER_TENANT": "1"}
    )
    stack.start_api()
    stack.start_worker()
    yield stack
    stack.stop()


def test_schemathesis_finds_nothing(fuzz_stack, tmp_path):
    env = {
        **os.environ,
        "SCHEMATHESIS_HOOKS": "tests.integration.schemathesis_hooks",
        "PYTHONPATH": str(HERE.parents[1]),
    }
    command = [
        str(Path(sys.executable).with_name("schemathesis")),
        "--config-file",
        str(HERE / "schemathesis.toml"),
        "run",
        f"{fuzz_stack.base_url}/openapi.json",
        "--checks",
        "all",
        "--seed",
        str(SEED),
        "--max-examples",
        str(EXAMPLES),
        "--phases",
        "examples,coverage,fuzzing,stateful",
        "--workers",
        "1",
        "--request-timeout",
        "30",
        "--no-color",
        "--header",
        f"Authorization: Bearer {KEYS['alpha']}",
        "--generation-database",
        "none",
    ]
    proc = subprocess.run(command, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    summary = proc.stdout[proc.stdout.rfind("SUMMARY") :]
    print(summary)
    assert proc.returncode == 0, proc.stdout[-8000:] + proc.stderr[-2000:]
    counts = re.search(r"(\d+) generated, (\d+) passed", summary)
    assert "Tested: 22" in summary and counts and counts[1] == counts[2], summary
    assert "Failures:" not in summary and "Errors:" not in summary, summary
    assert fuzz_stack.api.poll() is None
    assert "Traceback" not in fuzz_stack.log("api")
