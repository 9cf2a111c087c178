"""The storage SCP: C-ECHO, C-STORE of every accepted class and transfer syntax into the peer's tenant,
stable series → image records by the upload validation, refusals that leave nothing behind."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pydicom
import pytest
from fastapi.testclient import TestClient
from pydicom.data import get_testdata_file
from pydicom.uid import (
    DeflatedExplicitVRLittleEndian,
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    JPEG2000Lossless,
    JPEGLSLossless,
    RLELossless,
    generate_uid,
)
from sqlalchemy import select

from service.main import create_app
from service.store.models import Image, ReceivedSeries
from tests.pacs import dimse
from tests.pacs.conftest import auth, make_settings
from tests.phantoms import dicom as phantom

PEERS = "MODALITY:alpha,BETA_PACS:beta"


@pytest.fixture
def scp(tmp_path: Path) -> Iterator[TestClient]:
    settings = make_settings(tmp_path / "data", dicom_port=0, dicom_peers=PEERS, dicom_stable_s=0.3)
    with TestClient(create_app(settings, run_reaper=False)) as client:
        yield client


def _port(client: TestClient) -> int:
    return client.app.state.dicom_scp.port


def _images(client: TestClient, tenant: str = "alpha", want: int = 1, timeout_s: float = 30.0) -> list[dict]:
    """Poll until ``want`` images are listed and nothing is still being received (or the time is up)."""
    deadline = time.monotonic() + timeout_s
    while True:
        data = client.get("/v1/images", params={"limit": 100}, headers=auth(tenant)).json()["data"]
        if (len(data) >= want and not _pending(client)) or time.monotonic() > deadline:
            return data
        time.sleep(0.1)


def _pending(client: TestClient) -> int:
    with client.app.state.sessionmaker() as session:
        return len(
            session.scalars(select(ReceivedSeries).where(ReceivedSeries.status.in_(("receiving", "storing")))).all()
        )


def _staged(client: TestClient) -> list[Path]:
    root = client.app.state.store.root / "staging"
    return [p for p in root.rglob("*") if p.is_file()]


def _series(directory: Path, modality: str, syntax=ExplicitVRLittleEndian, slices: int = 3) -> list[Path]:
    values = np.random.default_rng(3).integers(0, 900, (slices, 40, 40)).astype(np.uint16)
    return phantom.write_dicom_series(
        values, directory=directory, modality=modality, spacing=(1.0, 1.0, 2.0), transfer_syntax=syntax
    )


def _deflated(files: list[Path]) -> list[Path]:
    for path in files:
        ds = pydicom.dcmread(path)
        ds.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
        ds.save_as(path, enforce_file_format=True)
    return files


def _own_series(name: str, tmp_path: Path) -> list[Path]:
    """A copy of one of pydicom's test files (compressed pixel data kept as is) in a series of its own."""
    ds = pydicom.dcmread(get_testdata_file(name))
    ds.SeriesInstanceUID = generate_uid()
    path = tmp_path / name
    ds.save_as(path, enforce_file_format=True)
    return [path]


def test_echo_from_a_peer_and_refusal_of_anyone_else(scp: TestClient) -> None:
    assert dimse.echo(_port(scp), calling="MODALITY") == 0x0000
    assert dimse.echo(_port(scp), calling="STRANGER") is None


def test_series_in_every_transfer_syntax_become_image_records(scp: TestClient, tmp_path: Path) -> None:
    cases = {
        "explicit": _series(tmp_path / "ct", "CT"),
        "implicit": _series(tmp_path / "pt", "PT", ImplicitVRLittleEndian),
        "rle": _series(tmp_path / "mr", "MR", RLELossless),
        "jpeg2000-lossless": _series(tmp_path / "j2k", "CT", JPEG2000Lossless),
        "jpeg-ls": _series(tmp_path / "jls", "CT", JPEGLSLossless),
        "deflate": _deflated(_series(tmp_path / "defl", "MR")),
        "jpeg-extended (SC)": _own_series("JPGExtended.dcm", tmp_path),
        "jpeg2000 (SC)": _own_series("JPEG2000.dcm", tmp_path),
        "jpeg-ls (MR)": _own_series("MR_small_jpeg_ls_lossless.dcm", tmp_path),
    }
    for name, files in cases.items():
        assert dimse.store(_port(scp), files, calling="MODALITY") == [0] * len(files), name
    images = _images(scp, want=len(cases))
    series = {
        pydicom.dcmread(files[0], stop_before_pixels=True).SeriesInstanceUID: name for name, files in cases.items()
    }
    assert {i["series_instance_uid"] for i in images} == set(series)
    by_series = {i["series_instance_uid"]: i for i in images}
    for uid, name in series.items():
        if name in ("explicit", "implicit", "rle", "jpeg2000-lossless", "jpeg-ls", "deflate"):
            assert by_series[uid]["kind"] == "volume" and by_series[uid]["size"] == [40, 40, 3], name
        assert by_series[uid]["study_instance_uid"], name
    assert _staged(scp) == []


def test_projections_and_multi_frame_classes(scp: TestClient, tmp_path: Path) -> None:
    frames = np.random.default_rng(4).integers(0, 255, (5, 32, 48)).astype(np.uint16)
    files = [
        phantom.write_xa(frames[0], path=tmp_path / "xa.dcm"),
        phantom.write_xa(frames, path=tmp_path / "xa_cine.dcm"),
        phantom.write_xa(frames[1], path=tmp_path / "rf.dcm", modality="RF"),
        phantom.write_enhanced_volume(
            frames, path=tmp_path / "enhanced_ct.dcm", modality="CT", frame_order=[4, 2, 0, 1, 3]
        ),
        phantom.write_enhanced_volume(frames, path=tmp_path / "enhanced_mr.dcm", modality="MR"),
    ]
    for f in files:  # each file is its own series
        assert dimse.store(_port(scp), [f], calling="MODALITY") == [0], f.name
    images = {i["series_instance_uid"]: i for i in _images(scp, want=len(files))}
    kinds = [images[pydicom.dcmread(f, stop_before_pixels=True).SeriesInstanceUID] for f in files]
    assert [(k["kind"], k["modality"]) for k in kinds] == [
        ("projection", "XA"),
        ("projection", "XA"),
        ("projection", "RF"),
        ("volume", "CT"),
        ("volume", "MR"),
    ]
    assert kinds[1]["number_of_frames"] == 5
    assert kinds[0]["carm"]["source_detector_mm"] == 1000.0


def test_peers_store_into_their_own_tenant(scp: TestClient, tmp_path: Path) -> None:
    files = _series(tmp_path / "ct", "CT")
    assert dimse.store(_port(scp), files, calling="BETA_PACS") == [0, 0, 0]
    assert len(_images(scp, tenant="beta")) == 1
    assert _images(scp, tenant="alpha", want=0) == []


def test_refused_association_leaves_nothing(scp: TestClient, tmp_path: Path) -> None:
    assert dimse.store(_port(scp), _series(tmp_path / "ct", "CT"), calling="STRANGER") is None
    assert dimse.store(_port(scp), _series(tmp_path / "ct2", "CT"), calling="MODALITY", called="SOMEONE_ELSE") is None
    assert _pending(scp) == 0 and _staged(scp) == []
    with scp.app.state.sessionmaker() as session:
        assert session.scalars(select(ReceivedSeries)).all() == []


def test_an_invalid_instance_gets_a_failure_status_and_leaves_nothing(scp: TestClient, tmp_path: Path) -> None:
    good = _series(tmp_path / "ct", "CT", slices=2)
    bad = tmp_path / "truncated.dcm"
    ds = pydicom.dcmread(good[0])
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.PixelData = ds.PixelData[: len(ds.PixelData) // 3]  # fewer bytes than Rows x Columns needs
    ds.save_as(bad, enforce_file_format=True)
    statuses = dimse.store(_port(scp), [bad, *good], calling="MODALITY")
    assert statuses[0] == 0xC000 and statuses[1:] == [0, 0]
    images = _images(scp)
    assert [i["series_instance_uid"] for i in images] == [pydicom.dcmread(good[0]).SeriesInstanceUID]
    assert _staged(scp) == []


def test_a_series_failing_series_validation_is_recorded_failed_and_kept_nowhere(
    scp: TestClient, tmp_path: Path
) -> None:
    files = _series(tmp_path / "ct", "CT", slices=3)
    odd = pydicom.dcmread(files[2])  # the same position as slice 0: a duplicate slice
    odd.ImagePositionPatient = pydicom.dcmread(files[0]).ImagePositionPatient
    odd.save_as(files[2], enforce_file_format=True)
    assert dimse.store(_port(scp), files, calling="MODALITY") == [0, 0, 0]  # each one is fine on its own
    assert _images(scp, want=0) == []
    with scp.app.state.sessionmaker() as session:
        row = session.scalars(select(ReceivedSeries)).one()
        assert row.status == "failed" and "slice" in row.error
        assert session.scalars(select(Image)).all() == []
    assert _staged(scp) == []


def test_the_scp_needs_peers_and_well_formed_ones(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="REGISTRAR_DICOM_PEERS"):
        make_settings(tmp_path, dicom_port=0)
    with pytest.raises(ValueError, match="AE:tenant"):
        make_settings(tmp_path, dicom_port=0, dicom_peers="NOTENANT")
    assert make_settings(tmp_path, dicom_peers="A:x, B:y").dicom_peer_tenants == {"A": "x", "B": "y"}
