"""Display slices for the slice browser: planes, indices, layers, radiological orientation, PNG bytes."""

import io

import numpy as np
import pytest
import SimpleITK as sitk
from PIL import Image

from worker.imaging.fusion import encode_png
from worker.imaging.slices import LAYERS, FusionVolumes, render_slice

WINDOW = (0.0, 255.0)


def _volume(array_zyx: np.ndarray, spacing=(1.0, 1.0, 1.0), direction=None, origin=(0.0, 0.0, 0.0)) -> sitk.Image:
    image = sitk.GetImageFromArray(array_zyx.astype(np.float32))
    image.SetSpacing(spacing)
    image.SetOrigin(origin)
    if direction is not None:
        image.SetDirection(np.asarray(direction, dtype=float).ravel().tolist())
    return image


def _pair(ct: sitk.Image, pet: sitk.Image | None = None, **kwargs) -> FusionVolumes:
    if pet is None:
        pet = sitk.Image(ct)
    return FusionVolumes(ct=ct, pet=pet, ct_window=WINDOW, pet_window=WINDOW, alpha_ct=0.4, alpha_pet=0.6, **kwargs)


def _ramp(shape_zyx=(5, 6, 7)) -> np.ndarray:
    z, y, x = np.indices(shape_zyx)
    return (100 * z + 10 * y + x).astype(np.float32)


def test_axial_slice_rows_run_anterior_to_posterior_and_columns_right_to_left():
    """Identity direction: LPS x (to the patient's left) along columns, y (to posterior) down the rows."""
    ramp = _ramp() / 4  # 0 … 115.5 inside the (0, 255) window
    volumes = _pair(_volume(ramp))
    for k in range(5):
        assert np.array_equal(
            render_slice(volumes, plane="axial", index=k, layer="fixed"), np.rint(ramp[k]).astype(np.uint8)
        )
    picture = render_slice(volumes, plane="axial", index=1, layer="fixed")
    assert picture[0, 0] == 25 and picture[0, 6] == 26 and picture[5, 0] == 38  # x along columns, y down the rows


def test_coronal_and_sagittal_put_superior_at_the_top():
    ramp = _ramp()
    volumes = _pair(_volume(ramp / 4))
    coronal = render_slice(volumes, plane="coronal", index=2, layer="fixed")
    sagittal = render_slice(volumes, plane="sagittal", index=3, layer="fixed")
    assert coronal.shape == (5, 7) and sagittal.shape == (5, 6)
    assert np.array_equal(coronal, np.rint(ramp[::-1, 2, :] / 4).astype(np.uint8))
    assert np.array_equal(sagittal, np.rint(ramp[::-1, :, 3] / 4).astype(np.uint8))


def test_a_flipped_index_axis_shows_the_same_anatomy():
    """The same object stored with its x index axis running to the patient's right: the picture is identical."""
    ramp = _ramp()
    plain = _pair(_volume(ramp))
    flipped = _pair(_volume(ramp[:, :, ::-1], direction=np.diag([-1.0, 1.0, 1.0]), origin=(6.0, 0.0, 0.0)))
    for plane, index, mirrored in (("axial", 2, 2), ("coronal", 4, 4), ("sagittal", 1, 5)):
        assert np.array_equal(
            render_slice(plain, plane=plane, index=index, layer="fixed"),
            render_slice(flipped, plane=plane, index=mirrored, layer="fixed"),
        ), plane


def test_anisotropic_slices_get_square_pixels():
    volumes = _pair(_volume(_ramp((4, 6, 8)) / 4, spacing=(0.5, 0.5, 1.5)))
    assert render_slice(volumes, plane="axial", index=0, layer="fixed").shape == (6, 8)
    assert render_slice(volumes, plane="coronal", index=0, layer="fixed").shape == (12, 8)  # 4 × 1.5 / 0.5 rows
    assert (
        volumes.slice_count("axial") == 4
        and volumes.slice_count("coronal") == 6
        and volumes.slice_count("sagittal") == 8
    )


def test_layers_and_the_opacity_override():
    ct = _volume(np.full((3, 8, 8), 200.0))
    pet = _volume(np.full((3, 8, 8), 100.0))
    volumes = _pair(ct, pet, tiles=2)
    fused = render_slice(volumes, plane="axial", index=1, layer="fused")
    assert fused[0, 0].tolist() == [round(0.4 * 200 + 0.6 * 100), 80, 80]
    assert render_slice(volumes, plane="axial", index=1, layer="fused", alpha_pet=0.0)[0, 0].tolist() == [200, 200, 200]
    assert render_slice(volumes, plane="axial", index=1, layer="fused", alpha_pet=1.0)[0, 0].tolist() == [100, 0, 0]
    assert render_slice(volumes, plane="axial", index=1, layer="moving").max() == 100
    board = render_slice(volumes, plane="axial", index=1, layer="checkerboard")
    assert board[0, 0] == 200 and board[0, 7] == 100 and board[7, 7] == 200
    assert set(LAYERS) == {"fused", "fixed", "moving", "checkerboard"}


@pytest.mark.parametrize(
    ("plane", "index", "layer"),
    [
        ("axial", 5, "fused"),
        ("axial", -1, "fused"),
        ("coronal", 6, "fixed"),
        ("oblique", 0, "fused"),
        ("axial", 0, "x"),
        ("axial", 1.0, "fused"),
        ("axial", True, "fused"),
    ],
)
def test_bad_requests_raise(plane, index, layer):
    with pytest.raises(ValueError, match=r"index|plane|layer"):
        render_slice(_pair(_volume(_ramp())), plane=plane, index=index, layer=layer)


def test_volumes_must_share_one_grid():
    with pytest.raises(ValueError, match="one grid"):
        _pair(_volume(_ramp()), _volume(_ramp(), spacing=(2.0, 1.0, 1.0)))


def test_encode_png_round_trips():
    picture = render_slice(_pair(_volume(_ramp())), plane="axial", index=1, layer="fused")
    decoded = np.asarray(Image.open(io.BytesIO(encode_png(picture))))
    assert np.array_equal(decoded, picture)
    with pytest.raises(ValueError, match="uint8"):
        encode_png(picture.astype(np.float32))
