"""``registrar run`` runs the same pipeline locally on files, with a progress bar, into an output folder."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import SimpleITK as sitk

from tests.integration.data import pet_ct_pair, write_nifti


def _run_pet_ct(*, fixed, moving, landmarks, params, out, cwd=None) -> subprocess.CompletedProcess[str]:
    """``registrar run pet-ct`` in a fresh process (from ``cwd``), its output captured."""
    argv = [
        "run",
        "pet-ct",
        "--fixed",
        str(fixed),
        "--moving",
        str(moving),
        "--landmarks",
        str(landmarks),
        "--params",
        str(params),
        "--out",
        str(out),
    ]
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *argv], capture_output=True, text=True, timeout=300, cwd=cwd
    )


def test_run_pet_ct_landmarks(tmp_path):
    pair = pet_ct_pair(np.random.default_rng(21))
    ct = write_nifti(pair.ct, tmp_path / "ct.nii.gz")
    pet = write_nifti(pair.pet, tmp_path / "pet.nii.gz")
    landmarks = tmp_path / "landmarks.json"
    landmarks.write_text(
        json.dumps({"fixed_mm": pair.landmarks_fixed.tolist(), "moving_mm": pair.landmarks_moving.tolist()})
    )
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"method": "landmarks", "landmark_transform": "rigid"}))
    out = tmp_path / "out"
    proc = _run_pet_ct(fixed=ct, moving=pet, landmarks=landmarks, params=params, out=out, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "100%" in proc.stderr  # the progress bar reached the end
    result = json.loads((out / "result.json").read_text())
    assert result["transform"]["type"] == "rigid"
    assert np.abs(np.array(result["transform"]["matrix"]) - pair.matrix).max() < 1e-6
    for name in result["artifacts"]:
        assert (out / name).is_file(), name
    resampled = sitk.ReadImage(str(out / "pet_on_ct.nii"))
    assert resampled.GetSize() == pair.ct.GetSize()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["ct.nii.gz", "pet.nii.gz", "landmarks.json", "params.json", "out"]
    )


def test_run_reports_pipeline_errors(tmp_path):
    pair = pet_ct_pair(np.random.default_rng(22))
    ct = write_nifti(pair.ct, tmp_path / "ct.nii.gz")
    landmarks = tmp_path / "landmarks.json"
    flat = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]]
    landmarks.write_text(json.dumps({"fixed_mm": flat, "moving_mm": flat}))
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"method": "landmarks"}))
    proc = _run_pet_ct(fixed=ct, moving=ct, landmarks=landmarks, params=params, out=tmp_path / "out")
    assert proc.returncode != 0
    assert "invalid-params" in proc.stderr and "params.landmarks" in proc.stderr
