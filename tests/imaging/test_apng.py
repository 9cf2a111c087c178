"""The APNG writer: Pillow decodes every frame exactly, one file frame per frame given (repeats too)."""

import numpy as np
import pytest
from PIL import Image, ImageSequence

from worker.imaging.apng import write_apng


@pytest.mark.parametrize(("shape", "mode"), [((17, 23), "L"), ((17, 23, 3), "RGB"), ((17, 23, 4), "RGBA")])
def test_every_frame_round_trips_through_pillow(tmp_path, shape, mode):
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, size=shape, dtype=np.uint8) for _ in range(4)]
    frames.append(frames[-1].copy())  # a repeated frame stays a frame of its own (Pillow's writer merges it)
    path = write_apng(tmp_path / "cine.png", frames, delay_ms=250)
    with Image.open(path) as image:
        assert image.format == "PNG" and image.is_animated and image.n_frames == 5
        decoded = [(np.asarray(f.convert(mode)), f.info["duration"]) for f in ImageSequence.Iterator(image)]
    for (pixels, duration), frame in zip(decoded, frames, strict=True):
        np.testing.assert_array_equal(pixels, frame)
        assert duration == 250


def test_one_frame_is_a_plain_png_to_any_decoder(tmp_path):
    frame = np.arange(12, dtype=np.uint8).reshape(3, 4)
    with Image.open(write_apng(tmp_path / "one.png", [frame], delay_ms=100)) as image:
        np.testing.assert_array_equal(np.asarray(image), frame)
        assert getattr(image, "n_frames", 1) == 1


@pytest.mark.parametrize(
    ("frames", "delay_ms", "message"),
    [
        ([], 250, "at least one frame"),
        ([np.zeros((4, 4), dtype=np.float32)], 250, "uint8"),
        ([np.zeros((4, 4, 2), dtype=np.uint8)], 250, "uint8"),
        ([np.zeros((4, 4), dtype=np.uint8), np.zeros((4, 5), dtype=np.uint8)], 250, "first frame's shape"),
        ([np.zeros((4, 4), dtype=np.uint8)], 0, "delay_ms"),
    ],
)
def test_bad_frames_are_refused(tmp_path, frames, delay_ms, message):
    with pytest.raises(ValueError, match=message):
        write_apng(tmp_path / "bad.png", frames, delay_ms=delay_ms)
