"""The ``z_and_xi`` study's reading: how pinv's answer depends on Z and xi, with the conditioning of A_s A_s^T."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bench.studies.readings.common import fmt


def _pinv_conditioning(problem_name: str, z: float, xi: float) -> tuple[float, float]:
    """Median and largest condition number of A_s A_s^T at pinv's final column scaling."""
    from problems.registry import get_problem
    from solvers.kernels.pinv import PinvSolver

    fs = get_problem(problem_name).frames()
    sol = PinvSolver(backend="numpy", Z=z, xi_Ncm2=xi).solve_frames(fs.A, fs.b, fs.lb, fs.ub)
    scale = np.ones(fs.ub.shape)
    for f, info in enumerate(sol.info):
        for j in info["eliminated"]:
            scale[f, j] /= z
    a_s = fs.A * scale[:, None, :]
    cond = np.linalg.cond(a_s @ a_s.transpose(0, 2, 1))
    return float(np.median(cond)), float(np.max(cond))


def read_z(out: Path, summary: pd.DataFrame) -> list[str]:
    pinv = summary[summary["solver"] == "pinv"].copy()
    pinv["Z"] = pinv["param_pinv.Z"].astype(float)
    pinv["xi"] = pinv["param_pinv.xi_Ncm2"].astype(float)
    lines = ["# Z and ξ (`z_and_xi`)", "",
             "pinv[numba] on the desired frames; cond = condition number of A_s A_sᵀ at pinv's final scaling "
             "(ξ = −0.01, numpy backend, median / largest over the frames).", "",
             "| problem | Z | ξ (N/cm²) | status | certified | uncertified (claimed solved) | gap p=2 (%) | "
             "cond median | cond max |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in pinv.sort_values(["problem", "Z", "xi"]).itertuples():
        cmed, cmax = _pinv_conditioning(r.problem, r.Z, r.xi) if r.xi == -0.01 else (np.nan, np.nan)
        lines.append(f"| {r.problem} | {r.Z:g} | {r.xi:g} | {r.status} | {int(r.frames_solved)}/{int(r.frames)} | "
                     f"{int(r.frames_uncertified)} | {fmt(r.gap_p2_pct)} | {fmt(cmed)} | {fmt(cmax)} |")
    ok = pinv[(pinv["problem"] == "salute") & (pinv["xi"] == -0.01)].sort_values("Z")
    lines.append("")
    if len(ok):
        steps = "; ".join(f"Z = {r.Z:g}: {fmt(r.gap_p2_pct)} % ({int(r.frames_solved)}/{int(r.frames)} certified)"
                          for r in ok.itertuples())
        lines.append(f"**Reading.** On the salute with ξ = −0.01, pinv's gap to the exact optimum (over its "
                     f"certified frames) and how many frames pass: {steps}.")
        lines.append("")
    lines += ["![gap vs Z](sweep_gap_p2_pct_vs_pinv_Z.png)",
              "![certified frames vs Z](sweep_frames_solved_vs_pinv_Z.png)", ""]
    return lines
