"""Suite-wide markers: tests that start real processes are ``integration``; whole registrations are ``slow``.

``make test-fast`` leaves both out; ``make test`` runs everything. At the end of every session, the
logs the test stacks wrote are checked for patient data (``tests/privacy.py``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.integration.stack import LOG_FILES
from tests.privacy import check_logs

#: Folders whose tests start the real API, workers, Orthanc or a browser.
INTEGRATION_DIRS = ("integration", "pacs", "ui")


#: Modules whose tests run whole registrations or compile kernels for seconds each (measured with
#: ``pytest --durations``): below the integration stacks, but not fast.
SLOW_MODULES = frozenset(
    {
        "test_cli.py",
        "kernels/test_warmup.py",
        "pipelines/dsa_mra/test_pipeline.py",
        "pipelines/dsa_mra/test_registration.py",
        "pipelines/dsa_mra/test_energy.py",
        "pipelines/dsa_mra/test_extraction.py",
        "pipelines/pet_ct/test_mutual_information.py",
        "pipelines/pet_ct/test_pipeline_landmarks.py",
    }
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    root = Path(__file__).parent
    for item in items:
        relative = Path(item.path).relative_to(root)
        if relative.parts and relative.parts[0] in INTEGRATION_DIRS:
            item.add_marker(pytest.mark.integration)
        elif relative.as_posix() in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session", autouse=True)
def no_patient_data_in_stack_logs():
    """At the end of the session, after every stack stopped: no log a stack wrote names the patient."""
    yield
    check_logs(sorted(LOG_FILES))
