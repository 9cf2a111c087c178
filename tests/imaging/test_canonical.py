"""worker.imaging.canonical: the lossless store copy."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from tests.imaging.support import OBLIQUE
from worker.imaging.canonical import load_canonical, save_canonical


def test_canonical_copy_is_lossless(tmp_path):
    image = sitk.GetImageFromArray(np.random.default_rng(5).normal(size=(4, 5, 6)).astype(np.float32))
    image.SetSpacing((0.5, 0.6, 0.7))
    image.SetOrigin((1.0, -2.0, 3.0))
    image.SetDirection(OBLIQUE.ravel().tolist())
    save_canonical(image, tmp_path / "copy.mha")
    back = load_canonical(tmp_path / "copy.mha")
    assert back.GetSpacing() == image.GetSpacing() and back.GetOrigin() == image.GetOrigin()
    assert back.GetDirection() == image.GetDirection()
    np.testing.assert_array_equal(sitk.GetArrayFromImage(back), sitk.GetArrayFromImage(image))
    assert [p.name for p in tmp_path.iterdir()] == ["copy.mha"]
    with pytest.raises(ValueError, match=r"\.mha"):
        save_canonical(image, tmp_path / "copy.nii")
