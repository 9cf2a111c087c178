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
- ``"check"``: both, and the joint result is kept unless a view's own registration fits that
  view clearly better: its eq. (1) energy (pixels that differ, ``energy.binary_energy``) on the
  view's first DSA selection (the segmentation's, the same for both candidates) is lower than the
  joint result's by more than ``CHECK_TOLERANCE`` of the joint one in some view. A view registered
  on its own always fits its selection a little better (its depth follows the selection's vessel
  width, at most 11 % fewer differing pixels from the true poses and the positioner readouts on
  the realistic phantoms); a wrong mutual geometry leaves a larger residual in the views the
  compromise fits badly (19–29 % in 7 of 8 jobs with per-view level-1 starts; benchmarks/README.md, "mutual_geometry").

The report (``registration.mutual_geometry``) gives the setting, the result used (``"joint"`` or
``"per-view"``), per view both candidates' energies (with ``"check"``) and, from the per-view
result, how far the mutual geometry it implies is from the starts' (:func:`view_refinement.inter_view_corrections`:
per view k ≥ 1 the translation (mm, view-k C-arm frame) and rotation (degrees) of the change of view
k's pose relative to view 0).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from worker.pipelines.dsa_mra.energy import binary_energy
from worker.pipelines.dsa_mra.reconstruction import Reconstruction
from worker.pipelines.dsa_mra.registration import Registration
from worker.pipelines.dsa_mra.segmentation import DsaSegment
from worker.pipelines.dsa_mra.view_refinement import inter_view_corrections
from worker.pipelines.dsa_mra.views import DsaView

# "check": the joint result stands unless a view's own registration lowers that view's eq. (1)
# energy by more than this fraction of the joint result's (benchmarks/README.md, "dsa-mra method settings")
CHECK_TOLERANCE = 0.15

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


def check(
    *,
    vessel: Reconstruction,
    views: list[DsaView],
    segments: list[DsaSegment],
    joint: Registration,
    single: Registration,
) -> tuple[bool, dict[str, Any]]:
    """Whether the ``joint`` result stands against the per-view one (``single``, :func:`combine`):
    the ``"check"`` rule of the module docstring on each view's first DSA selection. Returns the
    decision and per view both candidates' eq. (1) energies (pixels)."""

    def energies(registration: Registration) -> list[int]:
        return [
            binary_energy(vessel=vessel.model, mask=s.region.mask, geometry=v.geometry, transform=t)
            for s, v, t in zip(segments, views, registration.view_transforms, strict=True)
        ]

    joint_energies, single_energies = energies(joint), energies(single)
    keep = all(s >= (1.0 - CHECK_TOLERANCE) * j for j, s in zip(joint_energies, single_energies, strict=True))
    return keep, {"joint_energies": joint_energies, "per_view_energies": single_energies, "tolerance": CHECK_TOLERANCE}
