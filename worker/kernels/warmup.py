"""Compile, or load from numba's on-disk cache, every numba kernel before the first job needs it.

numba compiles a kernel on its first call for the argument types of that call, and writes the
machine code to ``NUMBA_CACHE_DIR`` (``cache=True``); a fresh process loads it from there on its
first call. Either happens inside the first job of a worker unless the worker calls
:func:`warm_up` when it starts: the first dsa-mra job after a start on an empty cache otherwise
spends tens of seconds compiling. Every kernel is called once on tiny inputs with the argument
types (dtype, dimensions, C layout, scalar kinds) its public wrapper passes, so the
specialisations the jobs use are the ones compiled and loaded. The results are discarded.
"""

from __future__ import annotations

import time

import numpy as np

import worker.kernels  # noqa: F401  (sets NUMBA_CACHE_DIR before the kernels compile)
from worker.kernels import bspline, fuzzy, projection, smoothing


def _projection_kernels() -> None:
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.0, 1.0, 1.0]])
    weights = np.ones(3)
    rot, centre = np.eye(3), np.zeros(3)
    trans = np.array([0.0, 0.0, 100.0])
    half = np.full(3, 0.5)
    binary = np.zeros((8, 8), dtype=np.uint8)
    projection.splat_binary(points, rot, trans, half, 100.0, 100.0, 3.5, 3.5, binary)
    projection.mismatch_count(np.ascontiguousarray(binary), binary)
    density = np.zeros((8, 8))
    projection.splat_density(
        points, weights, rot, centre, trans, 100.0, 100.0, 3.5, 3.5, 1.0, half[0], half[1], density
    )
    field = np.ones((8, 8))
    drot = np.zeros((3, 3, 3))
    projection.gather_gradient(
        points, weights, rot, drot, centre, trans, 100.0, 100.0, 3.5, 3.5, 1.0, half[0], half[1], field, np.zeros(8)
    )
    index_trans = np.array([1.5, 1.5, -98.5])
    volume = np.ones((4, 4, 4), dtype=np.float32)
    read_only = volume.copy()
    read_only.setflags(write=False)  # a float32 image's pixels arrive as SimpleITK's read-only view
    for pixels in (volume, read_only):
        projection.raycast(
            pixels, np.eye(3), index_trans, 100.0, 100.0, 3.5, 3.5, 0.5, 1.0, np.zeros((8, 8)), np.zeros((8, 8))
        )


def _smoothing_kernels() -> None:
    density = np.zeros((8, 8))
    density[3:5, 3:5] = 1.0
    target = np.full((4, 4), 0.25)
    weights = np.array([0.25, 0.5, 0.25])
    scratch = [np.empty((4, 4)) for _ in range(3)]
    smoothing.soft_residual(density, 2, 3.0, target, weights, -1.0, np.empty((8, 8)), *scratch)


def _fuzzy_kernel() -> None:
    volume = np.ones((3, 3, 3))
    fuzzy.fuzzy_connectedness_kernel(volume, np.array([13], dtype=np.int64), 1.0, 1.0, 1.0, 0.0)


def _bspline_kernel() -> None:
    pad = bspline.PAD
    coefficients = np.zeros((2 + 2 * pad, 2 + 2 * pad, 2 + 2 * pad))
    steps = np.ascontiguousarray(np.eye(3))
    out = np.empty((2, 2, 2), dtype=np.float32)
    bspline.resample_bspline3(coefficients, np.zeros(3), steps, np.full(3, 2.0), 0.0, 0.0, out)


def warm_up() -> dict[str, float]:
    """Call every numba kernel once on tiny inputs (compiling into, or loading from, the cache).

    Returns the seconds spent per kernel group (``projection``, ``smoothing``, ``fuzzy``,
    ``bspline``) and their ``total``. Safe to call more than once (later calls take microseconds).
    Call it in the process that runs the jobs (a pool child), after ``NUMBA_NUM_THREADS`` is set;
    with ``parallel=True`` kernels never before forking further workers (docs/hazards.md).
    """
    seconds: dict[str, float] = {}
    begin = time.perf_counter()
    for name, group in (
        ("projection", _projection_kernels),
        ("smoothing", _smoothing_kernels),
        ("fuzzy", _fuzzy_kernel),
        ("bspline", _bspline_kernel),
    ):
        start = time.perf_counter()
        group()
        seconds[name] = time.perf_counter() - start
    seconds["total"] = time.perf_counter() - begin
    return seconds
