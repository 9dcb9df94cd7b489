"""The run's manifest, its output folder, and OpenSim-readable result files per case."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import numpy as np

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


def _git_commit() -> str:
    try:
        root = Path(__file__).resolve().parent.parent
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def manifest(settings: dict, command: list[str]) -> dict:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "git_commit": _git_commit(), "command": command,
        "python": sys.version.split()[0], "platform": platform.platform(), "cpu": _cpu(),
        "cpu_count": __import__("os").cpu_count(), "packages": versions,
        "settings": settings,
    }


def write_manifest(out: Path, data: dict) -> None:
    (out / "manifest.json").write_text(json.dumps(data, indent=1, default=str) + "\n")


def default_out_dir(root: Path = Path("results")) -> Path:
    return root / datetime.now().strftime("%Y%m%d-%H%M%S")


def write_opensim_results(out: Path, case, res, muscles, coordinates) -> list[Path]:
    """Stresses and activations (.sto) and, where the case has a trajectory, its coordinates
    (.mot, degrees) under ``out/sto/``, so that the OpenSim GUI can show a result beside the
    exported model (``python -m bench export --osim``)."""
    from problems.opensim_io import write_motion, write_storage

    folder = out / "sto"
    folder.mkdir(exist_ok=True)
    stem = "_".join((case.problem, case.solver, case.backend, case.mode))
    if case.params:
        stem += "_" + case.slug.rsplit("__", 1)[-1]
    written = []
    m = res.n_muscles
    tables = [("stress_Ncm2", list(muscles), res.sigma_Ncm2[:, :m]),
              ("activation", list(muscles), res.activation[:, :m])]
    if res.actuators:
        tables.append(("actuator_Nm", list(res.actuators), res.actuator_Nm))
    for name, labels, data in tables:
        path = folder / f"{stem}_{name}.sto"
        write_storage(path, res.t_s, labels, np.nan_to_num(data, nan=0.0), name=f"{stem} {name}")
        written.append(path)
    if res.q_desired_rad is not None:
        path = folder / f"{stem}_coordinates.mot"
        write_motion(path, res.t_s, np.nan_to_num(res.q_rad), list(coordinates))
        written.append(path)
    return written
