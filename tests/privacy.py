"""Patient data that must never reach a service log: the phantoms' PatientName and PatientID, and the
client file names the tests upload (named after a patient, as PACS exports name their files).

:func:`check_logs` runs at the end of every test session over each log file a test stack wrote
(``tests.integration.stack.LOG_FILES``; the fixture is in ``tests/conftest.py``).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path

from tests.phantoms.dicom import PATIENT_ID, PATIENT_NAME

#: What a client's file names look like in the tests: the patient's name and birth date.
CLIENT_FILE_NAME = "DOE^JOHN_19700101"

#: The name as written (``PHANTOM^TEST``) or with its components split by a space, the id as a whole
#: word, and the client name with or without its birth date.
_SENSITIVE = re.compile(
    "|".join(
        [
            re.escape(PATIENT_NAME),
            re.escape(PATIENT_NAME.replace("^", " ")),
            rf"\b{re.escape(PATIENT_ID)}\b",
            re.escape(CLIENT_FILE_NAME.split("_")[0]),
        ]
    )
)


def leaks(paths: Iterable[Path]) -> list[str]:
    """``path:line: text`` of every line of ``paths`` naming the patient or a client file name."""
    found = []
    for path in paths:
        if not path.exists():
            continue
        with path.open(errors="replace") as fh:
            for number, line in enumerate(fh, 1):
                if _SENSITIVE.search(line):
                    found.append(f"{path}:{number}: {line.strip()[:300]}")
    return found


def check_logs(paths: Iterable[Path]) -> None:
    """Fail (AssertionError) when any of ``paths`` names the patient or a client file name."""
    found = leaks(paths)
    assert not found, "patient data in service logs:\n" + "\n".join(found[:20])
