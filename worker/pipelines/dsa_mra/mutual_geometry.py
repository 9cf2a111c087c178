"""Several DSA views: register them jointly (the starts' mutual geometry) or each on its own.

The joint registration (:func:`pipeline.register_selections` over all views; :func:`pipeline.register_views`
runs the candidates, this module combines the per-view runs and judges them) keeps the views'
mutual geometry from their initial transforms (``multiview.relative_poses``). That geometry is
right when the starts come from one acquisition (the positioner readouts of one run), and then the
other views fix each view's depth. When the starts were made independently (per-view starts from
different runs, a table move between them) it is wrong, and the joint pose is a compromise that
the regularised per-view refinement (:mod:`view_refinement`) does not fully undo. Registered each
on its own (the whole one-view registration per view, restarts and second pass included), every
view's pose is what its own image says: in-plane as good as one view gets, its depth only from the
magnification.

``params.mutual_geometry`` chooses:

- ``"trusted"``: the joint registration only (the starts' mutual geometry is right);
- ``"per-view"``: every view registered on its own from its own start;
- ``"check"`` (default): every view registered on its own first; then the views' own poses,
  each slid along its own ray (the one direction a view hardly sees) to agree best with the
  starts' mutual geometry (:func:`agreement`), give the start of a short joint registration
  (:func:`joint_settings`) on the same selections. The joint result is kept unless a view's
  own registration fits that view clearly better (:func:`own_poses_win`): its eq. (1) energy
  (pixels that differ) is lower than the joint result's by more than ``CHECK_TOLERANCE`` of the
  joint one in some view — or by more than ``NEAR_TOLERANCE`` where the views' own poses disagree
  by more than ``DISAGREEMENT_MM`` after the slides — and the views' own poses imply a plausible
  change of the mutual geometry (a rotation of at most ``MAX_ROTATION_DEG``). Both candidates are judged on the same selections, and the joint one
  starts where the views' own poses agree, so its residual is what the mutual geometry costs:
  at most 11.7 % more differing pixels than the views' own poses from the true poses and the
  positioner readouts (16 jobs), 23–39 % in the view the compromise fits worst in 8 of 8 jobs with per-view
  level-1 starts, on the realistic phantoms; on the small clean test phantoms 9 % (views on their
  own 5° apart), and 23 % once, from a view registered on its own 17° off
  (benchmarks/README.md, "mutual_geometry"). A view on its own leaves its depth to the magnification;
  the joint result fixes it by the other views.

The report (``registration.mutual_geometry``) gives the setting, the result used (``"joint"`` or
``"per-view"``), with ``"check"`` both candidates' energies per view, the views' disagreement and
depth slides (:class:`Agreement`), and, from the per-view
result, how far the mutual geometry it implies is from the starts' (:func:`view_refinement.inter_view_corrections`:
per view k ≥ 1 the translation (mm, view-k C-arm frame) and rotation (degrees) of the change of view
k's pose relative to view 0).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from worker.imaging.carm import invert_rigid
from worker.pipelines.dsa_mra.annealing import AnnealingSettings
from worker.pipelines.dsa_mra.registration import Registration
from worker.pipelines.dsa_mra.view_refinement import inter_view_corrections

# "check": the joint result stands unless a view's own registration lowers that view's eq. (1) energy
# by more than this fraction of the joint result's (benchmarks/README.md, "mutual_geometry")
CHECK_TOLERANCE = 0.15
# ... and the views' own poses change their mutual geometry by at most this rotation (degrees). Independent
# Table 1 level-1 errors of two views' starts (± 4° about each axis) rotate it by at most 13.9°; a view
# of a small tree registered on its own can fit its selection better in a wrong pose (17° off on the
# small clean test phantom), which no energy of that view tells from a wrong mutual geometry.
MAX_ROTATION_DEG = 15.0
# ... or, where the views' own poses disagree by more than DISAGREEMENT_MM after the slides (a joint pose
# then leaves about half of that in each view: more than the 0.5 mm the target allows), by more than
# NEAR_TOLERANCE, provided no view's own pose fits more than NEAR_TOLERANCE worse than the joint result
# (a view whose own registration failed). The realistic phantoms' right mutual geometries disagree by
# 0.06–0.99 mm; the clean set's per-view level-1 starts by 0.33–3.70 mm, three of them with gaps of only
# 8.8–12.6 % and joint results 0.57–0.72 mm RPD RMS (benchmarks/README.md, "mutual_geometry").
DISAGREEMENT_MM = 2.5
NEAR_TOLERANCE = 0.05
# the joint registration of "check" starts at the agreed pose: depth is scanned this far (mm) along view
# 0's ray instead of the full settings.depth_scan_mm (the views' disagreement is 0.1–4.3 mm RMS)
JOINT_DEPTH_SCAN_MM = 10.0

Selections = tuple[list[Registration], list[np.ndarray], dict[str, Any]]


def combine(*, runs: list[Selections], starts: list[np.ndarray]) -> Selections:
    """One result from per-view runs (each ``register_selections`` on one view): the passes of
    every view in view order, then a final :class:`Registration` whose ``view_transforms``,
    ``energies`` and ``masks`` are each view's own; ``transform``, ``params``, ``center`` and
    ``depth_interval_mm`` are view 0's (its own depth interval along its ray), ``smooth_energy``
    the mean over the views, ``inter_view`` the change of the mutual geometry from the
    ``starts`` (MRA → C-arm per view) to the registered poses."""
    finals = [passes[-1] for passes, _, _ in runs]
    transforms = [final.transform for final in finals]
    first = finals[0]
    final = Registration(
        transform=first.transform,
        view_transforms=transforms,
        energies=[final.energies[0] for final in finals],
        smooth_energy=float(np.mean([final.smooth_energy for final in finals])),
        params=first.params,
        center=first.center,
        history=[],
        n_evaluations=sum(p.n_evaluations for passes, _, _ in runs for p in passes),
        seconds=sum(p.seconds for passes, _, _ in runs for p in passes),
        settings=first.settings,
        n_points=first.n_points,
        attempts=max(final.attempts for final in finals),
        depth_interval_mm=first.depth_interval_mm,
        inter_view=inter_view_corrections(before=starts, after=transforms),
    )
    passes = [p for view_passes, _, _ in runs for p in view_passes]
    masks = [view_masks[0] for _, view_masks, _ in runs]
    note = {"per_view": [view_note for _, _, view_note in runs]}
    return [*passes, final], masks, note


@dataclass(frozen=True)
class Agreement:
    """How well the views' own poses agree with the starts' mutual geometry (:func:`agreement`).

    ``disagreement_mm``: RMS distance (mm) between the views' placements of the vessel points in view
    0's C-arm frame after the depth slides; ``depths_mm``: per view the slide along its own ray
    through its vessel centre (mm, positive away from the source); ``start``: view 0's own pose slid
    by its depth (MRA LPS → view-0 C-arm), where the joint registration of ``"check"`` starts."""

    disagreement_mm: float
    depths_mm: np.ndarray
    start: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the start pose)."""
        return {"disagreement_mm": self.disagreement_mm, "depth_slides_mm": self.depths_mm.tolist()}


def agreement(
    *, transforms: list[np.ndarray], relative: list[np.ndarray], points_mm: np.ndarray, weights: np.ndarray
) -> Agreement:
    """Do the per-view poses ``transforms`` (MRA LPS → view-k C-arm) agree with the mutual geometry
    ``relative`` (view-0 C-arm → view-k C-arm, from the starts), up to a slide of each along its own ray?

    View k places MRA point p at ``q_k = relative_k⁻¹ (transforms_k p + d_k u_k)`` in view 0's frame,
    with ``u_k`` the unit ray (view-k frame) from its source through the weighted centroid of the
    vessel ``points_mm`` (MRA LPS, ``weights`` ≥ 0). The slides d_k minimise the weighted sum over
    points and view pairs of ``|q_k − q_l|²`` (linear least squares: the slides move every point of a
    view alike, so only the views' weighted centroids enter); the disagreement is the RMS of
    ``|q_k − q_l|`` at those slides, over points (weighted) and pairs. A rotation error or a shift
    across a ray cannot be slid away; a depth error can, which is what one view leaves open."""
    points = np.asarray(points_mm, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    weights = weights / weights.sum() if weights.sum() > 0 else np.full(len(points), 1.0 / len(points))
    homogeneous = np.column_stack((points, np.ones(len(points))))
    placed, units, rays = [], [], []  # per view: the points in view 0's frame, u_k, u_k in view 0's frame
    for transform, pose in zip(transforms, relative, strict=True):
        back = invert_rigid(np.asarray(pose, dtype=np.float64))
        carm = homogeneous @ np.asarray(transform, dtype=np.float64).T
        centre = weights @ carm[:, :3]
        placed.append((carm @ back.T)[:, :3])
        units.append(centre / np.linalg.norm(centre))
        rays.append(back[:3, :3] @ units[-1])
    pairs = [(k, m) for k in range(len(placed)) for m in range(k + 1, len(placed))]
    system = np.zeros((3 * len(pairs), len(placed)))
    target = np.zeros(3 * len(pairs))
    for row, (k, m) in enumerate(pairs):
        system[3 * row : 3 * row + 3, k], system[3 * row : 3 * row + 3, m] = rays[k], -rays[m]
        target[3 * row : 3 * row + 3] = weights @ (placed[m] - placed[k])
    depths = np.linalg.lstsq(system, target, rcond=None)[0]
    squares = [
        weights @ np.sum((placed[k] + depths[k] * rays[k] - placed[m] - depths[m] * rays[m]) ** 2, axis=1)
        for k, m in pairs
    ]
    start = np.array(transforms[0], dtype=np.float64)
    start[:3, 3] += depths[0] * units[0]
    return Agreement(disagreement_mm=float(np.sqrt(np.mean(squares))), depths_mm=depths, start=start)


def own_poses_win(
    *, joint_energies: list[int], own_energies: list[int], disagreement_mm: float, rotations_deg: list[float]
) -> bool:
    """The ``"check"`` decision: whether the views' own poses (eq. (1) energies ``own_energies``, pixels
    that differ per view) replace the joint result (``joint_energies``, the same selections). Yes when
    the mutual geometry they imply turns by at most ``MAX_ROTATION_DEG`` (``rotations_deg``: per view
    k ≥ 1, :func:`view_refinement.inter_view_corrections`) and some view's own pose fits better by more
    than ``CHECK_TOLERANCE`` of the joint energy, or, with the views ``disagreement_mm`` apart after the
    depth slides (:func:`agreement`) beyond ``DISAGREEMENT_MM``, by more than ``NEAR_TOLERANCE`` while no
    view's own pose fits worse than the joint result by more than ``NEAR_TOLERANCE``."""
    if any(rotation > MAX_ROTATION_DEG for rotation in rotations_deg):
        return False
    gains = [1.0 - own / joint if joint > 0 else 0.0 for joint, own in zip(joint_energies, own_energies, strict=True)]
    if max(gains) > CHECK_TOLERANCE:
        return True
    return disagreement_mm > DISAGREEMENT_MM and max(gains) > NEAR_TOLERANCE and min(gains) >= -NEAR_TOLERANCE


def joint_settings(settings: AnnealingSettings) -> AnnealingSettings:
    """The schedule of ``"check"``'s joint registration from the agreed pose: the finest HSA level of each
    stage, a depth scan of ± ``JOINT_DEPTH_SCAN_MM``, no restarts (the per-view registrations
    before it searched, restarts included)."""
    return replace(
        settings,
        sigmas_px=settings.sigmas_px[-1:],
        joint_sigmas_px=settings.joint_sigmas_px[-1:],
        depth_scan_mm=min(settings.depth_scan_mm, JOINT_DEPTH_SCAN_MM),
        restarts=0,
    )
