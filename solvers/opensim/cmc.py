"""``opensim_cmc``: OpenSim Computed Muscle Control tracking the desired motion, as a Method.

CMC runs rigid-tendon DGF muscles without passive force (our muscle assumptions) with reserves
on every coordinate (``opensim.cmc_reserve_Nm``), our correction gains and a fast target.  It is
scored at the instants it recorded its states and forces (its integrator's steps; the desired
motion interpolated there); the frames are built from the model CMC ran
(its DGF curves; its reserves declared actuators, reported as ``actuator_*``) at CMC's simulated
q, q' with q'' what its forces produce there (OpenSim's forward dynamics): CMC's row passes or
fails on what it did, and the muscles' share of the motion is ``muscle_share_*``."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np

from problems.opensim import tool as opensim_tool
from problems.opensim.io import read_storage
from solvers.base import Status
from solvers.method import Answer, Run
from solvers.opensim import tool_runs
from solvers.opensim.common import OpenSimMethod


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
    reads_cmc = True
    stress_excludes_passive = True

    def time_limit_s(self, settings) -> float | None:
        return float(settings.opensim.cmc_time_limit_s)  # CMC's own (it is slow by nature)

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        opts, tr = settings.opensim, settings.tracking
        data, motion = problem.model.data, problem.motion
        work, setup_s, extra = self.prepare(self.name, problem, backend, workdir, opts.cmc_muscles,
                                            opts.cmc_reserve_Nm)
        t_end = min(motion.t_s[-1], motion.t_s[0] + opts.cmc_duration_s)
        tool_runs.run("cmc", *extra, "--model", str(work / "arm30.osim"), "--motion", str(work / "motion.mot"),
                         "--out", str(work), "--coordinates", ",".join(data.coordinates),
                         "--kp", repr(tr.omega_rad_s ** 2), "--kv", repr(2 * tr.omega_rad_s),
                         "--window", repr(opts.cmc_window_s),
                         "--integrator-tolerance", repr(opts.cmc_integrator_tolerance),
                         "--optimizer-tolerance", repr(opts.cmc_optimizer_tolerance),
                         "--t0", str(motion.t_s[0]), "--t1", str(t_end), "--name", "arm30")  # see below
        # CMC runs on the built-in arm only (arm30.osim): its files keep the arm's name.  Named after a loaded
        # problem (salute_loaded), CMC 4.6 wrote its states file twice over itself (a second header inside it)
        run = json.loads((work / "cmc_run.json").read_text())
        if not (run["success"] and Path(run["force_file"]).exists()):
            return self._failed(problem, work, run, setup_s)
        _, s_lab, t_cmc, states = read_storage(Path(run["states_file"]))
        _, f_lab, t_f, force = read_storage(Path(run["force_file"]))
        # CMC's own record: states and forces at the same instants (its integrator's steps)
        _, unique = np.unique(t_cmc, return_index=True)
        if t_f.size != t_cmc.size or np.abs(t_f - t_cmc).max() > 1e-12:
            raise RuntimeError("CMC's states and forces were recorded at different times")
        t = t_cmc[unique]

        def col(labels, suffix):
            return next(i for i, lb in enumerate(labels) if lb.endswith(suffix))

        q = states[unique][:, [col(s_lab, f"/{c}/value") for c in data.coordinates]]
        qd = states[unique][:, [col(s_lab, f"/{c}/speed") for c in data.coordinates]]
        reserves = [f"reserve_{c}" for c in data.coordinates]
        names = list(data.muscle_names) + reserves
        force_at = force[unique][:, [f_lab.index(nm) for nm in names]]  # tendon forces (N), torques (N m)
        q_desired = np.array([np.interp(t, motion.t_s, motion.q_rad[:, j]) for j in range(data.n_dof)]).T
        return self._certified(work, run, setup_s, t, q, qd, names, force_at, extra, q_desired)

    def _certified(self, work: Path, run: dict, setup_s: float, t, q, qd, names, force_at, extra,
                   q_desired) -> Run:
        """CMC's answer on frames built from the model it ran (our export: rigid-tendon
        DeGrooteFregly2016 muscles, its reserves declared actuators) at its own states, with q'' what
        its forces produce there (OpenSim's forward dynamics): the certificate then asks whether its
        forces are those of the muscles it simulated (within their bounds at that state) and the
        reserves' share is reported, not hidden in a residual."""
        from problems.arm.model_data import load_model_data
        from problems.opensim.problem import frames_from_terms

        model = str(work / "arm30.osim")
        loads = extra[1] if extra else None
        np.savez(work / "cmc_forces.npz", t=t, q=q, qd=qd, names=np.array(names), forces=force_at)
        acc = ["accelerations", "--model", model, "--states", str(work / "cmc_forces.npz"),
               "--out", str(work / "cmc_qdd.npz")] + (["--external-loads", loads] if loads else [])
        opensim_tool.run(*acc)
        qdd = np.load(work / "cmc_qdd.npz")["qdd"]
        np.savez(work / "cmc_states.npz", t=t, q=q, qd=qd, qdd=qdd)
        frame_args = ["frames", "--model", model, "--states", str(work / "cmc_states.npz"),
                      "--out", str(work / "cmc_terms.npz"), "--capacity", "tendon_force"]
        opensim_tool.run(*(frame_args + (["--external-loads", loads] if loads else [])))
        terms = dict(np.load(work / "cmc_terms.npz"))
        frames, actuators = frames_from_terms(terms, load_model_data().max_stress_Ncm2, physiology=True)
        nm = frames.n_muscles
        sigma0 = terms["tendon_force_at_zero_N"] / frames.pcsa_cm2  # what the muscles exert at activation 0
        frames = replace(frames, b=frames.b - np.einsum("fnm,fm->fn", frames.A[:, :, :nm], sigma0))
        order = [names.index(a) for a in list(frames.muscles) + list(actuators)]
        scale = np.concatenate([frames.pcsa_cm2, frames.actuator_force_per_unit])
        sigma = force_at[:, order] / scale
        sigma[:, :nm] -= sigma0
        n = t.size
        answer = Answer(sigma_Ncm2=sigma, activation=sigma / np.maximum(frames.ub, 1e-12),
                        method_status=[Status.SOLVED] * n, iterations=np.zeros(n),
                        time_frame_s=np.full(n, run["wall_s"] / n), time_setup_s=setup_s, time_solve_s=run["wall_s"],
                        message=f"OpenSim files in {work}.tar.xz", extras={"passive_Ncm2": sigma0})
        return Run(faced=frames.problems(), answer=answer, q_desired_rad=q_desired)

    @staticmethod
    def _failed(problem, work: Path, run: dict, setup_s: float) -> Run:
        """CMC gave up: an honest failure with OpenSim's own reason, no frames solved."""
        motion, data = problem.motion, problem.model.data
        fs = problem.frames()
        n = motion.t_s.size
        nan = np.full((n, data.n_muscles), np.nan)
        answer = Answer(sigma_Ncm2=nan, activation=nan, method_status=[Status.FAILED] * n, iterations=np.zeros(n),
                        time_frame_s=np.full(n, np.nan), time_setup_s=setup_s, time_solve_s=run["wall_s"],
                        message=_failure_reason(work))
        faced = replace(fs.problems(), t_s=motion.t_s, q_rad=motion.q_rad, qd_rad_s=motion.qd_rad_s,
                        qdd_rad_s2=motion.qdd_rad_s2, f_hand_N=motion.f_hand_N, muscles=(), dofs=())
        return Run(faced=faced, answer=answer)


METHODS = [OpenSimCMC()]
