"""``opensim_so``: OpenSim 4.6 Static Optimization on our exported model, as a Method.

Its answer is certified on our frames rebuilt at OpenSim's own kinematics (the GCV spline
SO differentiates); the residual on our analytic desired frames is reported beside it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from problems import opensim_tool
from problems.opensim_io import read_storage
from solvers.base import Status
from solvers.method import Run
from solvers.opensim_common import OpenSimMethod, opensim_frames


class OpenSimSO(OpenSimMethod):
    name = "opensim_so"
    description = "OpenSim 4.6 Static Optimization (sum a^2) on our exported model (optional extra)"
    backends = {"physiology_off": "PathActuators, F = a F_max (same criterion as qp_nonneg)",
                "physiology_on": "Thelen2003 muscles, F = a F_max f_L f_V cos(alpha)"}
    modes = ("open_loop",)

    def run(self, problem, backend: str, mode: str, settings: dict, workdir: Path) -> Run:
        opts = settings["opensim"]
        physiology = backend == "physiology_on"
        data, motion = problem.model.data, problem.motion
        work, setup_s, extra = self.prepare(self.name, problem, backend, workdir,
                                            "muscles" if physiology else "path_actuators")
        opensim_tool.run("so", *extra, "--model", str(work / "arm30.osim"), "--motion", str(work / "motion.mot"),
                         "--out", str(work), "--physiology", str(int(physiology)),
                         "--tolerance", str(opts["so_tolerance"]),
                         "--t0", str(motion.t_s[0]), "--t1", str(motion.t_s[-1]))
        run = json.loads((work / "so_run.json").read_text())
        _, labels, t_so, force = read_storage(Path(run["force_file"]))
        sigma = force[:, [labels.index(m) for m in data.muscle_names]] / data.pcsa_cm2
        fs, idx = opensim_frames(problem, work, t_so)
        desired = problem.frames()
        n = t_so.size
        done = np.isfinite(sigma).all(axis=1)
        return Run(t_s=t_so, q_rad=fs.q_rad, qd_rad_s=fs.qd_rad_s, qdd_rad_s2=fs.qdd_rad_s2, f_hand_N=fs.f_hand_N,
                   A=fs.A, b=fs.b, lb=fs.lb, ub=fs.ub, sigma_Ncm2=sigma,
                   activation=sigma / np.maximum(fs.ub, 1e-12),
                   method_status=[Status.SOLVED if ok else Status.FAILED for ok in done],
                   iterations=np.zeros(n), time_frame_s=np.full(n, run["wall_s"] / n), time_setup_s=setup_s,
                   time_solve_s=run["wall_s"], **Run.desired(problem, desired.t_s[idx]),
                   message=f"OpenSim files in {work}")


METHODS = [OpenSimSO()]
