"""Numba's on-disk cache of the compiled kernels, healed when damaged: a cache entry that cannot
be loaded (cut short, overwritten, from another numba) is deleted, named in one warning, and the
kernel compiled again, as the C library of ``solvers.trajectory.compiled`` is rebuilt."""

from __future__ import annotations

import sys
from pathlib import Path


def cache_files(module) -> list[Path]:
    """The numba cache files (index and data) of a module's cached kernels, wherever numba keeps
    them (``__pycache__`` beside the module, or under ``NUMBA_CACHE_DIR``)."""
    stem = Path(module.__file__).stem
    folders = {Path(d._cache._cache_path) for d in _dispatchers(module) if hasattr(d._cache, "_cache_path")}
    return sorted(p for folder in folders if folder.is_dir() for p in folder.glob(f"{stem}.*")
                  if p.suffix in (".nbi", ".nbc"))


def _dispatchers(module) -> list:
    from numba.core.registry import CPUDispatcher

    return [v for v in vars(module).values() if isinstance(v, CPUDispatcher)]


def healed(module, call):
    """``call()``; when it fails while ``module`` has cache files, delete them, warn, and call
    again (a second failure is a real error and propagates)."""
    try:
        return call()
    except Exception as exc:  # unpickling a damaged file raises many kinds
        files = cache_files(module)
        if not files:
            raise
        for p in files:
            p.unlink(missing_ok=True)
        print(f"warning: numba's cache of {Path(module.__file__).name} could not be loaded "
              f"({type(exc).__name__}: {str(exc)[:120]}); deleted its {len(files)} file(s) in "
              f"{files[0].parent} and compiling again", file=sys.stderr)
        return call()
