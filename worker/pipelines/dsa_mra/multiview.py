"""Several DSA views of one MRA: their mutual geometry and the per-view transforms of one rigid MRA pose.

Registration optimises a single rigid pose of the MRA in view 0's C-arm frame; view k's transform
is ``relative_pose_k @ transform``, where ``relative_pose_k`` (view-0 C-arm → view-k C-arm, mm) is
fixed by the acquisition: ``initial_k · initial_0⁻¹`` from per-view initial transforms (the
contract's ``initial_transform`` list, or poses built from the DICOM positioner angles with
:func:`worker.imaging.carm.pose_from_positioner`). The views keep their mutual geometry; the
energy is the mean of the per-view energies (``energy.SmoothEnergy``).
"""

from __future__ import annotations

import numpy as np

from worker.imaging.carm import invert_rigid


def relative_poses(*, transforms: list[np.ndarray]) -> list[np.ndarray]:
    """``T_k · T_0⁻¹`` for per-view MRA → C-arm transforms ``T_k`` (identity for view 0)."""
    if not transforms:
        msg = "transforms must hold one 4x4 matrix per view, got none"
        raise ValueError(msg)
    inverse = invert_rigid(transforms[0])
    return [np.asarray(t, dtype=np.float64) @ inverse for t in transforms]


def view_transforms(*, transform: np.ndarray, relative: list[np.ndarray]) -> list[np.ndarray]:
    """Per-view MRA → C-arm transforms of one MRA pose ``transform`` (MRA → view-0 C-arm)."""
    return [np.asarray(pose, dtype=np.float64) @ np.asarray(transform, dtype=np.float64) for pose in relative]


def view_separation_deg(*, relative_pose: np.ndarray) -> float:
    """Angle (degrees) between the viewing directions (+z) of view 0 and the view ``relative_pose`` leads to.

    Two views near 0° or 180° apart constrain depth no better than one; 60–120° is best.
    """
    direction = np.asarray(relative_pose, dtype=np.float64)[2, :3]  # view-k +z in view-0 coordinates
    return float(np.degrees(np.arccos(np.clip(direction[2] / np.linalg.norm(direction), -1.0, 1.0))))
