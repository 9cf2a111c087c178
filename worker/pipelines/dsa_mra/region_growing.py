"""Seeded 2D region growing of a bright vessel (MRA MIP, or DSA after polarity normalisation).

The seed paper selects "approximately the same piece of vessel" on the MIP and on the DSA by
region growing (§2.3) without saying which criterion. Chosen here, with every number a setting:

1. *Background-aware contrast*: the image is smoothed (Gaussian, ``smoothing_px``) and its slowly
   varying background — the grey-level opening with a square of ``background_window_mm`` at the
   object, i.e. the level a structure narrower than the window sits on — is subtracted; the
   result is re-centred on its median (the opening follows the noise minima, so it sits a little
   below the true background): background ≈ 0, vessels positive. The pixel size at the object,
   ``pixel_mm``, is the voxel spacing for a MIP and the detector pixel divided by the
   magnification for a DSA. The default 15 mm is 2.5 × the widest phantom vessel (6 mm) and still
   fits inside the head, so neither the vessels nor the air outside the head leak into the
   background estimate. The noise scale ``sigma`` is the robust (MAD) spread of the contrast.
2. *Seed snapping*: a seed moves to the highest-contrast pixel within ``seed_search_px`` (a click
   on the vessel edge still starts on its axis).
3. *Criterion relative to the seed*: a pixel joins when its contrast is at least
   ``max(contrast_fraction · c_seed, noise_floor · sigma)`` and it is 8-connected to the seed.
   A lower fraction takes in the thinner branches that the DSA and the MIP both show, until the
   MIP selection reaches bright non-vessel tissue; the default 0.35 keeps a margin from that cliff. With
   this fixed per-seed threshold the grown region is exactly the 8-connected component of the
   thresholded contrast that holds the seed, so it does not depend on visiting order. A list of
   seeds (a vessel tree) grows each seed with its own threshold and unites the regions.
   *Local contrast* (projections only, ``projection=True``: a DSA): a line integral's contrast
   grows with the chord through the vessel, so a trunk running nearly along the ray can be 4–7 ×
   the rest of its tree (2876 against a median of 406 over the true shadow of realistic tree 102), and a fraction of
   the seed's contrast set there loses most of the tree's shadow. The fraction is then taken of
   the largest contrast in a square window of side ``dsa_local_window_mm`` (at the object)
   centred on each pixel, never of more than the seed's: a window about the widest vessel's
   diameter holds the centre of a pixel's own vessel, so a vessel is cut at a fraction of its own
   contrast, not of the trunk's. Only beside the trunk (within half a window) is a faint branch
   still cut at the trunk's: pieces of at least ``dsa_link_area_mm2`` (at the object) that the
   threshold separates by gaps of at most ``dsa_link_gap_mm`` are linked to the seed's piece;
   smaller pieces (noise) are not.
   *Edge extension* (projections only: ``dsa_edge_margin_mm``): a threshold relative to the vessel
   centre cuts the wall of a line-integral image — a DSA vessel's chord length falls to half its
   maximum at 0.87 of the radius — so the region then takes every pixel within ``dsa_edge_margin_mm``
   (at the object) of it whose contrast is above the noise floor ``noise_floor · sigma``: the mask
   reaches the vessel's visible edge, whose width the projected MRA vessel must match (a width
   bias turns into a depth error of the pose). A MIP's vessel profile is flat-topped and its
   half-contrast cut already sits at the wall, so the MIP is grown without extension: extending it
   would put background columns under the selection and let bright tissue into the extraction.
   The default is 1.0 mm.
4. *Selection refinement* (:func:`refine_to_projection`, after a first registration): the MIP and
   the DSA show vessels with different contrast — a TOF MIP hardly depends on the vessel
   diameter, a DSA's line integral does — so the two half-contrast selections are not quite "the
   same piece of vessel" (the paper selects it interactively). Once the reconstructed vessel
   has been registered, the DSA selection is re-grown with a low threshold (``refine_fraction`` of
   the seed contrast, at least the noise floor) inside ``refine_margin_mm`` of the projected
   vessel, keeping the components that touch the projection, and the pose is refined against it.
5. *Stops*: a seed whose contrast is below ``seed_min_snr · sigma`` is not on a vessel, and a region
   covering more than ``max_fraction`` of the image has exploded into the background; both raise
   ``PipelineError("seed-outside-vessel")`` naming the seed and the parameter.

How the defaults were chosen: benchmarks/README.md, "dsa-mra method settings". Pixel coordinates here
are ``(row, col)``; callers convert DSA ``[u, v]`` (u = column).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from worker.pipelines.errors import PipelineError

_EIGHT = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True)
class GrowthSettings:
    """Region-growing settings: ``*_px`` in pixels, ``*_mm`` in mm at the object, fractions of the
    seed contrast, multiples of the noise scale ``sigma``; see the module docstring."""

    smoothing_px: float = 1.0
    background_window_mm: float = 15.0
    contrast_fraction: float = 0.35
    noise_floor: float = 3.0
    seed_min_snr: float = 6.0
    seed_search_px: int = 3
    dsa_edge_margin_mm: float = 1.0
    dsa_local_window_mm: float = 6.0
    dsa_link_area_mm2: float = 2.0
    dsa_link_gap_mm: float = 3.0
    refine_selection: bool = True
    refine_fraction: float = 0.1
    refine_margin_mm: float = 2.0
    max_fraction: float = 0.25
    auto_smoothing_mm: float = 1.5

    def to_dict(self) -> dict[str, float]:
        """JSON form for the job report."""
        return asdict(self)


@dataclass(frozen=True)
class Contrast:
    """Background-subtracted, vessel-positive image, its robust noise scale (image units) and the
    size of one pixel at the object (mm)."""

    image: np.ndarray
    sigma: float
    pixel_mm: float


@dataclass(frozen=True)
class Region:
    """A grown region: ``mask`` (bool, image shape), the snapped seeds (row, col), their contrast
    ``levels`` and the ``thresholds`` used."""

    mask: np.ndarray
    seeds: np.ndarray
    levels: np.ndarray
    thresholds: np.ndarray


def vessel_positive(*, image: np.ndarray, polarity: str) -> np.ndarray:
    """Float copy of ``image`` with vessels brighter than the background.

    ``polarity`` is ``"dark"`` (a standard subtracted angiogram: contrast-filled vessels darker than
    the background; the image is negated) or ``"bright"`` (returned as is).
    """
    if polarity not in ("dark", "bright"):
        msg = f"polarity must be 'dark' or 'bright', got {polarity!r}"
        raise ValueError(msg)
    values = np.asarray(image, dtype=np.float64)
    return -values if polarity == "dark" else values.copy()


def contrast_image(*, image: np.ndarray, pixel_mm: float, settings: GrowthSettings) -> Contrast:
    """Background-subtracted contrast (vessels bright, background about 0) of a vessel-positive 2D image.

    ``pixel_mm`` is the size of one pixel at the object (mm), which sizes the background window.
    """
    if image.ndim != 2:
        msg = f"image must be 2D, got shape {image.shape}"
        raise ValueError(msg)
    if not pixel_mm > 0:
        msg = f"pixel_mm must be positive, got {pixel_mm}"
        raise ValueError(msg)
    window = max(3, int(round(settings.background_window_mm / pixel_mm)) | 1)  # odd, in pixels
    smooth = ndimage.gaussian_filter(np.asarray(image, dtype=np.float64), settings.smoothing_px)
    background = ndimage.grey_opening(smooth, size=(window, window))
    contrast = smooth - background
    contrast -= np.median(contrast)  # the opening sits below the noise: re-centre the background on 0
    spread = np.median(np.abs(contrast))
    sigma = float(1.4826 * spread) if spread > 0 else float(np.std(contrast))
    return Contrast(image=contrast, sigma=max(sigma, np.finfo(np.float64).tiny), pixel_mm=float(pixel_mm))


def _snap(contrast: np.ndarray, seed: np.ndarray, radius: int) -> tuple[int, int]:
    r0, c0 = (int(round(x)) for x in seed)
    rows = slice(max(r0 - radius, 0), min(r0 + radius + 1, contrast.shape[0]))
    cols = slice(max(c0 - radius, 0), min(c0 + radius + 1, contrast.shape[1]))
    window = contrast[rows, cols]
    r, c = np.unravel_index(int(np.argmax(window)), window.shape)
    return rows.start + int(r), cols.start + int(c)


def _local_peak(contrast: Contrast, settings: GrowthSettings) -> np.ndarray | None:
    """The largest contrast in the square window of side ``dsa_local_window_mm`` (at the object)
    centred on each pixel, or None when the window is off (0)."""
    half = int(round(0.5 * settings.dsa_local_window_mm / contrast.pixel_mm))
    return ndimage.maximum_filter(contrast.image, size=2 * half + 1) if half > 0 else None


def _linked(candidate: np.ndarray, seed: tuple[int, int], min_pixels: float, gap_px: float) -> np.ndarray:
    """The 8-connected piece of ``candidate`` (bool) holding ``seed`` (row, col) and every piece of at
    least ``min_pixels`` pixels joined to it by a chain of such pieces with gaps of at most ``gap_px``."""
    pieces, _ = ndimage.label(candidate, structure=_EIGHT)
    own = pieces[seed]
    large = np.bincount(pieces.ravel()) >= min_pixels
    large[0], large[own] = False, True
    kept = large[pieces]
    # two pieces less than gap_px apart touch once each has grown by half the gap
    grown, _ = ndimage.label(ndimage.distance_transform_edt(~kept) <= gap_px / 2.0, structure=_EIGHT)
    return kept & (grown == grown[seed])


def grow_region(
    *,
    contrast: Contrast,
    seeds_rc: np.ndarray,
    settings: GrowthSettings,
    field: str,
    projection: bool = False,
    seed_labels: list[str] | None = None,
) -> Region:
    """Grow the vessel region from ``seeds_rc`` ((n, 2) pixels, row/col) in ``contrast``.

    ``field`` names the parameter the seeds came from (e.g. ``"params.dsa_seed[0]"``) for the
    ``seed-outside-vessel`` error; ``projection`` is True for a DSA (a line-integral image: local
    contrast, linking and edge extension from the ``dsa_*`` settings, see the module docstring) and
    False for a MIP; ``seed_labels`` are the seeds as the user gave them (for the error detail,
    default the pixel coordinates).
    """
    seeds = np.atleast_2d(np.asarray(seeds_rc, dtype=np.float64))
    labels = seed_labels or [f"pixel (row, col) {tuple(s)}" for s in seeds.tolist()]
    shape = contrast.image.shape
    floor = settings.noise_floor * contrast.sigma
    peak = _local_peak(contrast, settings) if projection else None
    link = projection and settings.dsa_link_gap_mm > 0
    mask = np.zeros(shape, dtype=bool)
    snapped, levels, thresholds = [], [], []
    for seed, label in zip(seeds, labels, strict=True):
        if not (0 <= round(seed[0]) < shape[0] and 0 <= round(seed[1]) < shape[1]):
            detail = f"seed {label} lies outside the image ({shape[0]} rows × {shape[1]} columns)"
            raise PipelineError("seed-outside-vessel", detail, field=field)
        r, c = _snap(contrast.image, seed, settings.seed_search_px)
        level = float(contrast.image[r, c])
        if level < settings.seed_min_snr * contrast.sigma:
            detail = (
                f"seed {label} is not on a vessel: its contrast {level:.4g} is below "
                f"{settings.seed_min_snr} × the noise level {contrast.sigma:.4g}"
            )
            raise PipelineError("seed-outside-vessel", detail, field=field)
        threshold = max(settings.contrast_fraction * level, floor)
        if peak is None:
            candidate = contrast.image >= threshold
        else:
            candidate = contrast.image >= np.maximum(settings.contrast_fraction * np.minimum(peak, level), floor)
        if link:
            region = _linked(
                candidate,
                (r, c),
                min_pixels=settings.dsa_link_area_mm2 / contrast.pixel_mm**2,
                gap_px=settings.dsa_link_gap_mm / contrast.pixel_mm,
            )
        else:
            components, _ = ndimage.label(candidate, structure=_EIGHT)
            region = components == components[r, c]
        margin = int(round(settings.dsa_edge_margin_mm / contrast.pixel_mm)) if projection else 0
        if margin > 0:
            near = ndimage.binary_dilation(region, structure=_EIGHT, iterations=margin)
            region |= near & (contrast.image >= floor)
        if region.mean() > settings.max_fraction:
            detail = (
                f"region grown from seed {label} covers {100 * region.mean():.1f}% of the image "
                f"(limit {100 * settings.max_fraction:.0f}%): the seed is not on a distinct vessel"
            )
            raise PipelineError("seed-outside-vessel", detail, field=field)
        mask |= region
        snapped.append((r, c))
        levels.append(level)
        thresholds.append(threshold)
    return Region(
        mask=mask,
        seeds=np.asarray(snapped, dtype=np.int64),
        levels=np.asarray(levels),
        thresholds=np.asarray(thresholds),
    )


def refine_to_projection(
    *, contrast: Contrast, projection: np.ndarray, seed_level: float, settings: GrowthSettings
) -> np.ndarray:
    """The DSA selection re-grown to match the registered projection of the MRA vessel (bool, image shape).

    Pixels with contrast at least ``max(refine_fraction · reference, noise_floor · sigma)`` within
    ``refine_margin_mm`` (at the object) of ``projection`` (bool), in 8-connected components that
    touch the projection. ``seed_level`` is the contrast at the (snapped) seed; the reference is the
    largest contrast in the ``dsa_local_window_mm`` window of each pixel, at most ``seed_level``
    (``seed_level`` itself with the window off), as in :func:`grow_region` on a DSA: with the
    seed's level alone, a seed on a trunk running along the ray (realistic tree 105) cut the tree's
    faint branches out of the re-grown selection, and the refined pose moved 21 mm along the ray.
    """
    inside = np.asarray(projection, dtype=bool)
    if inside.shape != contrast.image.shape:
        msg = f"projection must have the image shape {contrast.image.shape}, got {inside.shape}"
        raise ValueError(msg)
    margin = max(1, int(round(settings.refine_margin_mm / contrast.pixel_mm)))
    near = ndimage.binary_dilation(inside, structure=_EIGHT, iterations=margin)
    peak = _local_peak(contrast, settings)
    reference = seed_level if peak is None else np.minimum(peak, seed_level)
    threshold = np.maximum(settings.refine_fraction * reference, settings.noise_floor * contrast.sigma)
    components, _ = ndimage.label(near & (contrast.image >= threshold), structure=_EIGHT)
    touched = np.unique(components[inside & (components > 0)])
    return np.isin(components, touched)


def automatic_seed(*, image: np.ndarray, pixel_mm: np.ndarray | float, settings: GrowthSettings) -> tuple[int, ...]:
    """The seed the service chooses without one: the brightest point of the largest bright vessel.

    ``image`` is vessel-positive, 2D (a DSA contrast image) or 3D (the MRA volume, where vessels are
    the brightest tissue); ``pixel_mm`` the pixel size at the object (mm, one per axis or one for
    all). The image is smoothed with a Gaussian of ``auto_smoothing_mm`` at the object, which a
    large vessel survives better than a thin one or than the noise; the seed is the maximum of the
    smoothed image (array index). Bright non-vessel structures wider than a vessel (fat) can win:
    the report says when the seed was chosen automatically, and explicit seeds are preferred.
    """
    sigma = settings.auto_smoothing_mm / np.broadcast_to(np.asarray(pixel_mm, dtype=np.float64), (image.ndim,))
    smooth = ndimage.gaussian_filter(np.asarray(image, dtype=np.float64), sigma)
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(smooth)), smooth.shape))
