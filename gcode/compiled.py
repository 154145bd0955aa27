"""What every numba-compiled module needs first: a cache directory it can write.

Shared by the pipeline's kernels (:mod:`gcode.kernels`) and the printer link's
steady state (:mod:`daemon.link.steady`); it imports nothing of ours, so the link
may use it (tests/test_layout.py)."""

from __future__ import annotations

import os
import tempfile


def ensure_cache_dir(source_file: str) -> None:
    """numba caches next to the sources, else in ~/.cache; where neither is
    writable (a read-only install, no home), give it a temporary directory
    instead of failing to compile. ``source_file``: the compiled module's
    ``__file__``. Call before numba is imported."""
    if "NUMBA_CACHE_DIR" in os.environ or os.access(os.path.dirname(source_file), os.W_OK):
        return
    home = os.path.expanduser("~")
    cache = os.path.join(home, ".cache")
    if os.access(cache if os.path.isdir(cache) else home, os.W_OK):
        return
    os.environ["NUMBA_CACHE_DIR"] = os.path.join(tempfile.gettempdir(),
                                                 f"slicerd-numba-{os.getuid()}")
