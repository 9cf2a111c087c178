"""Hostile and malformed uploads: a clear 4xx problem, and no image row or staging file left behind."""

from __future__ import annotations

import gzip
import io
import struct
import tempfile
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest
import SimpleITK as sitk

from tests.integration.hostile import assert_refused, state
from tests.phantoms.dicom import write_dicom_series

pytestmark = pytest.mark.integration


def _nifti_bytes(array: np.ndarray, spacing=(1.0, 1.0, 1.0)) -> bytes:
    image = sitk.GetImageFromArray(array)
    if image.GetDimension() == 3:
        image.SetSpacing(spacing)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "image.nii"
        sitk.WriteImage(image, str(path))
        return path.read_bytes()


def _with_pixdim(raw: bytes, index: int, value: float) -> bytes:
    """Patch NIfTI-1 pixdim[index] (header offset 76 + 4·index)."""
    data = bytearray(raw)
    struct.pack_into("<f", data, 76 + 4 * index, value)
    return bytes(data)


def _zip(members: dict[str, bytes], *, compression=zipfile.ZIP_DEFLATED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=compression) as archive:
        for name, payload in members.items():
            archive.writestr(name, payload)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def dicom_parts(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dicom")
    vol = (np.arange(6 * 16 * 16).reshape(6, 16, 16) % 200).astype(np.int16)
    a = write_dicom_series(vol, directory=folder / "a", modality="CT", spacing=(1.0, 1.0, 2.0), origin=(0, 0, 0))
    b = write_dicom_series(vol, directory=folder / "b", modality="CT", spacing=(1.0, 1.0, 2.0), origin=(0, 0, 0))
    return {"a": [p.read_bytes() for p in a], "b": [p.read_bytes() for p in b]}


def _cases(dicom_parts):
    good_nifti = _nifti_bytes(np.ones((4, 8, 8), np.float32))
    nan = np.ones((4, 8, 8), np.float32)
    nan[1, 2, 3] = np.nan
    inf = np.ones((4, 8, 8), np.float32)
    inf[0, 0, 0] = np.inf
    series_a = dicom_parts["a"]
    noisy_gz = gzip.compress(_nifti_bytes(np.random.default_rng(0).random((4, 8, 8), dtype=np.float32)))
    gap = series_a[:2] + series_a[3:]
    bomb = _zip({"zeros.dcm": b"\0" * (40 * 1024 * 1024)})
    return {
        "truncated-dicom": ([("x.dcm", series_a[0][:-100], "application/dicom")], 400, "truncated-dicom"),
        "header-only-dicom": (
            [("x.dcm", series_a[0][: len(series_a[0]) // 3], "application/dicom")],
            400,
            "truncated-dicom",
        ),
        "not-dicom": ([("x.dcm", b"hello, this is not a DICOM file at all" * 10, "application/dicom")], 400, None),
        "mixed-series": (
            [(f"{i}.dcm", d, "application/dicom") for i, d in enumerate(series_a[:3] + dicom_parts["b"][:3])],
            422,
            "mixed-series",
        ),
        "slice-gap": ([(f"{i}.dcm", d, "application/dicom") for i, d in enumerate(gap)], 422, "slice-gap"),
        "4d-nifti": (
            [("v.nii", _nifti_bytes(np.ones((2, 3, 8, 8), np.float32)), "application/octet-stream")],
            422,
            None,
        ),
        "nan-voxels": ([("v.nii", _nifti_bytes(nan), "application/octet-stream")], 422, "non-finite-voxels"),
        "inf-voxels": ([("v.nii.gz", gzip.compress(_nifti_bytes(inf)), "application/gzip")], 422, "non-finite-voxels"),
        "zero-spacing": ([("v.nii", _with_pixdim(good_nifti, 1, 0.0), "application/octet-stream")], 422, "bad-spacing"),
        "negative-spacing": (
            [("v.nii", _with_pixdim(good_nifti, 2, -1.0), "application/octet-stream")],
            422,
            "bad-spacing",
        ),
        "truncated-gzip": ([("v.nii.gz", noisy_gz[: len(noisy_gz) // 2], "application/gzip")], 400, None),
        "zip-slip": ([("s.zip", _zip({"../../evil.dcm": series_a[0]}), "application/zip")], 400, "zip-slip"),
        "zip-slip-absolute": ([("s.zip", _zip({"/etc/evil.dcm": series_a[0]}), "application/zip")], 400, "zip-slip"),
        "zip-bomb": ([("b.zip", bomb, "application/zip")], 413, "zip-bomb"),
        "empty-file": ([("e.nii", b"", "application/octet-stream")], 422, "empty-upload"),
        "wrong-part-type": ([("v.nii", good_nifti, "text/plain")], 415, "unsupported-media-type"),
        "two-niftis": (
            [("a.nii", good_nifti, "application/octet-stream"), ("b.nii", good_nifti, "application/octet-stream")],
            422,
            None,
        ),
    }


CASE_NAMES = [
    "truncated-dicom",
    "header-only-dicom",
    "not-dicom",
    "mixed-series",
    "slice-gap",
    "4d-nifti",
    "nan-voxels",
    "inf-voxels",
    "zero-spacing",
    "negative-spacing",
    "truncated-gzip",
    "zip-slip",
    "zip-slip-absolute",
    "zip-bomb",
    "empty-file",
    "wrong-part-type",
    "two-niftis",
]


@pytest.mark.parametrize("case", CASE_NAMES)
def test_bad_upload_refused_cleanly(embedded_stack, dicom_parts, case):
    files, status, code = _cases(dicom_parts)[case]
    client = embedded_stack.client()
    before = state(embedded_stack)
    response = client.post("/v1/images", files=[("files", f) for f in files])
    assert_refused(embedded_stack, response, before, status, code)
    assert response.json()["type"].startswith("urn:registrar:problem:")


def test_not_multipart_is_415(embedded_stack):
    response = embedded_stack.client().post(
        "/v1/images", content=b"raw", headers={"Content-Type": "application/octet-stream"}
    )
    assert response.status_code == 415
    assert response.json()["type"] == "urn:registrar:problem:unsupported-media-type"


def test_unexpected_field_is_422(embedded_stack):
    response = embedded_stack.client().post(
        "/v1/images", files=[("image", ("a.nii", b"x" * 400, "application/octet-stream"))]
    )
    assert response.status_code == 422
    assert response.json()["type"] == "urn:registrar:problem:unexpected-field"
    assert state(embedded_stack)[2] == []


def test_oversized_upload_is_413_and_leaves_nothing(embedded_stack):
    before = state(embedded_stack)
    limit = 64 * 1024 * 1024

    def body():
        yield b'--b\r\nContent-Disposition: form-data; name="files"; filename="big.nii"\r\n'
        yield b"Content-Type: application/octet-stream\r\n\r\n"
        chunk = b"\0" * (1024 * 1024)
        for _ in range(limit // len(chunk) + 4):
            yield chunk
        yield b"\r\n--b--\r\n"

    try:
        response = httpx.post(
            f"{embedded_stack.base_url}/v1/images",
            content=body(),
            headers={
                "Authorization": embedded_stack.client().headers["Authorization"],
                "Content-Type": "multipart/form-data; boundary=b",
            },
            timeout=60,
        )
        assert response.status_code == 413
        assert response.json()["type"] == "urn:registrar:problem:too-large"
    except httpx.HTTPError:
        pass  # the server may close the connection once it has answered 413
    assert state(embedded_stack) == before


def test_missing_or_wrong_key_is_401(embedded_stack):
    response = httpx.get(f"{embedded_stack.base_url}/v1/jobs")
    assert response.status_code == 401 and response.headers["content-type"] == "application/problem+json"
    response = httpx.get(f"{embedded_stack.base_url}/v1/jobs", headers={"Authorization": "Bearer wrong"})
    assert response.status_code == 401
