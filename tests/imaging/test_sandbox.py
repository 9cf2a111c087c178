"""worker.imaging.sandbox: the ingest in a disposable child; a crash or overrun is a refusal, not a dead caller."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import SimpleITK as sitk
from pydicom.uid import JPEG2000Lossless

from tests.phantoms.dicom import write_dicom_series, write_encapsulated
from worker.imaging.canonical import load_canonical
from worker.imaging.errors import ImageValidationError, UploadLimits
from worker.imaging.sandbox import ingest_isolated

JUNK_J2K = b"\xff\x4f\xff\x51" + bytes(range(256)) * 4


def _isolated(paths, tmp_path, *, timeout_s: float = 120.0):
    return ingest_isolated(
        paths, dest=tmp_path / "prepared", workdir=tmp_path / "work", limits=UploadLimits(), timeout_s=timeout_s
    )


def test_success_writes_the_canonical_copy_and_returns_meta(tmp_path):
    volume = np.arange(3 * 8 * 8, dtype=np.int16).reshape(3, 8, 8)
    series = write_dicom_series(volume, directory=tmp_path / "series", spacing=(1.0, 1.0, 2.0))
    meta = _isolated(series[::-1], tmp_path)
    assert meta.size == (8, 8, 3) and meta.spacing == pytest.approx((1.0, 1.0, 2.0))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(load_canonical(tmp_path / "prepared" / "image.mha")), volume)
    assert sorted(p.name for p in (tmp_path / "prepared" / "dicom").iterdir()) == [
        "00000.dcm",
        "00001.dcm",
        "00002.dcm",
    ]


def test_refusal_crosses_the_process_boundary_whole(tmp_path):
    volume = np.zeros((3, 8, 8), np.int16)
    a = write_dicom_series(volume, directory=tmp_path / "a")
    b = write_dicom_series(volume, directory=tmp_path / "b")
    with pytest.raises(ImageValidationError) as caught:
        _isolated([a[0], b[0]], tmp_path)
    assert caught.value.code == "mixed-series" and caught.value.field == "files"
    assert [entry["files"] for entry in caught.value.errors] == [1, 1]
    assert not (tmp_path / "prepared").exists()


def test_a_decoder_that_aborts_its_process_is_undecodable_pixel_data(tmp_path):
    path = write_encapsulated(tmp_path / "junk.dcm", fragments=[JUNK_J2K], transfer_syntax=JPEG2000Lossless)
    code = "import sys; from pathlib import Path; from worker.imaging.ingest import ingest; ingest([Path(sys.argv[1])], workdir=Path(sys.argv[2]))"
    plain = subprocess.run(
        [sys.executable, "-c", code, str(path), str(tmp_path / "plain")], capture_output=True, timeout=120
    )
    assert plain.returncode == -6  # SIGABRT: GDCM's uncaught C++ exception, as in the API before the sandbox
    with pytest.raises(ImageValidationError) as caught:
        _isolated([path], tmp_path)
    assert caught.value.code == "undecodable-pixel-data" and "-6" in caught.value.detail


def test_an_overrun_is_killed_and_reported(tmp_path):
    series = write_dicom_series(np.zeros((2, 8, 8), np.int16), directory=tmp_path / "series")
    with pytest.raises(ImageValidationError) as caught:
        _isolated(series, tmp_path, timeout_s=0.001)
    assert caught.value.code == "ingest-timeout"


def test_the_calling_process_never_loads_the_imaging_stack():
    code = "import sys, worker.imaging.sandbox; print(sorted({'SimpleITK', 'numpy', 'pydicom'} & set(sys.modules)))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout == "[]\n"


def test_a_jp2_box_pydicom_would_loop_on_is_refused(tmp_path):
    """pydicom 3.0.2 walks JP2 boxes forever when one has length 0; run isolated so a regression fails, not hangs."""
    box = b"\x00\x00\x00\x0cjP  \r\n\x87\n" + bytes(200)
    path = write_encapsulated(tmp_path / "box.dcm", fragments=[box], transfer_syntax=JPEG2000Lossless)
    with pytest.raises(ImageValidationError) as caught:
        _isolated([path], tmp_path, timeout_s=60)
    assert caught.value.code == "unsupported-transfer-syntax" and "JP2" in caught.value.detail


def _ingest_in_pool_child(paths, tmp_path):
    try:
        return "ok", _isolated(paths, tmp_path).size
    except BaseException as exc:  # noqa: BLE001  (sent back to the test, which fails on it)
        return "raised", repr(exc)


@pytest.mark.slow  # seconds: a subprocess, a compile or a timed wait; make test runs it
def test_a_celery_pool_child_may_run_the_ingest(tmp_path):
    """A Celery prefork (billiard) pool child is daemonic to multiprocessing, which refuses such a process
    children, and its authkey refuses to be pickled for the forkserver."""
    from billiard import get_context

    volume = np.arange(2 * 8 * 8, dtype=np.int16).reshape(2, 8, 8)
    series = write_dicom_series(volume, directory=tmp_path / "series")
    with get_context("spawn").Pool(1) as pool:  # spawned: it starts its own forkserver, as a pool child does
        answer = pool.apply(_ingest_in_pool_child, (series, tmp_path))
    assert answer == ("ok", (8, 8, 2)), answer
