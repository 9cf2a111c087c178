"""Pre-alignment: FOV offset, centres of mass, and the no-overlap error."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct.prealign import bounds_mm, centre_of_mass_mm, initial_translation, overlap_fraction


def _box(size=(20, 20, 10), spacing=(1.0, 1.0, 2.0), origin=(0.0, 0.0, 0.0), cube=None) -> sitk.Image:
    arr = np.zeros(size[::-1], dtype=np.uint8)
    if cube is not None:
        (x0, x1), (y0, y1), (z0, z1) = cube
        arr[z0:z1, y0:y1, x0:x1] = 1
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    return img


def test_bounds_include_voxel_edges() -> None:
    lo, hi = bounds_mm(_box(origin=(1.0, 2.0, 3.0)))
    np.testing.assert_allclose(lo, [0.5, 1.5, 2.0])
    np.testing.assert_allclose(hi, [20.5, 21.5, 22.0])


def test_fov_offset_is_the_initial_translation() -> None:
    img = _box()
    t, source = initial_translation(fixed=img, moving=img, fov_offset_mm=(1.0, -2.0, 5.0))
    np.testing.assert_allclose(t, [1.0, -2.0, 5.0])
    assert source == "fov_offset"


def test_centres_of_mass_are_aligned_without_an_offset() -> None:
    fixed = _box(cube=((2, 6), (2, 6), (2, 4)))  # centre index (3.5, 3.5, 2.5) -> (3.5, 3.5, 5.0) mm
    moving = _box(origin=(10.0, 0.0, 0.0), cube=((4, 8), (2, 6), (2, 4)))  # (15.5, 3.5, 5.0) mm
    np.testing.assert_allclose(centre_of_mass_mm(fixed), [3.5, 3.5, 5.0])
    t, source = initial_translation(
        fixed=fixed, moving=moving, fov_offset_mm=None, fixed_mask=fixed, moving_mask=moving
    )
    np.testing.assert_allclose(t, [12.0, 0.0, 0.0])
    assert source == "centres_of_mass"


def test_fields_of_view_that_cannot_overlap_are_refused() -> None:
    fixed = _box()
    moving = _box(origin=(0.0, 0.0, 100.0))
    assert overlap_fraction(fixed=fixed, moving=moving, translation_mm=(0, 0, 0)) == 0.0
    with pytest.raises(PipelineError) as err:
        initial_translation(fixed=fixed, moving=moving, fov_offset_mm=(0.0, 0.0, -50.0))
    assert err.value.code == "no-overlap"
    assert err.value.field == "params.fov_offset_mm"
    # the right offset makes them overlap
    t, _ = initial_translation(fixed=fixed, moving=moving, fov_offset_mm=(0.0, 0.0, 100.0))
    assert overlap_fraction(fixed=fixed, moving=moving, translation_mm=t) == pytest.approx(1.0)
