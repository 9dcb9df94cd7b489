"""Where and with what a result was made: the machine (its CPU and vector extensions, in one line beside every
ratio), the commit, the package versions; the run's manifest and the records of the timed studies carry them."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

PACKAGES = ("numpy", "scipy", "pandas", "casadi", "cvxpy", "osqp", "qpsolvers", "daqp", "quadprog",
            "proxsuite", "clarabel", "highspy", "piqp", "matplotlib", "opensim")


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


#: The vector extensions that decide how fast (and in what order) the kernels' arithmetic runs.
VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512bw", "avx512vl", "avx512_vnni",
                "amx_tile")


def cpu_features() -> dict:
    """This machine's CPU as the kernels meet it: its model, CPU count, vector extensions (of
    :data:`VECTOR_FLAGS`), the target numba compiles for (``NUMBA_CPU_NAME`` or the host's) and OpenBLAS's
    core type where the environment forces one."""
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    try:
        import llvmlite.binding as llvm

        numba_target = os.environ.get("NUMBA_CPU_NAME") or llvm.get_host_cpu_name()
    except Exception:  # llvmlite absent or not answering: say so rather than guess
        numba_target = "unknown"
    return {"cpu": _cpu(), "cpu_count": os.cpu_count(), "vector_extensions": [f for f in VECTOR_FLAGS if f in flags],
            "numba_target": numba_target, "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", "(its own choice)")}


def machine_line() -> str:
    """One line naming the CPU and its vector extensions, printed beside every speed ratio."""
    f = cpu_features()
    return (f"machine: {f['cpu']} ({f['cpu_count']} CPUs); vector extensions: "
            f"{', '.join(f['vector_extensions']) or 'none found'}; numba target {f['numba_target']}; "
            f"OPENBLAS_CORETYPE {f['openblas_coretype']}")


def write_record_json(path, body: dict, say: bool = True) -> None:
    """A measurement's record (``bench perf --record``, ``bench scale``'s and ``bench paper``'s
    ``record.json``): ``body`` with the date, the commit and the machine, written whole (a temporary file,
    then renamed), so that a page quoting it is generated from it (``scripts/run_figures.py``), not typed."""
    versions = package_versions()
    record = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "git_commit": _git_commit(),
              "git_dirty": _git_dirty(), "python": sys.version.split()[0], "machine": cpu_features(),
              "packages": versions, "bench_threads": os.environ.get("BENCH_THREADS", ""), **body}
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, default=str) + "\n")
    os.replace(tmp, out)
    if say:
        print(f"recorded in {out}")


def _git_dirty() -> bool | None:
    """Whether the working tree differs from its commit (a record made from uncommitted code says so)."""
    try:
        root = Path(__file__).resolve().parents[2]
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                             capture_output=True, text=True, check=True).stdout
        return bool(out.strip())
    except (OSError, subprocess.CalledProcessError):
        return None


def _git_commit() -> str:
    try:
        root = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def package_versions() -> dict:
    """The installed version of each package of :data:`PACKAGES` (None where absent)."""
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def manifest(settings: dict, command: list[str]) -> dict:
    versions = package_versions()
    return {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "git_commit": _git_commit(), "command": command,
        "python": sys.version.split()[0], "platform": platform.platform(), "cpu": _cpu(),
        "cpu_features": cpu_features(),
        "cpu_count": os.cpu_count(), "packages": versions,
        "settings": settings,
    }
