"""numba kernels: private, contiguous arrays in, arrays out; public wrappers validate and convert.

Importing this package points numba's on-disk cache at a writable folder before any kernel is
compiled (``cache=True`` fails at import on a read-only install otherwise; docs/hazards.md):
``$NUMBA_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/registrar/numba`` (``~/.cache/registrar/numba``).
One place for every process of an install (``registrar serve``, ``worker``, ``run``, ``warm-up``), and
outside the data folder, so a fresh data folder keeps the kernels ``registrar warm-up`` compiled at
install time (``make``, the Docker build). numba keys each entry by the kernel's source file (path
and modification time) and the CPU, so a changed source or another CPU compiles again, once.
"""

import os
from pathlib import Path


def default_cache_dir() -> Path:
    """Where the compiled kernels go unless ``NUMBA_CACHE_DIR`` says otherwise."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "registrar" / "numba"


if "NUMBA_CACHE_DIR" not in os.environ:
    _cache = default_cache_dir()
    _cache.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(_cache)
