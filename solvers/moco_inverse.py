"""``moco_inverse``: OpenSim Moco's MocoInverse on our exported model, as a Method.

Moco reports activations; stresses are ``a * ub`` with our muscle curves at Moco's states.
Frames are rebuilt by our model at Moco's mesh times on the kinematics Moco prescribes (the
quintic GCV spline of the motion); its reserve actuators (1 N m per coordinate) are reported
as reserves and are not part of the muscle problem it is certified on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from problems import opensim_tool
from problems.opensim_io import read_storage
from solvers.base import Status
from solvers.method import IPOPT_COLUMNS, Run
from solvers.opensim_common import OpenSimMethod, opensim_frames


class MocoInverse(OpenSimMethod):
    name = "moco_inverse"
    description = "OpenSim Moco MocoInverse (DeGrooteFregly2016 muscles, finite differences; optional extra)"
    backends = {"degroote_fregly": "rigid tendon, no passive fibre force, 1 N m reserves, mesh from the settings"}
    modes = ("trajectory",)
    extra_columns = IPOPT_COLUMNS

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        opts = settings.opensim
        data, motion = problem.model.data, problem.motion
        work, setup_s, extra = self.prepare(self.name, problem, backend, workdir, "muscles")
        opensim_tool.run("moco", *extra, "--model", str(work / "arm30.osim"), "--motion", str(work / "motion.mot"),
                         "--out", str(work), "--mesh", str(opts.moco_mesh_interval_s),
                         "--tolerance", str(opts.moco_tolerance),
                         "--t0", str(motion.t_s[0]), "--t1", str(motion.t_s[-1]))
        run = json.loads((work / "moco_run.json").read_text())
        _, labels, t_mesh, table = read_storage(Path(run["solution_file"]))
        act = table[:, [labels.index(f"/forceset/{m}/activation") for m in data.muscle_names]]
        reserve_cols = [i for i, lb in enumerate(labels) if "reserve" in lb and not lb.endswith("/activation")]
        fs, idx = opensim_frames(problem, work, t_mesh)

        n = t_mesh.size
        desired = problem.frames()
        claim = Status.SOLVED if run["success"] else Status.FAILED
        return Run(t_s=t_mesh, q_rad=fs.q_rad, qd_rad_s=fs.qd_rad_s, qdd_rad_s2=fs.qdd_rad_s2,
                   f_hand_N=fs.f_hand_N, A=fs.A, b=fs.b, lb=fs.lb, ub=fs.ub, sigma_Ncm2=act * fs.ub,
                   activation=act, method_status=[claim] * n, iterations=np.full(n, run["iterations"]),
                   time_frame_s=np.full(n, run["wall_s"] / max(n - 1, 1)), time_setup_s=setup_s,
                   time_solve_s=run["wall_s"], q_desired_rad=motion.q_rad[idx],
                   reserves=table[:, reserve_cols] if reserve_cols else None, reserve_unit="Nm",
                   **Run.desired(problem, desired.t_s[idx]),
                   converged=bool(run["success"]), message="" if run["success"] else f"Moco: {run['status']}",
                   extras={"ipopt_status": run["status"], "mesh_intervals": n - 1})


METHODS = [MocoInverse()]
