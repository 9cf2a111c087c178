"""numba kernels: private, contiguous arrays in, arrays out; public wrappers validate and convert.

Importing this package points numba's on-disk cache at a writable folder before any kernel is
compiled (``cache=True`` fails at import on a read-only install otherwise; docs/hazards.md):
``$NUMBA_CACHE_DIR`` if set, else ``$REGISTRAR_DATA_DIR/numba-cache``, else ``./data/numba-cache``.
"""

import os
from pathlib import Path

if "NUMBA_CACHE_DIR" not in os.environ:
    _cache = Path(os.environ.get("REGISTRAR_DATA_DIR", "data")).resolve() / "numba-cache"
    _cache.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(_cache)
