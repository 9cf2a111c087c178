"""The validated image and the store's canonical copy of it.

- ``Ingested``: what reading an upload gives (image, ``ImageMeta``, the sorted DICOM files).
- ``image_meta``: an ``ImageMeta`` from an image's own geometry.
- ``save_canonical(image, path)`` / ``load_canonical(path)``: the lossless copy (.mha) jobs read;
  ``save_canonical_voxels``: the same image from an upload's own voxel bytes (a plain NIfTI's), moved
  beside a header that names them.
- ``select_frame(image, *, frame)``: one 2D frame of a multi-frame projection.
- ``all_finite(array)``: the NaN/infinity check every reader applies to float pixels.

Geometry is ITK/LPS patient coordinates (mm) throughout.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import SimpleITK as sitk

from worker.imaging.meta import CArmTags, ImageMeta

#: What geometry is read from: an image, or a reader that has read a file's information (size, spacing,
#: origin, direction) without its voxels.
Geometry: TypeAlias = sitk.Image | sitk.ImageFileReader


@dataclass(frozen=True)
class Ingested:
    """A validated upload.

    ``image`` is scalar, float32 or its original integer type, in ITK/LPS geometry: a 3D volume,
    a 2D projection, or — for a multi-frame projection (XA/XRF cine) — a 3D stack of shape
    (columns, rows, frames) whose third axis is the frame index (spacing 1, no physical meaning;
    use :func:`select_frame`). ``meta`` always describes one frame for a projection.
    ``dicom_files`` are the series' DICOM files sorted by slice position (empty for NIfTI).
    """

    image: sitk.Image
    meta: ImageMeta
    dicom_files: tuple[Path, ...] = ()


def image_meta(
    image: Geometry,
    *,
    kind: str,
    modality: str,
    series: str | None = None,
    study: str | None = None,
    frame_of_reference: str | None = None,
    carm: CArmTags | None = None,
    number_of_frames: int = 1,
    extra: dict[str, Any],
) -> ImageMeta:
    """``ImageMeta`` with ``image``'s size, spacing (mm), origin (LPS mm) and direction."""
    return ImageMeta(
        kind=kind,
        modality=modality,
        size=tuple(int(s) for s in image.GetSize()),
        spacing=tuple(float(s) for s in image.GetSpacing()),
        origin=tuple(float(o) for o in image.GetOrigin()),
        direction=tuple(float(d) for d in image.GetDirection()),
        series_instance_uid=series,
        study_instance_uid=study,
        frame_of_reference_uid=frame_of_reference,
        carm=carm,
        number_of_frames=number_of_frames,
        extra=extra,
    )


def all_finite(array: np.ndarray) -> bool:
    """No NaN or infinity in ``array`` (any shape), checked 1 Mi values at a time to bound the scratch."""
    flat = array.reshape(-1)
    if flat.dtype.kind != "f":
        return True
    step = 1 << 20
    return all(np.isfinite(flat[start : start + step]).all() for start in range(0, flat.size, step))


def select_frame(image: sitk.Image, *, frame: int) -> sitk.Image:
    """Frame ``frame`` (0-based) of a projection as a 2D image (pixel spacing (du, dv) mm).

    A 2D image is its own frame 0; a 3D multi-frame stack (columns, rows, frames) gives its
    ``frame``-th plane.
    """
    frames = 1 if image.GetDimension() == 2 else image.GetSize()[2]
    if not 0 <= frame < frames:
        msg = f"frame must be in [0, {frames - 1}], got {frame}"
        raise ValueError(msg)
    return image if image.GetDimension() == 2 else image[:, :, frame]


def save_canonical(image: sitk.Image, path: Path) -> None:
    """Store ``image`` losslessly as MetaImage (``.mha``: full direction, raw pixels).

    Uncompressed on purpose: zlib on the canonical copy took ~60 s and ~1.8× the voxel data in extra
    memory for a 1 GiB noisy upload (benchmarks/uploads.py), and the copy is read back by every job.
    Written to a sibling temporary file and renamed, so a crash never leaves a partial copy.
    """
    if path.suffix.lower() != ".mha":
        msg = f"the canonical copy must be a .mha file, got {path.name}"
        raise ValueError(msg)
    partial = path.with_name(f".{path.stem}.partial.mha")
    sitk.WriteImage(image, str(partial), useCompression=False)
    partial.replace(path)


#: The line that ends a MetaImage header whose voxel data follow in the same file.
_LOCAL_DATA = b"ElementDataFile = LOCAL\n"
#: The voxel file beside a canonical copy that keeps an upload's own bytes (:func:`save_canonical_voxels`).
VOXEL_FILE = "image.raw"


def save_canonical_voxels(geometry: Geometry, *, pixel_id: int, source: Path, offset: int, path: Path) -> None:
    """Make ``source`` the voxel data of the canonical copy ``path``: moved beside it, never read or copied.

    For a file whose bytes from ``offset`` on are already the voxels :func:`save_canonical` would store:
    ``pixel_id``, little-endian, x fastest, then y, then z (a plain NIfTI's, behind its header).
    ``source`` is renamed to :data:`VOXEL_FILE` in ``path``'s folder (same filesystem) and ``path`` is a
    MetaImage header naming it, with ``HeaderSize = offset``: ITK reads the pair as one image. The
    header is ITK's own, written for a one-voxel image of ``geometry`` (an image or an
    ``ImageFileReader`` that read the information: size, spacing in mm, LPS origin and direction) and
    ``pixel_id``, with the real size put in. Measured on a 1 GiB float32 NIfTI (``ingest_to``, the file
    in the page cache): read by ITK and saved 6.1–6.7 s (load average 3.6), its voxels copied with
    ``copy_file_range`` 1.7–2.2 s, moved so 0.15–0.16 s (load 6.8; the NaN scan of
    :func:`worker.imaging.nifti.read_nifti`'s checks is most of it). The header is written last, to a sibling
    temporary file renamed into place, so a crash never leaves a copy that reads as complete.
    """
    size = tuple(int(s) for s in geometry.GetSize())
    probe = sitk.Image([1] * len(size), pixel_id)
    probe.SetSpacing(geometry.GetSpacing())
    probe.SetOrigin(geometry.GetOrigin())
    probe.SetDirection(geometry.GetDirection())
    partial = path.with_name(f".{path.stem}.partial.mha")
    sitk.WriteImage(probe, str(partial), useCompression=False)
    one_voxel = partial.read_bytes()
    ones = b"DimSize = " + b" ".join(b"1" for _ in size) + b"\n"
    end = one_voxel.find(_LOCAL_DATA)
    if end < 0 or one_voxel.count(ones) != 1 or b"HeaderSize" in one_voxel[:end]:
        msg = "ITK's MetaImage header is not of the expected form"
        raise RuntimeError(msg)
    header = one_voxel[:end].replace(ones, f"DimSize = {' '.join(map(str, size))}\n".encode())
    header += f"HeaderSize = {int(offset)}\nElementDataFile = {VOXEL_FILE}\n".encode()
    os.replace(source, path.with_name(VOXEL_FILE))
    partial.write_bytes(header)
    partial.replace(path)


def load_canonical(path: Path) -> sitk.Image:
    """Read a copy written by :func:`save_canonical`."""
    return sitk.ReadImage(str(path))
