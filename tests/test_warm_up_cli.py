"""``registrar warm-up``: the numba kernels compiled into the one cache folder every process of an install uses."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def _env(**values: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR" and not k.startswith("REGISTRAR_")}
    return env | values


def test_the_cache_folder_is_the_users_not_the_data_folders(tmp_path):
    """A fresh data folder keeps the kernels the install compiled: the cache lives outside it."""
    code = "import os, worker.kernels; print(os.environ['NUMBA_CACHE_DIR'])"
    env = _env(XDG_CACHE_HOME=str(tmp_path / "cache"), REGISTRAR_DATA_DIR=str(tmp_path / "data"))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(tmp_path / "cache" / "registrar" / "numba")
    given = _env(NUMBA_CACHE_DIR=str(tmp_path / "given"), REGISTRAR_DATA_DIR=str(tmp_path / "data"))
    out = subprocess.run([sys.executable, "-c", code], env=given, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(tmp_path / "given")


@pytest.mark.slow
def test_warm_up_compiles_into_the_cache_once(tmp_path):
    """The first run compiles every kernel into the cache; a second process loads them from there."""
    env = _env(XDG_CACHE_HOME=str(tmp_path))
    argv = [sys.executable, "-m", "service.cli", "warm-up"]
    first = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600, check=True)
    cache = tmp_path / "registrar" / "numba"
    assert f"cache {cache}" in first.stdout
    indexes = {p.name.split("-")[0] for p in cache.rglob("*.nbi")}
    assert {
        "projection.raycast",
        "projection.gather_gradient",
        "smoothing.soft_residual",
        "fuzzy.fuzzy_connectedness_kernel",
        "bspline.resample_bspline3",
    } <= indexes
    stamps = {p: p.stat().st_mtime_ns for p in cache.rglob("*.nbc")}
    second = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600, check=True)
    assert "numba kernels warm" in second.stdout
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*.nbc")} == stamps  # loaded, nothing compiled again
