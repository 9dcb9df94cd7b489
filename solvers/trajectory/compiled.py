"""CasADi functions compiled to machine code once and cached on disk.

The collocation's per-point functions (the dynamics residual, its Jacobian and the Hessian of
its Lagrangian) run tens of thousands of times per solve; CasADi's virtual machine evaluates
them about ten times slower than the same expressions compiled by a C compiler.  This module
generates C for a list of functions, compiles it into a shared library whose file name is a
hash of everything that determines them (model data, settings, the source of the code that
builds them, the CasADi version and compiler flags, so a change never reuses a stale
library), and loads the functions back as ``casadi.external``.  On a cache hit the
symbolic functions are not even built.

The cache lives in ``$REDUNDANCY_BENCH_CACHE`` or ``~/.cache/redundancy_bench``.  Without a
C compiler, or when compiling fails, :func:`compile_functions` returns ``None`` with the
reason, and callers fall back to the virtual machine: slower, same numbers.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from problems.cache import cache_dir

FLAGS = ("-O1", "-fPIC", "-shared")


def compiler() -> str | None:
    for name in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


@dataclass
class CompiledSet:
    functions: dict[str, ca.Function]
    library: Path
    compile_s: float  # 0.0 when the library came from the cache
    from_cache: bool


def compile_functions(build: Callable[[], list[ca.Function]], names: list[str], key: bytes, stem: str
                      ) -> tuple[CompiledSet | None, str]:
    """Load the functions ``names`` from the cached library for ``key``, or build them with
    ``build()`` (only then), generate C, compile and cache it.  ``build()`` may return more
    functions than ``names``: derivatives such as ``adj1_<name>``, which CasADi finds in the
    library by name when it differentiates an external function.

    ``key`` must determine the functions completely (the caller hashes the model data, the
    settings and the source of the code that builds them); the CasADi version and compiler
    flags are added here.  Returns ``(CompiledSet, "")`` or ``(None, reason)``; never raises
    for a missing or failing compiler, so a run without one still finishes on the VM.
    """
    if len(set(names)) != len(names):
        raise ValueError(f"function names must be distinct, got {names}")
    digest = hashlib.sha256(key + ca.__version__.encode() + " ".join(FLAGS).encode()).hexdigest()[:24]
    directory = cache_dir()
    library = directory / f"{stem}_{digest}.so"
    t0 = time.perf_counter()
    from_cache = library.exists() and _intact(library)
    if not from_cache:
        cc = compiler()
        if cc is None:
            return None, "no C compiler found (set CC, or install gcc)"
        functions = build()
        missing = set(names) - {fn.name() for fn in functions}
        if missing:
            raise ValueError(f"build() did not return {sorted(missing)}")
        print(f"compiling {library.name} with {Path(cc).name} (once per machine and model, "
              f"about 45 s; cached in {directory})", file=sys.stderr, flush=True)
        try:
            directory.mkdir(parents=True, exist_ok=True)
            reason = _compile_into(cc, functions, stem, library)
        except OSError as exc:
            return None, f"cannot write the cache directory {directory} ({exc.strerror or exc})"
        if reason:
            return None, reason
    try:
        loaded = {name: ca.external(name, str(library)) for name in names}
    except RuntimeError as exc:
        return None, f"cannot load {library}: {exc}"
    return CompiledSet(loaded, library, 0.0 if from_cache else time.perf_counter() - t0, from_cache), ""


def _checksum_path(library: Path) -> Path:
    return library.with_name(library.name + ".sha256")


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _intact(library: Path) -> bool:
    """Whether a cached library is whole: its recorded checksum matches.  A truncated, empty
    or garbage file (or one without a checksum) is removed, with a warning naming it, and
    rebuilt: loading a cut shared library can kill the process with a bus error."""
    record = _checksum_path(library)
    try:
        ok = record.exists() and record.read_text().strip() == _file_digest(library)
    except OSError:
        ok = False
    if not ok:
        print(f"warning: cached library {library} is damaged or unverified; rebuilding it",
              file=sys.stderr, flush=True)
        for path in (library, record):
            try:
                path.unlink(missing_ok=True)
            except OSError:
                pass
    return ok


def _compile_into(cc: str, functions: list, stem: str, library: Path) -> str:
    """Generate C, compile, then put the checksum and the library in place (each by an
    atomic rename, the checksum first, so a reader never sees a library without it).
    Returns "" or the compiler's complaint."""
    directory = library.parent
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        source = Path(tmp) / f"{stem}.c"
        gen = ca.CodeGenerator(source.name, {"with_header": False})
        for fn in functions:
            gen.add(fn)
        gen.generate(tmp + os.sep)
        built = Path(tmp) / library.name
        proc = subprocess.run([cc, *FLAGS, str(source), "-o", str(built), "-lm"],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            return f"{cc} failed on {source.name}: {proc.stderr.strip()[-500:]}"
        record = Path(tmp) / (library.name + ".sha256")
        record.write_text(_file_digest(built) + "\n")
        os.replace(record, _checksum_path(library))
        os.replace(built, library)  # atomic: a concurrent run sees the whole file or none
    return ""


def source_digest(*objects) -> bytes:
    """The source code of ``objects`` (modules, functions, classes) as bytes, for a cache key."""
    return b"".join(inspect.getsource(obj).encode() for obj in objects)
