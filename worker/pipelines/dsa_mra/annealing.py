"""Hybrid Simulated Annealing (Salazar & Toral 1997): hybrid Monte Carlo moves under a cooling schedule.

At temperature T the target density is ``exp(−E(y)/T)`` over the (scaled) parameters y. Each
trajectory draws momenta ``p ~ N(0, T·I)`` (so ``H = E + |p|²/2`` has density ``exp(−H/T)``),
integrates Hamilton's equations with ``leapfrog_steps`` leapfrog steps of size ``step_size``
along ``−∇E``, and accepts the end point with the Metropolis probability ``min(1, exp(−ΔH/T))``.
At high T the momenta carry the walk across barriers; as T falls the trajectories become
gradient descent with momentum, which is the point of the method: Monte-Carlo robustness at a
cost close to a gradient method. The temperature falls geometrically from ``temperature_start`` to
``temperature_end``. Every evaluated point is a candidate for the best state returned, so the
result is never worse than the start. Deterministic given the ``rng``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

EnergyFunction = Callable[[np.ndarray], tuple[float, np.ndarray]]


@dataclass(frozen=True)
class AnnealingSettings:
    """Settings of the coarse-to-fine HSA registration (see :mod:`worker.pipelines.dsa_mra.registration`).

    ``sigmas_px``: blur of the DSA mask per level (detector pixels), coarse to fine.
    ``trajectories_per_level``: HSA trajectories at each level; ``leapfrog_steps`` and
    ``step_size`` (scaled units: one unit moves the projection by about σ pixels) shape each
    trajectory; ``temperature_start``/``temperature_end``: the cooling schedule of each level, in
    units of the energy (which lies in [0, 1]). ``max_points``: vessel points used (a random
    subset when the model has more). ``refine_sigma_px``: blur of the final local refinement
    (BFGS on the smooth energy, at most ``refine_iterations`` iterations; 0 turns it off).
    ``joint_sigmas_px``: with several views, view 0 is first registered alone over ``sigmas_px``
    (a large depth error is found there first; in a second, lateral view it is a shift far beyond
    the blur's reach), then all views together over these levels, then the polish.
    ``depth_scan_mm``: with several views, before the joint levels the pose slides along view 0's
    ray through the object by up to ± this distance (mm) and the lowest joint energy at the first
    joint blur is kept (``registration.depth_scan``); 0 turns it off. One view leaves depth nearly
    free, and 150 mm covers Table 1's ±100 mm level with the view-0 stage's drift on top.
    ``restart_energy``/``restarts``/``restart_agreement``: an attempt that ends above
    ``restart_energy`` may sit in a local minimum; the whole schedule then runs again (continuing
    the rng), alternately from the start and from the best pose so far kicked by up to a Table 1
    level-1 amount, at most ``restarts`` times, and stops once an attempt ends within the fraction
    ``restart_agreement`` of the lowest energy of the earlier attempts (two searches that agree
    have found the same basin); the lowest energy wins. On the clean phantoms good fits end below
    the default threshold and run once; on the realistic ones a good fit ends at 0.016 (tree 109)
    to 0.064 (tree 105), so it often costs two attempts (a trapped attempt of tree 109 ended at
    0.37, 8.9 mm off).
    ``view_sigmas_px``: with several views, the HSA levels of the per-view refinement after the
    joint stage (``view_refinement``; empty turns it off); ``view_prior``: the expected size of a
    per-view correction (tx, ty, tz mm, θ, φ, ψ deg, view-k C-arm frame) its regulariser is
    scaled by: wide in-plane and in angle (a level-1 error of each view), tight in depth (5 mm): one
    view hardly sees its own depth, so a loose depth prior let each view slide 4–6 mm along its ray
    while its projection still fitted (the two-view service test ended 3.6 mm off with 30 mm).
    ``depth_rise``: the relative rise of the final smooth energy that bounds the reported depth
    uncertainty along view 0's ray (``registration.depth_interval``).
    The temperatures span the energy differences between nearby poses (~10⁻²…10⁻⁴). How the
    defaults were chosen: benchmarks/README.md, "dsa-mra method settings".
    """

    sigmas_px: tuple[float, ...] = (24.0, 12.0, 6.0, 3.0)
    trajectories_per_level: int = 12
    leapfrog_steps: int = 5
    step_size: float = 0.4
    temperature_start: float = 0.005
    temperature_end: float = 1e-5
    max_points: int = 3000
    refine_sigma_px: float = 1.5
    refine_iterations: int = 60
    joint_sigmas_px: tuple[float, ...] = (12.0, 6.0, 3.0)
    restart_energy: float = 0.02
    restarts: int = 3
    restart_agreement: float = 0.05
    depth_scan_mm: float = 150.0
    view_sigmas_px: tuple[float, ...] = (6.0, 3.0)
    view_prior: tuple[float, ...] = (20.0, 20.0, 5.0, 8.0, 8.0, 8.0)
    depth_rise: float = 0.25

    def __post_init__(self) -> None:
        sigmas = tuple(float(s) for s in self.sigmas_px)
        if not sigmas or min(sigmas) <= 0:
            msg = f"sigmas_px must be a non-empty list of positive numbers, got {self.sigmas_px}"
            raise ValueError(msg)
        object.__setattr__(self, "sigmas_px", sigmas)
        if not self.refine_sigma_px > 0 or int(self.refine_iterations) < 0:
            msg = (
                "refine_sigma_px must be positive and refine_iterations >= 0, "
                f"got {self.refine_sigma_px} and {self.refine_iterations}"
            )
            raise ValueError(msg)
        if not self.depth_scan_mm >= 0:
            msg = f"depth_scan_mm must be >= 0, got {self.depth_scan_mm}"
            raise ValueError(msg)
        if not self.restart_energy > 0 or int(self.restarts) < 0:
            msg = f"restart_energy must be positive and restarts >= 0, got {self.restart_energy} and {self.restarts}"
            raise ValueError(msg)
        if not self.restart_agreement > 0:
            msg = f"restart_agreement must be positive, got {self.restart_agreement}"
            raise ValueError(msg)
        joint = tuple(float(s) for s in self.joint_sigmas_px)
        if min(joint, default=1.0) <= 0:
            msg = f"joint_sigmas_px must be positive numbers, got {self.joint_sigmas_px}"
            raise ValueError(msg)
        object.__setattr__(self, "joint_sigmas_px", joint)
        per_view = tuple(float(s) for s in self.view_sigmas_px)
        if min(per_view, default=1.0) <= 0:
            msg = f"view_sigmas_px must be positive numbers, got {self.view_sigmas_px}"
            raise ValueError(msg)
        object.__setattr__(self, "view_sigmas_px", per_view)
        prior = tuple(float(s) for s in self.view_prior)
        if len(prior) != 6 or min(prior) <= 0:
            msg = f"view_prior must be 6 positive numbers (tx, ty, tz mm, θ, φ, ψ deg), got {self.view_prior}"
            raise ValueError(msg)
        object.__setattr__(self, "view_prior", prior)
        if not self.depth_rise > 0:
            msg = f"depth_rise must be positive, got {self.depth_rise}"
            raise ValueError(msg)
        for name in ("trajectories_per_level", "leapfrog_steps", "max_points"):
            if int(getattr(self, name)) < 1:
                msg = f"{name} must be a positive integer, got {getattr(self, name)}"
                raise ValueError(msg)
        if not self.step_size > 0:
            msg = f"step_size must be positive, got {self.step_size}"
            raise ValueError(msg)
        if not 0 < self.temperature_end <= self.temperature_start:
            msg = (
                "temperatures must satisfy 0 < temperature_end <= temperature_start, "
                f"got {self.temperature_start} and {self.temperature_end}"
            )
            raise ValueError(msg)


@dataclass
class AnnealingResult:
    """Best point found (``x``, original units), its energy, the acceptance rate and the history
    as (energy of the chain, temperature) per trajectory."""

    x: np.ndarray
    energy: float
    acceptance: float
    history: list[tuple[float, float]] = field(default_factory=list)


def hybrid_annealing(
    *,
    energy: EnergyFunction,
    x0: np.ndarray,
    scales: np.ndarray,
    n_trajectories: int,
    leapfrog_steps: int,
    step_size: float,
    temperature_start: float,
    temperature_end: float,
    rng: np.random.Generator,
) -> AnnealingResult:
    """Run HSA from ``x0``; ``scales`` (same length) are the units of one step per coordinate.

    ``energy(x) -> (E, ∇E)`` in original units; the walk happens in ``y = x / scales``.
    """
    scales = np.asarray(scales, dtype=np.float64)

    def scaled(y: np.ndarray) -> tuple[float, np.ndarray]:
        value, gradient = energy(y * scales)
        return value, gradient * scales

    y = np.asarray(x0, dtype=np.float64) / scales
    e, g = scaled(y)
    best_y, best_e = y.copy(), e
    cooling = (temperature_end / temperature_start) ** (1.0 / max(n_trajectories - 1, 1))
    temperature = temperature_start
    accepted = 0
    history: list[tuple[float, float]] = []
    for _ in range(n_trajectories):
        p = rng.normal(0.0, np.sqrt(temperature), y.shape)
        h0 = e + 0.5 * p @ p
        y_new, g_new = y.copy(), g
        p_new = p - 0.5 * step_size * g_new
        for step in range(leapfrog_steps):
            y_new = y_new + step_size * p_new
            e_new, g_new = scaled(y_new)
            if e_new < best_e:
                best_y, best_e = y_new.copy(), e_new
            p_new = p_new - (step_size if step < leapfrog_steps - 1 else 0.5 * step_size) * g_new
        h1 = e_new + 0.5 * p_new @ p_new
        if np.log(rng.uniform()) < -(h1 - h0) / temperature:
            y, e, g = y_new, e_new, g_new
            accepted += 1
        history.append((float(e), float(temperature)))
        temperature *= cooling
    return AnnealingResult(
        x=best_y * scales, energy=float(best_e), acceptance=accepted / n_trajectories, history=history
    )


def anneal_level(
    *, energy: EnergyFunction, x0: np.ndarray, scales: np.ndarray, settings: AnnealingSettings, rng: np.random.Generator
) -> AnnealingResult:
    """One coarse-to-fine level: :func:`hybrid_annealing` with the trajectory and cooling settings of ``settings``."""
    return hybrid_annealing(
        energy=energy,
        x0=x0,
        scales=scales,
        n_trajectories=settings.trajectories_per_level,
        leapfrog_steps=settings.leapfrog_steps,
        step_size=settings.step_size,
        temperature_start=settings.temperature_start,
        temperature_end=settings.temperature_end,
        rng=rng,
    )
