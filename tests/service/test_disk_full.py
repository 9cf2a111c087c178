"""A full data folder (a real 4 MiB tmpfs): uploads answer 507 and leave nothing; freed space works again."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from fastapi.testclient import TestClient

from service.main import create_app
from tests.integration.servers import small_tmpfs
from tests.service.conftest import KEYS, make_settings


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    with contextlib.ExitStack() as mounted:
        try:
            mount = mounted.enter_context(small_tmpfs(tmp_path / "disk", 4 << 20))
        except OSError as exc:
            pytest.skip(f"needs root to mount a small tmpfs ({exc})")
        yield mount


def _nifti(path: Path, side: int) -> Path:
    image = sitk.GetImageFromArray(np.random.default_rng(0).normal(100, 10, (side, side, side)).astype(np.float32))
    sitk.WriteImage(image, str(path))
    return path


def test_uploads_answer_507_when_the_disk_is_full_and_work_once_it_is_not(small_disk: Path, tmp_path: Path):
    app = create_app(make_settings(small_disk / "data"), run_reaper=False)
    big = _nifti(tmp_path / "big.nii", 128)  # 8 MiB: more than the whole disk
    small = _nifti(tmp_path / "small.nii", 16)
    with TestClient(app, headers={"Authorization": f"Bearer {KEYS['alpha']}"}) as client:
        refused = client.post(
            "/v1/images", files=[("files", ("big.nii", big.read_bytes(), "application/octet-stream"))]
        )
        assert refused.status_code == 507, refused.text
        body = refused.json()
        assert body["type"].endswith(":storage-full") and str(small_disk) not in body["detail"]
        assert list((small_disk / "data" / "staging").iterdir()) == []
        assert client.get("/v1/images").json()["data"] == []
        accepted = client.post(
            "/v1/images", files=[("files", ("small.nii", small.read_bytes(), "application/octet-stream"))]
        )
        assert accepted.status_code == 201, accepted.text
