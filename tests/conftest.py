"""Suite-wide markers: every test under a folder that starts real processes is an ``integration`` test."""

from __future__ import annotations

from pathlib import Path

import pytest

#: Folders whose tests start the real API, workers, Orthanc or a browser.
INTEGRATION_DIRS = ("integration", "pacs", "ui")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    root = Path(__file__).parent
    for item in items:
        parts = Path(item.path).relative_to(root).parts
        if parts and parts[0] in INTEGRATION_DIRS:
            item.add_marker(pytest.mark.integration)
