"""The viewer's per-job volume cache and the ray geometry navigation recovers from a stored projection matrix."""

import threading

import numpy as np

from service.api.job_results import VolumeCache
from service.api.routes.navigation import ray_geometry
from worker.imaging.carm import make_geometry, pixel_rays, pose_from_positioner, projection_matrix


def test_cache_keeps_recent_entries_within_its_byte_budget():
    cache = VolumeCache(max_bytes=100)
    loads = []

    def get(key, size):
        return cache.get(key, lambda: loads.append(key) or f"value-{key}", lambda _: size)

    assert get("a", 40) == "value-a" and get("b", 40) == "value-b"
    assert get("a", 40) == "value-a"  # a hit: not loaded again, now the most recent
    get("c", 40)  # 120 > 100: the least recently used ("b") goes
    assert cache.keys() == ["a", "c"]
    assert loads == ["a", "b", "c"]
    assert get("huge", 1000) == "value-huge"  # larger than the budget: returned, not kept
    assert cache.keys() == ["a", "c"]


def test_cache_is_safe_under_threads():
    cache = VolumeCache(max_bytes=10)
    errors = []

    def worker(offset):
        try:
            for i in range(200):
                key = (offset + i) % 7
                assert cache.get(key, lambda key=key: key * 2, lambda _: 3) == key * 2
        except AssertionError as error:  # pragma: no cover - reported below
            errors.append(error)

    threads = [threading.Thread(target=worker, args=(n,)) for n in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == [] and len(cache.keys()) <= 3


def test_ray_geometry_gives_the_pixel_rays_of_the_true_geometry():
    geometry = make_geometry(
        source_detector_mm=1100.0, pixel_spacing_mm=(0.3, 0.35), shape=(480, 512), principal_point_px=(250.0, 245.5)
    )
    transform = pose_from_positioner(
        primary_deg=30.0, secondary_deg=-10.0, source_patient_mm=750.0, isocenter_lps=np.array([5.0, -10.0, 20.0])
    )
    recovered = ray_geometry(
        projection=projection_matrix(geometry=geometry, transform=transform), transform=transform, shape=geometry.shape
    )
    pixels = np.array([[0.0, 0.0], [511.0, 479.0], [250.0, 245.5], [17.3, 400.2]])
    assert np.allclose(
        pixel_rays(pixels=pixels, geometry=recovered), pixel_rays(pixels=pixels, geometry=geometry), atol=1e-12
    )
    assert recovered.shape == geometry.shape
