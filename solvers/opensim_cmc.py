"""``opensim_cmc``: OpenSim Computed Muscle Control tracking the desired motion, as a Method.

CMC runs rigid-tendon DGF muscles without passive force (our muscle assumptions) with 1 N m
reserves, our correction gains and a fast target.  Its states are resampled on our 5 ms
frames; the frames are rebuilt by our model at CMC's simulated q and q' with q'' the
derivative of OpenSim's quintic GCV spline of CMC's speeds (what CMC actually achieved), so
the certificate asks whether the muscles alone produced CMC's motion.  Reserve torques (N m)
are reported as reserves."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from problems import opensim_tool
from problems.frames import build_frames
from problems.opensim_io import read_storage, write_storage
from solvers.base import Status
from solvers.method import Run
from solvers.opensim_common import OpenSimMethod


def _failure_reason(work: Path) -> str:
    log = (work / "opensim.log").read_text() if (work / "opensim.log").exists() else ""
    found = re.findall(r"Unable to find a feasible solution at time = ([0-9.eE+-]+)", log)
    if found:
        return (f"CMC found no feasible solution at t = {found[-1]} s ('model cannot generate the forces "
                f"necessary'); see opensim.log in {work}.tar.xz")
    return f"CMC failed; see opensim.log in {work}.tar.xz"


class OpenSimCMC(OpenSimMethod):
    name = "opensim_cmc"
    description = "OpenSim Computed Muscle Control (rigid-tendon DGF muscles, 1 N m reserves; optional extra)"
    backends = {"degroote_fregly": "DeGrooteFregly2016 muscles, rigid tendon, no passive force, fast target, "
                                   "10 ms window"}
    modes = ("tracking",)
    settings_sections = ("opensim", "tracking")

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        opts, tr = settings.opensim, settings.tracking
        data, motion = problem.model.data, problem.motion
        work, setup_s, extra = self.prepare(self.name, problem, backend, workdir, opts.cmc_muscles,
                                            opts.cmc_reserve_Nm)
        t_end = min(motion.t_s[-1], motion.t_s[0] + opts.cmc_duration_s)
        opensim_tool.run("cmc", *extra, "--model", str(work / "arm30.osim"), "--motion", str(work / "motion.mot"),
                         "--out", str(work), "--coordinates", ",".join(data.coordinates),
                         "--kp", str(tr.omega_rad_s ** 2), "--kv", str(2 * tr.omega_rad_s),
                         "--t0", str(motion.t_s[0]), "--t1", str(t_end))
        run = json.loads((work / "cmc_run.json").read_text())
        if not (run["success"] and Path(run["force_file"]).exists()):
            return self._failed(problem, work, run, setup_s)
        _, s_lab, t_cmc, states = read_storage(Path(run["states_file"]))
        _, f_lab, t_f, force = read_storage(Path(run["force_file"]))
        keep = (motion.t_s >= t_cmc[0] - 1e-9) & (motion.t_s <= t_cmc[-1] + 1e-9)
        t = motion.t_s[keep]

        def col(labels, suffix):
            return next(i for i, lb in enumerate(labels) if lb.endswith(suffix))

        def interp(tt, y):
            return np.array([np.interp(t, tt, y[:, j]) for j in range(y.shape[1])]).T

        q = interp(t_cmc, states[:, [col(s_lab, f"/{c}/value") for c in data.coordinates]])
        speeds = states[:, [col(s_lab, f"/{c}/speed") for c in data.coordinates]]
        # OpenSim's GCV spline of CMC's own speeds: q' at our frames and q'' = its derivative.
        _, unique = np.unique(t_cmc, return_index=True)
        write_storage(work / "cmc_speeds.sto", t_cmc[unique], list(data.coordinates), speeds[unique],
                      name="speeds", in_degrees=False)
        np.save(work / "times.npy", t)
        opensim_tool.run("kinematics", "--model", str(work / "arm30.osim"), "--motion", str(work / "cmc_speeds.sto"),
                         "--times", str(work / "times.npy"), "--out", str(work / "cmc_kinematics.npz"))
        kin = np.load(work / "cmc_kinematics.npz")
        qd, qdd = kin["q"], kin["qd"]
        sigma = interp(t_f, force[:, [f_lab.index(m) for m in data.muscle_names]]) / data.pcsa_cm2
        reserves = interp(t_f, force[:, [f_lab.index(f"reserve_{c}") for c in data.coordinates]])
        fs = build_frames(problem.model, t, q, qd, qdd, motion.f_hand_N[keep])
        n = t.size
        return Run(t_s=t, q_rad=q, qd_rad_s=qd, qdd_rad_s2=qdd, f_hand_N=fs.f_hand_N, A=fs.A, b=fs.b, lb=fs.lb,
                   ub=fs.ub, sigma_Ncm2=sigma, activation=sigma / np.maximum(fs.ub, 1e-12),
                   method_status=[Status.SOLVED] * n, iterations=np.zeros(n),
                   time_frame_s=np.full(n, run["wall_s"] / n), time_setup_s=setup_s, time_solve_s=run["wall_s"],
                   q_desired_rad=motion.q_rad[keep], reserves=reserves, reserve_unit="Nm",
                   message=f"OpenSim files in {work}.tar.xz")

    @staticmethod
    def _failed(problem, work: Path, run: dict, setup_s: float) -> Run:
        """CMC gave up: an honest failure with OpenSim's own reason, no frames solved."""
        motion, data = problem.motion, problem.model.data
        fs = problem.frames()
        n = motion.t_s.size
        nan = np.full((n, data.n_muscles), np.nan)
        return Run(t_s=motion.t_s, q_rad=motion.q_rad, qd_rad_s=motion.qd_rad_s, qdd_rad_s2=motion.qdd_rad_s2,
                   f_hand_N=motion.f_hand_N, A=fs.A, b=fs.b, lb=fs.lb, ub=fs.ub, sigma_Ncm2=nan, activation=nan,
                   method_status=[Status.FAILED] * n, iterations=np.zeros(n), time_frame_s=np.full(n, np.nan),
                   time_setup_s=setup_s, time_solve_s=run["wall_s"], message=_failure_reason(work))


METHODS = [OpenSimCMC()]
