"""Rigid 2D/3D registration of the reconstructed MRA vessel to one or more DSA vessel selections.

One rigid pose of the MRA is optimised in view 0's C-arm frame; view k sees
``relative_pose_k @ transform``. The pose is parametrised as ``rigid_matrix(params, center) @
initial_transform`` with params (tx, ty, tz mm, θ, φ, ψ degrees) about the C-arm axes through
``center``, the weighted centroid of the vessel points at the initial pose (rotating about the
object decouples rotation from translation). Coarse to fine over the blur σ of the DSA masks,
Hybrid Simulated Annealing (``annealing.hybrid_annealing``) minimises the smooth energy
``energy.SmoothEnergy``; a BFGS polish follows at ``settings.refine_sigma_px``. With several
views this runs twice: view 0 alone (levels ``sigmas_px``, polish), then all views together
(levels ``joint_sigmas_px``, polish): starting jointly loses the large depth errors of Table 1
(in a lateral second view they are shifts beyond any blur's reach). Between the two,
:func:`depth_scan` slides the pose along view 0's ray, where one view leaves it nearly free, to
the lowest joint energy; the joint stage starts from the initial pose instead when that has the
lower joint energy. Then each view's pose is refined on its own selection, regularised towards
the joint pose (:mod:`view_refinement`), because the views' mutual geometry taken from the
initial transforms may be wrong. *Restarts*: the final energy of a good fit depends on the case
(0.016–0.064 on the realistic phantoms), so no fixed threshold tells a local minimum; two searches
that end at the same lowest energy do. When an attempt ends above ``settings.restart_energy``, the
whole schedule runs again, alternately from the start and from the best pose so far kicked by up to
``RESTART_KICK``, up to
``settings.restarts`` times, until an attempt ends within ``settings.restart_agreement`` of the best
energy of the earlier attempts. *Guard*: every candidate — the initial pose and each
attempt's result — is judged by the smooth energy of all views at the polish blur, and the
lowest wins, so a registration started at the answer cannot leave it for a worse pose. The
binary energy of eq. (1) is reported per view at the end, and the depth uncertainty along view
0's ray (:func:`depth_interval`).

Parameter scales: one HSA unit of a parameter moves the projected vessel by σ detector pixels
(weighted RMS over the points) in the view where it moves most (:func:`pixel_sensitivity`). In
one view this makes the depth unit tz about z/r times the in-plane one (a depth change dz
magnifies by dz/z, moving a point at radius r by r·dz/z: depth is poorly constrained by one view),
while with a second, lateral view the same tz is an in-plane shift there and gets a unit to match.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy import optimize

from worker.imaging.carm import CArmGeometry, rigid_matrix
from worker.pipelines.dsa_mra.annealing import AnnealingSettings, anneal_level
from worker.pipelines.dsa_mra.energy import BlurredMask, SmoothEnergy, binary_energy, blurred_mask
from worker.pipelines.dsa_mra.vessel_model import VesselModel
from worker.pipelines.dsa_mra.view_refinement import inter_view_corrections, refine_view

DEPTH_STEP = 0.5  # depth_interval's step: half the polish blur's σ in view-0 pixels of tz
PROFILE_ITERATIONS = 8  # BFGS iterations of each profile_energy
PROFILE_DOUBLINGS = 3  # depth_interval: a side grows at most 2³ × its slide's end
PROFILE_BISECTIONS = 1  # ... and is placed within half of the last doubling
DEPTH_MAX_STEPS = 40
RESTART_KICK = (25.0, 4.0)  # a restart's start: the best pose ± up to 25 mm along z and ± 4° per axis


@dataclass(frozen=True)
class View:
    """One DSA view: ``mask`` (H, W) bool vessel selection, its geometry, and ``relative_pose`` (4×4),
    this view's C-arm frame from view 0's C-arm frame (identity for view 0)."""

    mask: np.ndarray
    geometry: CArmGeometry
    relative_pose: np.ndarray


@dataclass
class Registration:
    """Result of :func:`register`.

    ``transform``: MRA LPS → view-0 C-arm (4×4). ``view_transforms``: ``relative_pose_k @ transform``
    per view. ``energies``: eq. (1) per view (pixels that differ). ``smooth_energy``: the final
    ``E_σ`` at the finest σ. ``params``: (tx, ty, tz mm, θ, φ, ψ deg) from the initial pose about
    ``center`` (view-0 C-arm mm). ``history``: (energy, temperature) per HSA trajectory, all levels
    and attempts. ``attempts``: 1 + the restarts made (see ``AnnealingSettings.restart_agreement``).
    ``depth_interval_mm``: (behind, ahead) mm along view 0's ray within which the final energy
    rises by less than ``settings.depth_rise`` (:func:`depth_interval`): the depth uncertainty.
    With several views, ``view_corrections`` (per view, :class:`view_refinement.ViewCorrection`)
    and ``inter_view`` (per view k ≥ 1, :func:`view_refinement.inter_view_corrections`) say what
    the per-view refinement changed (each correction with the view's own depth interval along its
    ray); ``transform`` is then view 0's refined transform.
    """

    transform: np.ndarray
    view_transforms: list[np.ndarray]
    energies: list[int]
    smooth_energy: float
    params: np.ndarray
    center: np.ndarray
    history: list[tuple[float, float]]
    n_evaluations: int
    seconds: float
    settings: dict = field(default_factory=dict)
    n_points: int = 0
    attempts: int = 1
    depth_interval_mm: tuple[float, float] = (0.0, 0.0)
    view_corrections: list[dict] = field(default_factory=list)
    inter_view: list[dict] = field(default_factory=list)


def _validate(vessel: VesselModel, views: list[View], initial_transform: np.ndarray) -> np.ndarray:
    if not views:
        msg = "views must hold at least one DSA view, got none"
        raise ValueError(msg)
    for index, view in enumerate(views):
        if np.asarray(view.mask).shape != tuple(view.geometry.shape):
            msg = f"view {index}: mask shape must match geometry.shape {view.geometry.shape}, got {np.asarray(view.mask).shape}"
            raise ValueError(msg)
        if not np.asarray(view.mask).any():
            msg = f"view {index}: the DSA vessel mask is empty, got 0 pixels"
            raise ValueError(msg)
        relative = np.asarray(view.relative_pose, dtype=np.float64)
        if relative.shape != (4, 4) or not np.all(np.isfinite(relative)):
            msg = f"view {index}: relative_pose must be a finite 4x4 matrix, got shape {relative.shape}"
            raise ValueError(msg)
    matrix = np.asarray(initial_transform, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        msg = f"initial_transform must be a finite 4x4 matrix, got shape {matrix.shape}"
        raise ValueError(msg)
    if len(vessel.points_mm) < 3:
        msg = f"the vessel model needs at least 3 points, got {len(vessel.points_mm)}"
        raise ValueError(msg)
    return matrix


def pixel_sensitivity(
    *, points_carm: np.ndarray, weights: np.ndarray, center: np.ndarray, views: list[View]
) -> np.ndarray:
    """(6,) how far the projected vessel moves per unit of each parameter: for (tx, ty, tz) per mm and
    (θ, φ, ψ) per degree, the weighted RMS displacement (detector pixels) of the projected points,
    the largest over the views (central differences of ±0.1 mm / ±0.1°). ``points_carm`` are in
    view 0's C-arm frame (mm), ``center`` the rotation centre there."""
    step = 0.1
    sensitivity = np.zeros(6)
    homogeneous = np.column_stack((points_carm, np.ones(len(points_carm))))
    for view in views:
        projection = view.geometry.intrinsics() @ np.asarray(view.relative_pose, dtype=np.float64)[:3, :]
        for k in range(6):
            delta = np.zeros(6)
            delta[k] = step
            ends = []
            for sign in (1.0, -1.0):
                moved = homogeneous @ (projection @ rigid_matrix(params=sign * delta, center=center)).T
                ends.append(moved[:, :2] / moved[:, 2:])
            shift = np.sum((ends[0] - ends[1]) ** 2, axis=1) / (2.0 * step) ** 2
            sensitivity[k] = max(sensitivity[k], float(np.sqrt(np.average(shift, weights=weights))))
    return np.maximum(sensitivity, 1e-9)


def polish(
    energy: Callable[[np.ndarray], tuple[float, np.ndarray]], params: np.ndarray, scales: np.ndarray, iterations: int
) -> tuple[np.ndarray, float]:
    """BFGS on ``energy`` (``params -> (E, ∇E)``) from ``params`` in units ``scales``; keeps the start if BFGS ends higher."""
    start_value = energy(params)[0]

    def scaled(y: np.ndarray) -> tuple[float, np.ndarray]:
        value, gradient = energy(y * scales)
        return value, gradient * scales

    polished = optimize.minimize(scaled, params / scales, jac=True, method="BFGS", options={"maxiter": int(iterations)})
    if polished.fun <= start_value:
        return polished.x * scales, float(polished.fun)
    return params, float(start_value)


def view0_ray(*, energy: SmoothEnergy, params: np.ndarray) -> np.ndarray:
    """(3,) unit direction (view-0 C-arm frame) of view 0's ray from its source, the C-arm origin, through
    the rotation centre of ``energy`` moved by the translation of ``params``: the depth direction that
    :func:`depth_scan`, :func:`profile_energy` and :func:`depth_interval` move the pose along."""
    moved_centre = energy.center + params[:3]
    return moved_centre / np.linalg.norm(moved_centre)


def depth_scan(
    *, energy: SmoothEnergy, params: np.ndarray, step_mm: float, range_mm: float, source_detector_mm: float
) -> tuple[np.ndarray, float]:
    """Slide the pose along view 0's ray through the rotation centre and keep the best joint energy.

    One view leaves depth nearly free: after the view-0 stage the pose may sit tens of mm off along
    the ray from view 0's source (the C-arm origin) through the object, which a second, lateral view
    sees as a shift far beyond the blur. ``energy`` (all views, at a blur level set by the caller)
    is evaluated at ``params`` moved by ``s·d`` for s in [−range_mm, range_mm] at ``step_mm``
    (mm; ``d`` the unit ray direction through the moved centre, view-0 C-arm frame), keeping the
    object's centre between 5 % and 95 % of the source–detector distance. Returns (params, energy);
    the start is kept unless a scanned pose is lower.
    """
    moved_centre = energy.center + params[:3]
    direction = view0_ray(energy=energy, params=params)
    best, best_value = np.asarray(params, dtype=np.float64), energy(params)[0]
    offsets = np.arange(-range_mm, range_mm + 0.5 * step_mm, step_mm)
    depths = moved_centre[2] + offsets * direction[2]
    offsets = offsets[(depths > 0.05 * source_detector_mm) & (depths < 0.95 * source_detector_mm)]
    for offset in offsets:
        candidate = np.r_[params[:3] + offset * direction, params[3:]]
        value = energy(candidate)[0]
        if value < best_value:
            best, best_value = candidate, value
    return best, float(best_value)


def profile_energy(
    *, energy: SmoothEnergy, params: np.ndarray, offset_mm: float, scales: np.ndarray, iterations: int
) -> float:
    """The lowest ``energy`` with the pose moved ``offset_mm`` along view 0's ray through the moved
    rotation centre of ``params``, over the other five parameters (the two translations across the
    ray and the three rotations; BFGS from there, ``iterations`` at most, in units ``scales``: the
    six parameters' units). The profile of the energy along the ray: where a rotation or a shift
    across the ray partly undoes a depth error it stays low although the plain slide rises."""
    direction = view0_ray(energy=energy, params=params)
    across = np.linalg.qr(np.column_stack((direction, np.eye(3))))[0][:, 1:3]
    basis = np.zeros((6, 5))
    basis[:3, :2] = across * min(scales[0], scales[1])
    basis[3:, 2:] = np.diag(scales[3:])
    base = np.r_[params[:3] + offset_mm * direction, params[3:]]

    def moved(y: np.ndarray) -> tuple[float, np.ndarray]:
        value, gradient = energy(base + basis @ y)
        return value, basis.T @ gradient

    start = moved(np.zeros(5))[0]
    found = optimize.minimize(moved, np.zeros(5), jac=True, method="BFGS", options={"maxiter": int(iterations)})
    return float(min(found.fun, start))


def depth_interval(
    *, energy: SmoothEnergy, params: np.ndarray, scales: np.ndarray, rise: float, max_steps: int
) -> tuple[float, float]:
    """How far (mm) the pose may move along view 0's ray through the moved rotation centre before
    ``energy`` rises by the fraction ``rise`` of its value at ``params``: (behind ≤ 0, ahead ≥ 0).

    One view sees depth only through the magnification of the projection, so its energy is flat
    along the ray; the width of that flat valley is the depth uncertainty of the registered pose.
    Each side first slides the pose outward, the other parameters fixed, at ``DEPTH_STEP ·
    scales[2]`` (mm; ``scales``: the six parameters' units, the polish blur's σ over their pixel
    sensitivity) for at most ``max_steps`` steps; a lower energy met on the way widens the threshold
    to the new minimum's (the valley's floor is not at ``params``). The other parameters may follow
    a depth error, though (benchmark tree 300's pose sat 14.1 mm off along the ray at 0.45 mm RMS
    marker error, with a slide half-width of 6.1 mm; the profile's is 24.3 mm): where
    :func:`profile_energy` at the slide's end is still under the threshold, the side grows by
    doubling while it stays under, at most ``PROFILE_DOUBLINGS`` times, and ``PROFILE_BISECTIONS``
    bisections then place the end between the last depth inside and the first outside (the first
    outside is returned).
    """
    direction = view0_ray(energy=energy, params=params)
    step_mm = DEPTH_STEP * scales[2]
    floor = energy(params)[0]
    slides = []
    for sign in (-1.0, 1.0):
        reached = max_steps
        for step in range(1, max_steps + 1):
            value = energy(np.r_[params[:3] + sign * step * step_mm * direction, params[3:]])[0]
            floor = min(floor, value)
            if value > floor * (1.0 + rise):
                reached = step
                break
        slides.append(sign * reached * step_mm)

    def inside(offset: float) -> bool:
        profile = profile_energy(
            energy=energy, params=params, offset_mm=offset, scales=scales, iterations=PROFILE_ITERATIONS
        )
        return profile <= floor * (1.0 + rise)

    ends: list[float] = []
    for slide in slides:
        low: float | None = None  # the last depth found inside the profile's valley
        high = slide  # the next one tried
        for _ in range(PROFILE_DOUBLINGS + 1):
            if not inside(high):
                break
            low, high = high, 2.0 * high
        else:  # inside at 2^PROFILE_DOUBLINGS × the slide's end (high / 2): the side ends there
            ends.append(high / 2.0)
            continue
        if low is not None:
            for _ in range(PROFILE_BISECTIONS):
                middle = 0.5 * (low + high)
                low, high = (middle, high) if inside(middle) else (low, middle)
        ends.append(high)
    return ends[0], ends[1]


def register(
    *,
    vessel: VesselModel,
    views: list[View],
    initial_transform: np.ndarray,
    settings: AnnealingSettings,
    rng: np.random.Generator,
    progress: Callable[[float], None] | None = None,
) -> Registration:
    """Register ``vessel`` (MRA LPS mm) to the DSA ``views`` from ``initial_transform`` (MRA → view-0 C-arm).

    ``progress(fraction)`` is called after each level with the fraction done in [0, 1].
    Deterministic given ``rng`` (which also draws the point subset when the model has more than
    ``settings.max_points`` points).
    """
    start = time.perf_counter()
    initial = _validate(vessel, views, initial_transform)
    points, weights = vessel.points_mm, vessel.membership.astype(np.float64)
    if not np.any(weights > 0):
        weights = np.ones(len(points))
    if len(points) > settings.max_points:
        # a random subset stands for the whole model: its weights grow so the projected density is kept
        keep = np.sort(rng.choice(len(points), settings.max_points, replace=False))
        points, weights = points[keep], weights[keep] * (len(points) / settings.max_points)
    carm = points @ initial[:3, :3].T + initial[:3, 3]
    center = np.average(carm, axis=0, weights=weights)

    def energy_of(subset: list[View]) -> SmoothEnergy:
        return SmoothEnergy(
            points_mm=points,
            weights=weights,
            voxel_size_mm=vessel.voxel_size_mm,
            reference=initial,
            center=center,
            relative_poses=[view.relative_pose for view in subset],
            geometries=[view.geometry for view in subset],
        )

    # stages: (views used, their energy, parameter sensitivity, HSA blur levels) — view 0 alone over
    # ``sigmas_px``, then with several views all of them over ``joint_sigmas_px``; each stage ends
    # with the BFGS polish (AnnealingSettings)
    counts = [(1, settings.sigmas_px)] + ([(len(views), settings.joint_sigmas_px)] if len(views) > 1 else [])
    stages = [
        (
            count,
            energy_of(views[:count]),
            pixel_sensitivity(points_carm=carm, weights=weights, center=center, views=views[:count]),
            levels,
        )
        for count, levels in counts
    ]
    total = sum(len(levels) + 1 for *_, levels in stages)
    history: list[tuple[float, float]] = []
    blurred: dict[tuple[int, float], BlurredMask] = {}  # (view index, σ px): each mask blurred once

    def level_of(index: int, sigma: float) -> BlurredMask:
        if (index, sigma) not in blurred:
            blurred[index, sigma] = blurred_mask(mask=views[index].mask, sigma_px=sigma)
        return blurred[index, sigma]

    def set_level(energy: SmoothEnergy, count: int, sigma: float) -> None:
        energy.set_level([level_of(index, sigma) for index in range(count)])

    def attempt(report: Callable[[float], None] | None, x0: np.ndarray) -> tuple[np.ndarray, float]:
        params, value, done = x0, float("nan"), 0
        for number, (count, energy, sensitivity, levels) in enumerate(stages):
            if number > 0:
                sigma = levels[0] if levels else settings.refine_sigma_px
                set_level(energy, count, sigma)
                if energy(np.zeros(6))[0] < energy(params)[0]:
                    params = np.zeros(6)  # the view-0 stage left the start for a worse joint pose
                if settings.depth_scan_mm > 0:
                    # the depth left free by view 0: slide along its ray at the first joint blur
                    params, value = depth_scan(
                        energy=energy,
                        params=params,
                        step_mm=0.5 * sigma / sensitivity[2],
                        range_mm=settings.depth_scan_mm,
                        source_detector_mm=views[0].geometry.source_detector_mm,
                    )
            for sigma in levels:
                set_level(energy, count, sigma)
                result = anneal_level(energy=energy, x0=params, scales=sigma / sensitivity, settings=settings, rng=rng)
                params, value = result.x, result.energy
                history.extend(result.history)
                done += 1
                if report is not None:
                    report(done / (total + 1))
            if settings.refine_iterations > 0:
                set_level(energy, count, settings.refine_sigma_px)
                params, value = polish(
                    energy, params, settings.refine_sigma_px / sensitivity, settings.refine_iterations
                )
            done += 1
        return params, value

    # the judge of every candidate pose: all views at the polish blur
    judge = energy_of(views)
    set_level(judge, len(views), settings.refine_sigma_px)
    params, value = np.zeros(6), judge(np.zeros(6))[0]
    attempts, best_attempt = 0, float("inf")
    while attempts <= settings.restarts:
        if attempts == 0 or attempts % 2 == 1:  # the first attempt and restarts 1, 3: from the start
            x0 = np.zeros(6)
        else:  # restart 2: from the best pose so far, kicked
            kick = np.r_[
                0.0, 0.0, rng.uniform(-1.0, 1.0) * RESTART_KICK[0], rng.uniform(-1.0, 1.0, 3) * RESTART_KICK[1]
            ]
            x0 = params + kick
        again = attempt(progress if attempts == 0 else None, x0)[0]
        attempts += 1
        again_value = judge(again)[0]
        agrees = abs(again_value - best_attempt) <= settings.restart_agreement * min(again_value, best_attempt)
        best_attempt = min(best_attempt, again_value)
        if again_value < value:  # never a pose worse than the start or an earlier attempt
            params, value = again, again_value
        if value <= settings.restart_energy or agrees:
            break
    depth = depth_interval(
        energy=judge,
        params=params,
        scales=settings.refine_sigma_px / stages[-1][2],
        rise=settings.depth_rise,
        max_steps=DEPTH_MAX_STEPS,
    )
    transform = rigid_matrix(params=params, center=center) @ initial
    joint_transforms = [np.asarray(view.relative_pose, dtype=np.float64) @ transform for view in views]
    view_transforms, corrections = list(joint_transforms), []
    if len(views) > 1 and settings.view_sigmas_px:
        for index, view in enumerate(views):
            refined, correction = refine_view(
                points_mm=points,
                weights=weights,
                voxel_size_mm=vessel.voxel_size_mm,
                transform=joint_transforms[index],
                geometry=view.geometry,
                level=lambda sigma, index=index: level_of(index, sigma),
                sensitivity=lambda carm_k, centre_k, view=view: pixel_sensitivity(
                    points_carm=carm_k, weights=weights, center=centre_k, views=[replace(view, relative_pose=np.eye(4))]
                ),
                settings=settings,
                rng=rng,
                polish=polish,
                interval=lambda energy, params, scales: depth_interval(
                    energy=energy,
                    params=params,
                    scales=scales,
                    rise=settings.depth_rise,
                    max_steps=DEPTH_MAX_STEPS,
                ),
            )
            view_transforms[index] = refined
            corrections.append(correction.to_dict())
        transform = view_transforms[0]
    energies = [
        binary_energy(vessel=vessel, mask=view.mask, geometry=view.geometry, transform=matrix)
        for view, matrix in zip(views, view_transforms, strict=True)
    ]
    if progress is not None:
        progress(1.0)
    return Registration(
        transform=transform,
        view_transforms=view_transforms,
        energies=energies,
        smooth_energy=float(value),
        params=params,
        center=center,
        history=history,
        n_evaluations=sum(energy.n_evaluations for _, energy, _, _ in stages) + judge.n_evaluations,
        seconds=time.perf_counter() - start,
        settings=asdict(settings),
        n_points=len(points),
        attempts=attempts,
        depth_interval_mm=depth,
        view_corrections=corrections,
        inter_view=inter_view_corrections(before=joint_transforms, after=view_transforms) if corrections else [],
    )
