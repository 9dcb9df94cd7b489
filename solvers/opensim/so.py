"""``opensim_so``: OpenSim 4.6 Static Optimization, as a Method.

On the built-in problems SO runs on our exported model; its answer is certified on our frames
rebuilt at OpenSim's own kinematics (the GCV spline SO differentiates), and the residual on our
analytic desired frames is reported beside it.  On a problem from OpenSim files
(:mod:`problems.opensim.problem`) SO runs on the user's own files, with the problem's filter and
window; the problem's frames follow SO's own recipe, so they are certified directly."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from problems.opensim import tool as opensim_tool
from problems.opensim.io import read_storage
from problems.protocol import OPENSIM_FILES, PHYSIOLOGY_OFF, PHYSIOLOGY_ON, capabilities
from solvers.base import Status
from solvers.method import Answer, Run
from solvers.opensim import tool_runs
from solvers.opensim.common import NOT_INSTALLED, OpenSimMethod, nearest_frames, opensim_frames


class OpenSimSO(OpenSimMethod):
    name = "opensim_so"
    description = "OpenSim 4.6 Static Optimization (sum a^2) on our exported model or the user's (optional extra)"
    backends = {"physiology_off": "PathActuators, F = a F_max (same criterion as qp_nonneg)",
                "physiology_on": "Thelen2003 muscles, F = a F_max f_L f_V cos(alpha)"}
    modes = ("open_loop",)
    file_modes = ("open_loop",)  # runs on problems from OpenSim files too
    distinct_backends = ("physiology_on",)  # muscle physiology: another problem than physiology_off's

    @staticmethod
    def headline_criterion(backend: str) -> str:
        """What SO minimises, and so what its headline gap is taken in: activations with physiology on."""
        return "activation_p2" if backend == "physiology_on" else "p2"

    @staticmethod
    def default_backend(source: dict) -> str | None:
        """The backend for a problem from files: physiology_on where its muscles' physiology is on."""
        return "physiology_on" if source.get("physiology") else None

    def requires(self, mode: str, backend: str) -> frozenset[str]:
        # each backend solves the problem of its own muscles: bounds with physiology or without (bench run picks
        # the one a problem from files has: default_backend)
        return super().requires(mode, backend) | {PHYSIOLOGY_ON if backend == "physiology_on" else PHYSIOLOGY_OFF}

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        if OPENSIM_FILES in capabilities(problem):
            return self._run_on_files(problem, backend, settings, workdir)
        opts = settings.opensim
        physiology = backend == "physiology_on"
        data, motion = problem.model.data, problem.motion
        work, setup_s, extra = self.prepare(self.name, problem, backend, workdir,
                                            "muscles" if physiology else "path_actuators")
        tool_runs.run("so", *extra, "--model", str(work / "arm30.osim"), "--motion", str(work / "motion.mot"),
                         "--out", str(work), "--name", problem.name, "--physiology", str(int(physiology)),
                         "--tolerance", str(opts.so_tolerance),
                         "--t0", str(motion.t_s[0]), "--t1", str(motion.t_s[-1]))
        run = json.loads((work / "so_run.json").read_text())
        _, labels, t_so, force = read_storage(Path(run["force_file"]))
        sigma = force[:, [labels.index(m) for m in data.muscle_names]] / data.pcsa_cm2
        fs, idx = opensim_frames(problem, work, t_so)
        desired = problem.frames()
        n = t_so.size
        done = np.isfinite(sigma).all(axis=1)
        answer = Answer(sigma_Ncm2=sigma, activation=sigma / np.maximum(fs.ub, 1e-12),
                        method_status=[Status.SOLVED if ok else Status.FAILED for ok in done],
                        iterations=np.zeros(n), time_frame_s=np.full(n, run["wall_s"] / n), time_setup_s=setup_s,
                        time_solve_s=run["wall_s"], message=f"OpenSim files in {work}.tar.xz")
        faced = replace(fs.problems(), t_s=t_so, muscles=(), dofs=())
        return Run(faced=faced, answer=answer, desired=Run.desired_at(problem, desired.t_s[idx]))

    def _run_on_files(self, problem, backend: str, settings, workdir: Path) -> Run:
        """SO on the user's model and motion (physiology as the problem has it), over its frames."""
        if not opensim_tool.available():  # unavailable() says so first: reaching here is a bug
            raise RuntimeError(NOT_INSTALLED)
        source, fs = problem.source, problem.frames()
        work = self.work_folder(workdir)
        args = ["so", "--model", source.model, "--motion", source.motion, "--out", str(work), "--name", problem.name,
                "--physiology", str(int(source.physiology)),
                "--tolerance", str(settings.opensim.so_tolerance),
                f"--t0={float(fs.t_s[0])!r}", f"--t1={float(fs.t_s[-1])!r}"]  # "=": a time may be negative
        if source.lowpass_hz is not None:
            args += ["--lowpass-hz", repr(source.lowpass_hz)]
        if source.frame_step:
            args += ["--step", str(source.frame_step)]  # SO's step_interval: the problem's frames
        for flag, path in (("--external-loads", source.external_loads), ("--actuators", source.actuators)):
            if path is not None:
                args += [flag, path]

        tool_runs.run(*args)
        run = json.loads((work / "so_run.json").read_text())
        _, labels, t_so, force = read_storage(Path(run["force_file"]))
        idx = nearest_frames(fs.t_s, t_so)
        off = np.abs(fs.t_s[idx] - t_so)
        if off.max() > 1e-6:
            raise RuntimeError(f"SO's times differ from the problem's frames by up to {off.max():.3g} s")
        # Muscles: F = a F_max = sigma pcsa; actuators: F = control * optimal force, x = control sigma_max.
        per_unit = fs.actuator_force_per_unit if fs.actuators else np.zeros(0)
        scale = np.concatenate([fs.pcsa_cm2, per_unit])
        names = list(fs.muscles) + list(fs.actuators)
        missing = [n for n in names if n not in labels]
        if missing:
            raise RuntimeError(f"SO's force file {run['force_file']} has no column for {', '.join(missing)}")
        sigma = force[:, [labels.index(n) for n in names]] / scale
        n = t_so.size
        done = np.isfinite(sigma).all(axis=1)
        ub = fs.ub[idx]
        answer = Answer(sigma_Ncm2=sigma, activation=sigma / np.maximum(ub, 1e-12),
                        method_status=[Status.SOLVED if ok else Status.FAILED for ok in done],
                        iterations=np.zeros(n), time_frame_s=np.full(n, run["wall_s"] / n), time_setup_s=0.0,
                        time_solve_s=run["wall_s"], message=f"OpenSim files in {work}.tar.xz")
        return Run(faced=replace(fs.take(idx), t_s=t_so), answer=answer)


METHODS = [OpenSimSO()]
