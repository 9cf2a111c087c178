"""Fuzzy connectedness (Udupa & Samarasekera) by max–min Dijkstra propagation over a 6-adjacent grid.

Private kernel: contiguous arrays in, arrays out. The public wrapper
:func:`worker.pipelines.dsa_mra.fuzzy_connectedness.fuzzy_connectedness` validates and documents
the affinity. The priority queue is a binary max-heap on (strength, linear voxel index) with lazy
deletion: a voxel is pushed again whenever its strength improves and stale entries are skipped.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _heap_push(keys, values, size, key, value):
    if size == keys.shape[0]:
        grown_keys = np.empty(2 * size, dtype=keys.dtype)
        grown_values = np.empty(2 * size, dtype=values.dtype)
        grown_keys[:size] = keys
        grown_values[:size] = values
        keys, values = grown_keys, grown_values
    i = size
    keys[i] = key
    values[i] = value
    while i > 0:
        parent = (i - 1) // 2
        if keys[parent] >= keys[i]:
            break
        keys[parent], keys[i] = keys[i], keys[parent]
        values[parent], values[i] = values[i], values[parent]
        i = parent
    return keys, values, size + 1


@njit(cache=True)
def _heap_pop(keys, values, size):
    key = keys[0]
    value = values[0]
    size -= 1
    keys[0] = keys[size]
    values[0] = values[size]
    i = 0
    while True:
        left = 2 * i + 1
        largest = i
        if left < size and keys[left] > keys[largest]:
            largest = left
        if left + 1 < size and keys[left + 1] > keys[largest]:
            largest = left + 1
        if largest == i:
            break
        keys[largest], keys[i] = keys[i], keys[largest]
        values[largest], values[i] = values[i], values[largest]
        i = largest
    return key, value, size


@njit(cache=True)
def _affinity(a, b, mean, sigma_feature, sigma_homogeneity):
    diff = (a - b) / sigma_homogeneity
    homogeneity = np.exp(-0.5 * diff * diff)
    average = 0.5 * (a + b)
    if average >= mean:
        return homogeneity
    dev = (average - mean) / sigma_feature
    return homogeneity * np.exp(-0.5 * dev * dev)


@njit(cache=True)
def fuzzy_connectedness_kernel(volume, seeds, mean, sigma_feature, sigma_homogeneity, min_strength):
    """Connectedness map (float32, volume shape) from linear ``seeds`` (strength 1).

    Strengths below ``min_strength`` are not propagated (left 0); ``min_strength = 0`` gives the
    exact map.
    """
    nz, ny, nx = volume.shape
    flat = volume.ravel()
    strength = np.zeros(nz * ny * nx, dtype=np.float64)
    keys = np.empty(max(1024, 4 * seeds.shape[0]), dtype=np.float64)
    values = np.empty(keys.shape[0], dtype=np.int64)
    size = 0
    for s in seeds:
        if strength[s] < 1.0:
            strength[s] = 1.0
            keys, values, size = _heap_push(keys, values, size, 1.0, s)
    offsets = np.array([-nx * ny, nx * ny, -nx, nx, -1, 1], dtype=np.int64)
    while size > 0:
        key, c, size = _heap_pop(keys, values, size)
        if key < strength[c]:
            continue
        z = c // (nx * ny)
        y = (c // nx) % ny
        x = c % nx
        for k in range(6):
            if (k == 0 and z == 0) or (k == 1 and z == nz - 1):
                continue
            if (k == 2 and y == 0) or (k == 3 and y == ny - 1):
                continue
            if (k == 4 and x == 0) or (k == 5 and x == nx - 1):
                continue
            d = c + offsets[k]
            mu = _affinity(flat[c], flat[d], mean, sigma_feature, sigma_homogeneity)
            candidate = min(key, mu)
            if candidate > strength[d] and candidate >= min_strength and candidate > 0.0:
                strength[d] = candidate
                keys, values, size = _heap_push(keys, values, size, candidate, d)
    return strength.reshape((nz, ny, nx)).astype(np.float32)
