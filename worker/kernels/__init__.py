"""numba kernels: private, contiguous arrays in, arrays out; public wrappers validate and convert.

Importing this package points numba's on-disk cache at a writable folder before any kernel is
compiled (``cache=True`` fails at import on a read-only install otherwise; docs/hazards.md):
``$NUMBA_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/registrar/numba`` (``~/.cache/registrar/numba``).
One place for every process of an install (``registrar serve``, ``worker``, ``run``, ``warm-up``), and
outside the data folder, so a fresh data folder keeps the kernels ``registrar warm-up`` compiled at
install time (``make``, the Docker build). numba keys each entry by the kernel's source file (path
and modification time) and the CPU, so a changed source or another CPU compiles again, once.

It also makes OpenMP's waiting threads (numba's parallel kernels) sleep instead of spinning
(``OMP_WAIT_POLICY=passive`` unless set): a spinning waiter takes the core its sibling thread needs
whenever the machine has other work, and the dsa-mra energy's parallel loops then wait a time slice
each. Same results (same thread count); a warm one-view job at load 6 on 2 cores took 44.8 s spinning,
6.3 s sleeping. Set here, on import, so the worker, ``registrar run`` and the in-process benchmarks all
run the kernels the same way; OpenMP reads it when its runtime starts, at the first parallel kernel.
"""

import os
from pathlib import Path


def default_cache_dir() -> Path:
    """Where the compiled kernels go unless ``NUMBA_CACHE_DIR`` says otherwise."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "registrar" / "numba"


os.environ.setdefault("OMP_WAIT_POLICY", "passive")

if "NUMBA_CACHE_DIR" not in os.environ:
    _cache = default_cache_dir()
    _cache.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(_cache)
