"""The session-end log check (tests/privacy.py) finds a planted line, and only that line."""

from __future__ import annotations

import pytest

from tests.integration.stack import LOG_FILES, Stack
from tests.phantoms.dicom import PATIENT_ID, PATIENT_NAME
from tests.privacy import CLIENT_FILE_NAME, check_logs, leaks

CLEAN = [
    "INFO registrar: upload stored image 3f2a (2 files, 4 KiB)",
    "INFO celery: Task worker.tasks.run_job succeeded in 1.2s",
    "WARNING registrar: part 1 (00001.dcm) refused: not-dicom; phantom tests PHANTOMS are not names",
]


@pytest.mark.parametrize(
    "planted",
    [
        f"INFO stored series of {PATIENT_NAME}",
        "WARNING patient PHANTOM TEST refused",
        f"ERROR PatientID={PATIENT_ID}, study 1.2.3",
        f"WARNING could not read /staging/{CLIENT_FILE_NAME}_3.dcm",
    ],
)
def test_a_planted_line_fails_the_check(tmp_path, planted):
    log = tmp_path / "api.log"
    log.write_text("\n".join([*CLEAN, planted, *CLEAN]) + "\n")
    assert leaks([log]) == [f"{log}:{len(CLEAN) + 1}: {planted}"]
    with pytest.raises(AssertionError, match="patient data"):
        check_logs([log])


def test_clean_logs_pass(tmp_path):
    log = tmp_path / "worker.log"
    log.write_text("\n".join(CLEAN) + "\n")
    check_logs([log, tmp_path / "never-written.log"])


def test_every_stack_log_is_registered_for_the_check(tmp_path):
    stack = Stack(data_dir=tmp_path / "data", broker_url="embedded")
    stack._log("api").close()
    assert tmp_path / "api.log" in LOG_FILES
    LOG_FILES.discard(tmp_path / "api.log")
