"""Hybrid simulated annealing: escapes a local minimum, is deterministic given the rng, never ends worse than it starts."""

import numpy as np
import pytest

from worker.pipelines.dsa_mra.annealing import AnnealingSettings, hybrid_annealing


def _double_well(x: np.ndarray) -> tuple[float, np.ndarray]:
    """Global minimum near x0 = −1, a local one near x0 = +1 (0.3 higher, behind a barrier of ~1); a bowl in x1."""
    a, b = x
    value = (a * a - 1.0) ** 2 + 0.15 * a + b * b
    return value, np.array([4.0 * a * (a * a - 1.0) + 0.15, 2.0 * b])


def _run(rng, **overrides):
    kwargs = dict(
        energy=_double_well,
        x0=np.array([1.0, 0.5]),
        scales=np.array([1.0, 1.0]),
        n_trajectories=300,
        leapfrog_steps=5,
        step_size=0.3,
        temperature_start=0.5,
        temperature_end=0.001,
        rng=rng,
    )
    kwargs.update(overrides)
    return hybrid_annealing(**kwargs)


def test_escapes_the_local_minimum():
    runs = [_run(np.random.default_rng(seed)) for seed in range(10)]
    assert sum(r.x[0] < -0.9 and abs(r.x[1]) < 0.1 for r in runs) >= 8  # measured: 9 of 10
    result = runs[0]
    assert 0 < result.acceptance <= 1
    temperatures = [t for _, t in result.history]
    assert temperatures[0] == pytest.approx(0.5) and temperatures[-1] == pytest.approx(0.001)


def test_cold_run_stays_in_the_start_basin_and_never_gets_worse():
    start = _double_well(np.array([1.0, 0.5]))[0]
    result = _run(np.random.default_rng(0), temperature_start=1e-6, temperature_end=1e-7, n_trajectories=40)
    assert result.x[0] > 0.9 and result.energy <= start


def test_deterministic_given_rng():
    one, two = _run(np.random.default_rng(5)), _run(np.random.default_rng(5))
    np.testing.assert_array_equal(one.x, two.x)
    assert one.history == two.history


def test_settings_validation():
    with pytest.raises(ValueError, match="got"):
        AnnealingSettings(temperature_start=1e-4, temperature_end=1e-3)
    with pytest.raises(ValueError, match="got"):
        AnnealingSettings(sigmas_px=())
