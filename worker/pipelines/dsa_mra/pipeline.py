"""The ``dsa-mra`` pipeline: register DSA views to an MRA through a reconstructed reference vessel.

Stages (``progress.stage``): ``geometry`` (DSA frames, intrinsics, initial poses), ``mip``,
``segment_mra`` (region growing on the MIP), ``segment_dsa`` (region growing on every DSA),
``extract`` (3D extraction, the paper's Fig. 2), ``fuzzy`` (fuzzy-connectedness reconstruction),
``register`` (HSA over the rigid pose, :func:`registration.register`), ``evaluate`` (the Table 1
protocol, when ``params.evaluation``), ``render`` (virtual DSA, overlays, navigation, 3D
reconstruction from ≥ 3 views, the cine overlay of a multi-frame DSA, ``report.json``).

Modules: :mod:`views` (stage ``geometry``: frames, intrinsics, initial poses), :mod:`segmentation`
(``mip`` … ``fuzzy``), :mod:`registration` and :mod:`mutual_geometry` (``register``), :mod:`evaluation` (``evaluate``),
:mod:`render` (``render``). This module is the job itself: :func:`run`.

Choices where the contract is silent:

- *Several views* (``params.mutual_geometry``, default ``"check"``; :mod:`mutual_geometry`,
  :func:`register_views`; ``registration.mutual_geometry``): each view is registered on its own
  from its own start; from those poses, each slid along its own ray to agree best with the mutual
  geometry of the starts (view k's pose relative to view 0 is ``initial_k · initial_0⁻¹``), one
  rigid pose of the MRA is optimised over all views, then each view's pose is refined on its own
  selection, regularised towards the joint pose (:mod:`view_refinement`; the report gives the
  inter-view correction found, ``registration.inter_view``). The joint result is kept unless a
  view's own pose fits that view clearly better (the mutual geometry of the starts is wrong).
  ``"trusted"`` registers jointly only, ``"per-view"`` each view on its own only.
- *Two registration passes* (``segmentation.refine_selection``, default on): after the first
  registration every DSA selection is re-grown around the registered projection of the MRA vessel
  (:func:`region_growing.refine_to_projection`) and the pose is refined over the finest blur
  level and the BFGS polish (``SELECTION_PASS_LEVELS``); the refined pose is kept only when its
  eq. (1) energy on the re-grown selections is lower than the first pose's; the report lists the
  passes kept and that decision.
- *Depth uncertainty* (``report.depth_uncertainty_mm``, mm along view 0's ray through the
  registered vessel): how far the pose moves along that ray, the other parameters following,
  before the final smooth energy rises by ``optimizer.depth_rise`` (:func:`registration.depth_interval`);
  one view sees depth only through the magnification.
- *Evaluation* (``params.evaluation``, needs ``params.markers``): A's Table 1 protocol
  (:func:`evaluation.evaluate`) from this job's registered pose as the gold standard, on the final
  DSA selections, one registration pass per start; ``evaluation_plot.png`` is its Fig. 5 plot.
- *One annealing picture*: the views share one optimised pose, so ``annealing.png`` shows the
  HSA history of the job (all passes), not one picture per view.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from worker.imaging.carm import projection_matrix
from worker.pipelines.base import Artifact, PipelineInput, PipelineResult, Progress
from worker.pipelines.dsa_mra.annealing import AnnealingSettings
from worker.pipelines.dsa_mra.energy import binary_energy
from worker.pipelines.dsa_mra.evaluation import evaluate, evaluation_plot
from worker.pipelines.dsa_mra.metrics import marker_report
from worker.pipelines.dsa_mra.multiview import relative_poses
from worker.pipelines.dsa_mra.mutual_geometry import (
    CHECK_TOLERANCE,
    DISAGREEMENT_MM,
    MAX_ROTATION_DEG,
    NEAR_TOLERANCE,
    agreement,
    combine,
    joint_settings,
    own_poses_win,
)
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.projection import binary_projection
from worker.pipelines.dsa_mra.reconstruction import Reconstruction
from worker.pipelines.dsa_mra.region_growing import refine_to_projection
from worker.pipelines.dsa_mra.registration import Registration, View, register
from worker.pipelines.dsa_mra.render import PNG, navigation, render
from worker.pipelines.dsa_mra.segmentation import DsaSegment, Segmentation, segment
from worker.pipelines.dsa_mra.views import DsaView

__all__ = ["register_selections", "run", "segment", "Segmentation"]

# HSA levels (the finest of ``sigmas_px``) of the second pass on the re-grown selections, before its
# polish (benchmarks/README.md, "dsa-mra method settings").
SELECTION_PASS_LEVELS = 1


def _view_summary(
    view: DsaView,
    transform: np.ndarray,
    segment: DsaSegment,
    mask: np.ndarray,
    energy: int,
    seeds_mm: np.ndarray,
    mra_auto: bool,
) -> dict[str, Any]:
    return {
        "transform": transform.tolist(),
        "projection_matrix": projection_matrix(geometry=view.geometry, transform=transform).tolist(),
        "energy": int(energy),
        "seed_mra": seeds_mm.tolist(),
        "seed_dsa": segment.seeds_uv.tolist(),
        "seed_dsa_snapped": segment.region.seeds[:, ::-1].tolist(),
        "auto_seed": bool(segment.auto or mra_auto),
        "auto_seed_mra": bool(mra_auto),
        "auto_seed_dsa": bool(segment.auto),
        "frame": view.frame,
        "dsa_mask_pixels": int(mask.sum()),
        "dsa_mask_pixels_first_selection": int(segment.region.mask.sum()),
        "object_pixel_mm": segment.pixel_mm,
    }


def _register_pass(
    *,
    vessel: Reconstruction,
    views: list[DsaView],
    starts: list[np.ndarray],
    masks: list[np.ndarray],
    settings: AnnealingSettings,
    rng: np.random.Generator,
    progress: Progress,
    span: tuple[float, float],
) -> Registration:
    """One :func:`registration.register` of the vessel to the selections ``masks`` from the per-view
    ``starts`` (MRA → view-k C-arm; their mutual geometry is kept), reporting progress in ``span``."""
    low, high = span
    relative = relative_poses(transforms=starts)
    return register(
        vessel=vessel.model,
        views=[
            View(mask=m, geometry=v.geometry, relative_pose=r) for m, v, r in zip(masks, views, relative, strict=True)
        ],
        initial_transform=starts[0],
        settings=settings,
        rng=rng,
        progress=lambda f: progress("register", low + (high - low) * f),
    )


def register_selections(
    *,
    vessel: Reconstruction,
    views: list[DsaView],
    segments: list[DsaSegment],
    params: DsaMraParams,
    progress: Progress,
    span: tuple[float, float] = (0.25, 0.6),
) -> tuple[list[Registration], list[np.ndarray], dict[str, Any]]:
    """Register the vessel to the DSA selections; with ``refine_selection``, re-grow every selection
    around the registered projection (:func:`region_growing.refine_to_projection`) and refine the
    pose over the ``SELECTION_PASS_LEVELS`` finest blur levels and the polish. The refinement is
    kept only when its pose has a smaller eq. (1) energy on the re-grown selections (summed over the views) than the first
    pass' pose; otherwise the first pass and its selections stand. Returns the passes (the last
    one is the result), the selections it was registered to and what the refinement did. The
    starts are the views' ``initial_transform``; the second pass starts from the first pass'
    per-view transforms. ``span``: the share of the job's progress (fractions) this takes."""
    growth = params.segmentation.settings()
    settings = params.optimizer.settings()
    rng = np.random.default_rng(params.optimizer.random_seed)
    first_masks = [s.region.mask for s in segments]
    low, high = span
    middle = low + (high - low) * (0.7 if growth.refine_selection else 1.0)

    def one_pass(
        starts: list[np.ndarray], masks: list[np.ndarray], pass_settings, low: float, high: float
    ) -> Registration:
        return _register_pass(
            vessel=vessel,
            views=views,
            starts=starts,
            masks=masks,
            settings=pass_settings,
            rng=rng,
            progress=progress,
            span=(low, high),
        )

    first = one_pass([v.initial_transform for v in views], first_masks, settings, low, middle)
    if not growth.refine_selection:
        return [first], first_masks, {"applied": False}
    refined = []
    for dsa_segment, view, transform, mask in zip(segments, views, first.view_transforms, first_masks, strict=True):
        projection = binary_projection(vessel=vessel.model, geometry=view.geometry, transform=transform)
        grown = refine_to_projection(
            contrast=dsa_segment.contrast,
            projection=projection,
            seed_level=float(dsa_segment.region.levels.min()),
            settings=growth,
        )
        refined.append(grown if grown.any() else mask)
    second = one_pass(
        first.view_transforms,
        refined,
        replace(settings, sigmas_px=settings.sigmas_px[-SELECTION_PASS_LEVELS:]),
        middle,
        high,
    )
    before = sum(
        binary_energy(vessel=vessel.model, mask=m, geometry=v.geometry, transform=t)
        for m, v, t in zip(refined, views, first.view_transforms, strict=True)
    )
    after = int(sum(second.energies))
    note = {
        "applied": True,
        "accepted": after < before,
        "energy_first_pose": int(before),
        "energy_refined_pose": after,
        "refined_pass_seconds": second.seconds,
    }
    if after < before:
        return [first, second], refined, note
    return [first], first_masks, note


def register_views(
    *,
    vessel: Reconstruction,
    views: list[DsaView],
    segments: list[DsaSegment],
    params: DsaMraParams,
    progress: Progress,
) -> tuple[list[Registration], list[np.ndarray], dict[str, Any], dict[str, Any]]:
    """Register ``views`` jointly, each on its own, or each on its own and then jointly from where
    their poses agree (kept unless a view fits better on its own), as ``params.mutual_geometry`` says
    (:mod:`mutual_geometry`). Returns the passes (the last one is the result), the selections
    registered to, what the selection refinement did (:func:`register_selections`; per view when
    the views were registered on their own) and the ``registration.mutual_geometry`` report."""
    mode = params.mutual_geometry
    if len(views) == 1 or mode == "trusted":
        passes, masks, note = register_selections(
            vessel=vessel, views=views, segments=segments, params=params, progress=progress
        )
        return passes, masks, note, {"setting": mode, "used": "joint"}
    share = 0.3 / len(views)  # of the register stage's progress, 0.25–0.55; the joint pass of "check" 0.55–0.6
    runs = [
        register_selections(
            vessel=vessel,
            views=[view],
            segments=[dsa_segment],
            params=params,
            progress=progress,
            span=(0.25 + index * share, 0.25 + (index + 1) * share),
        )
        for index, (view, dsa_segment) in enumerate(zip(views, segments, strict=True))
    ]
    starts = [view.initial_transform for view in views]
    passes, masks, note = combine(runs=runs, starts=starts)
    own = [view_passes[-1] for view_passes, _, _ in runs]
    report: dict[str, Any] = {
        "setting": mode,
        "used": "per-view",
        "inter_view_from_starts": passes[-1].inter_view,
        "per_view_depth": [
            {
                "params": r.params.tolist(),
                "center_mm": r.center.tolist(),
                "depth_interval_mm": list(r.depth_interval_mm),
            }
            for r in own
        ],
    }
    if mode == "per-view":
        return passes, masks, note, report
    relative = relative_poses(transforms=starts)
    found = agreement(
        transforms=passes[-1].view_transforms,
        relative=relative,
        points_mm=vessel.model.points_mm,
        weights=vessel.model.membership,
    )
    report.update(found.to_dict())
    joint = _register_pass(
        vessel=vessel,
        views=views,
        starts=[pose @ found.start for pose in relative],
        masks=masks,
        settings=joint_settings(params.optimizer.settings()),
        rng=np.random.default_rng(params.optimizer.random_seed),
        progress=progress,
        span=(0.55, 0.6),
    )
    report.update(
        {
            "joint_energies": [int(e) for e in joint.energies],
            "per_view_energies": [int(e) for e in passes[-1].energies],
            "tolerance": CHECK_TOLERANCE,
            "near_tolerance": NEAR_TOLERANCE,
            "disagreement_limit_mm": DISAGREEMENT_MM,
            "max_rotation_deg": MAX_ROTATION_DEG,
        }
    )
    if own_poses_win(
        joint_energies=list(joint.energies),
        own_energies=list(passes[-1].energies),
        disagreement_mm=found.disagreement_mm,
        rotations_deg=[change["rotation_deg"] for change in passes[-1].inter_view],
    ):
        return passes, masks, note, report
    report["used"] = "joint"
    return [*passes[:-1], joint], masks, note, report


def run(inputs: dict[str, Any], params: DsaMraParams, progress: Progress, workdir: Path) -> PipelineResult:
    """Register ``inputs["dsa"]`` (list of projection inputs) to ``inputs["mra"]`` (volume); files go to ``workdir``."""
    workdir = Path(workdir)
    mra: PipelineInput = inputs["mra"]
    seg = segment(mra=mra, dsa=list(inputs["dsa"]), params=params, progress=progress)
    grid, volume, views, mip, vessel, segments = seg.grid, seg.volume, seg.views, seg.mip, seg.vessel, seg.segments
    mra_region, mra_seeds_mm, mra_auto = seg.mra_region, seg.mra_seeds_mm, seg.mra_auto
    report: dict[str, Any] = {}
    artifacts: list[Artifact] = []

    with progress.stage("register", 0.25):
        passes, masks, refinement, mutual = register_views(
            vessel=vessel, views=views, segments=segments, params=params, progress=progress
        )
        registration = passes[-1]
        transforms = registration.view_transforms
        if params.markers is not None:
            report["markers"] = marker_report(
                markers_mm=np.asarray(params.markers.mra_mm),
                markers_px=[np.asarray(p) for p in params.markers.dsa_px],
                geometries=[v.geometry for v in views],
                transforms=transforms,
            )
    if params.evaluation is not None:
        with progress.stage("evaluate", 0.6):
            relative = relative_poses(transforms=transforms)
            report["evaluation"] = evaluate(
                vessel=vessel.model,
                views=[
                    View(mask=m, geometry=v.geometry, relative_pose=r)
                    for m, v, r in zip(masks, views, relative, strict=True)
                ],
                gold_transform=registration.transform,
                markers_mm=np.asarray(params.markers.mra_mm),
                markers_px=[np.asarray(p) for p in params.markers.dsa_px],
                center_mm=grid.center_lps(),
                levels=params.evaluation.levels,
                starts=params.evaluation.starts,
                settings=params.optimizer.settings(),
                rng=np.random.default_rng(params.optimizer.random_seed + 1),
                progress=lambda f: progress("evaluate", 0.6 + 0.3 * f),
            )
            report["evaluation"]["gold"] = (
                "the registered pose of this job (its final masks, one registration pass per start)"
            )
            path = workdir / "evaluation_plot.png"
            evaluation_plot(report["evaluation"], path=path)
            artifacts.append(Artifact(name="evaluation_plot.png", path=path, media_type=PNG))
    with progress.stage("render", 0.9):
        pictures, rendered = render(
            workdir=workdir,
            mra=mra.image,
            grid=grid,
            views=views,
            masks=masks,
            transforms=transforms,
            vessel=vessel,
            mip_image=mip.image,
            mra_region=mra_region,
            passes=passes,
            dsa=[item.image for item in inputs["dsa"]],
        )
        artifacts.extend(pictures)
        report.update(rendered)
        if params.navigation is not None:
            report["navigation"] = navigation(
                params=params, views=views, transforms=transforms, volume=volume, grid=grid
            )

    report.update(
        {
            "stage_seconds": dict(progress.stage_seconds),
            "parameters": {
                "dsa_polarity": params.dsa_polarity,
                "mip_axis": int(seg.axis),
                "segmentation": params.segmentation.settings().to_dict(),
                "mra_thresholds": mra_region.thresholds.tolist(),
                "dsa_thresholds": [s.region.thresholds.tolist() for s in segments],
                "extraction": params.reconstruction.extraction().to_dict(),
                "reconstruction": params.reconstruction.reconstruction().to_dict(),
                "affinity": vessel.affinity.to_dict(),
                "optimizer": registration.settings,
                "random_seed": params.optimizer.random_seed,
            },
            "depth_uncertainty_mm": float(max(-registration.depth_interval_mm[0], registration.depth_interval_mm[1])),
            "mra_selection_pixels": int(mra_region.mask.sum()),
            "extracted_voxels": int(seg.extraction.mask.sum()),
            "vessel_voxels": int(vessel.mask.sum()),
            "registration": {
                "passes": [
                    {
                        "params": r.params.tolist(),
                        "center_mm": r.center.tolist(),
                        "smooth_energy": r.smooth_energy,
                        "energies": [int(e) for e in r.energies],
                        "n_evaluations": r.n_evaluations,
                        "seconds": r.seconds,
                        "n_points": r.n_points,
                        "sigmas_px": list(r.settings["sigmas_px"]),
                    }
                    for r in passes
                ],
                "selection_refinement": refinement,
                "mutual_geometry": mutual,
                "depth_interval_mm": list(registration.depth_interval_mm),
                "view_corrections": registration.view_corrections,
                "inter_view": registration.inter_view,
                "params_meaning": "per pass: (tx, ty, tz mm, θ, φ, ψ deg) about center_mm (view-0 C-arm) from the pass's start pose",
            },
        }
    )
    summary = {
        "views": [
            _view_summary(v, t, s, m, e, mra_seeds_mm, mra_auto)
            for v, t, s, m, e in zip(views, transforms, segments, masks, registration.energies, strict=True)
        ],
        "report": report,
    }
    path = workdir / "report.json"
    path.write_text(json.dumps(summary, indent=2))
    artifacts.append(Artifact(name="report.json", path=path, media_type="application/json"))
    progress("done", 1.0)
    return PipelineResult(summary=summary, artifacts=artifacts)
