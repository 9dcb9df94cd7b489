"""``moco_inverse``: OpenSim Moco's MocoInverse, as a Method.

On a problem from OpenSim files it runs on the user's model, motion, filter, window, loads and actuators;
on the built-in arm on our exported model and motion, with 1 N m reserves on every coordinate.  Either
way the model is processed as Moco requires (DeGrooteFregly2016 muscles, rigid tendon, no passive fibre
force), Moco's reserves are declared actuators, and the answer is certified on frames built by
:mod:`problems.opensim.builder` from the processed model Moco used, at its mesh points' kinematics, with
Moco's own tendon forces and actuations (bounds: the processed muscles' own force at full activation)."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from problems.opensim import tool as opensim_tool
from problems.opensim.io import read_storage
from problems.protocol import OPENSIM_FILES, capabilities
from solvers.base import Status
from solvers.method import IPOPT_COLUMNS, Answer, Run
from solvers.opensim import tool_runs
from solvers.opensim.common import OpenSimMethod
from solvers.trajectory.tendon_collocation import MuscleTendon

#: The row's comparison with our collocation on the problem MocoInverse solved (same_problem_collocation)
SAME_PROBLEM_COLUMNS = {
    "dc_same_objective_rel": "our Hermite-Simpson collocation with MocoInverse's objective on the frames Moco "
                             "faced (its processed model, its mesh and midpoints, its activation dynamics): "
                             "(our objective - Moco's) / Moco's",
    "dc_same_force_diff_of_peak": "largest |our activation-driven muscle force - Moco's| over Moco's peak, "
                                  "same problem",
    "dc_same_time_ratio": "our collocation's set-up and solve time over MocoInverse's solve (its set-up "
                          "included), same problem, same case",
    "dc_same_status": "IPOPT's status of our collocation on MocoInverse's problem (or why it was not run)"}


def same_problem_collocation(faced, sigma_moco: np.ndarray, pcsa_cm2: np.ndarray, run: dict,
                             max_control: np.ndarray | None = None, tendon: tuple | None = None) -> dict:
    """Our collocation (:mod:`solvers.trajectory.frames_collocation`) on the problem MocoInverse solved: the
    frames it faced (mesh points and midpoints), Hermite-Simpson, its objective (every control squared,
    weight 1; the initial activation its initial excitation) and its muscles' activation dynamics; the
    objectives, the muscle forces and the times compared (SAME_PROBLEM_COLUMNS).  With compliant tendons
    (``tendon``: the frames' passive stresses at the static equilibrium and the MuscleTendon data) the
    frames are the static ones and the comparison is :mod:`solvers.trajectory.tendon_collocation`'s, its
    objective with Moco's term for the tendon force's derivative (weight 0.01), the forces whole tendon
    forces (``sigma_moco`` then Moco's tendon force / pcsa less ``tendon[0]``)."""
    from solvers.trajectory.collocation_settings import CollocationSettings
    from solvers.trajectory.frames_collocation import solve_on_frames
    from solvers.trajectory.tendon_collocation import solve_compliant

    dyn = run.get("activation_dynamics") or {}
    values = {key: dyn.get(key) or [] for key in ("tau_activation_s", "tau_deactivation_s", "smoothing")}
    why = ""
    if any(len(v) != 1 for v in values.values()) or dyn.get("ignored"):
        why = f"the muscles' activation dynamics differ or are ignored ({values})"
    elif float(run.get("reserves_weight", 1.0)) != 1.0:
        why = f"Moco weighs its reserves by {run['reserves_weight']:g}"
    elif faced.n_frames % 2 == 0 or faced.n_frames < 3:
        why = f"{faced.n_frames} points are not a Hermite-Simpson mesh"
    elif not (np.isfinite(run.get("objective", np.nan)) and run.get("objective") != 0 and run.get("wall_s", 0) > 0):
        why = "Moco gave no objective"
    elif max_control is not None and np.any(np.asarray(max_control) != 1.0):
        why = "a muscle's max_control is not 1 (our activation would be Moco's over it)"
    if why:
        return {"dc_same_status": f"not run: {why}"}
    settings = CollocationSettings(scheme="hermite_simpson", objective="excitation",
                                   tau_activation_s=values["tau_activation_s"][0],
                                   tau_deactivation_s=values["tau_deactivation_s"][0],
                                   activation_smoothing=values["smoothing"][0])
    m = faced.n_muscles
    try:
        if tendon is None:
            res = solve_on_frames(faced, settings)
            ours_sigma = res.sigma_Ncm2[:, :m]
        else:
            res = solve_compliant(faced, tendon[0], tendon[1], pcsa_cm2, replace(settings, tendon="compliant"))
            ours_sigma = res.sigma_Ncm2[:, :m] + res.info["passive_Ncm2"] - tendon[0]
    except Exception as exc:  # the comparison never costs MocoInverse's own row
        return {"dc_same_status": f"not run: {type(exc).__name__}: {str(exc).strip().splitlines()[0][:200]}"}
    pcsa = np.asarray(pcsa_cm2, dtype=float)
    ours, theirs = ours_sigma * pcsa, np.asarray(sigma_moco)[:, :m] * pcsa
    peak = float(np.abs(theirs).max()) or 1.0
    return {"dc_same_objective_rel": (res.info["objective"] - run["objective"]) / abs(run["objective"]),
            "dc_same_force_diff_of_peak": float(np.abs(ours - theirs).max() / peak),
            # both whole: our set-up (the NLP, the initial guess) and solve; Moco's solve() with its own set-up
            "dc_same_time_ratio": (res.time_setup_s + res.time_solve_s) / float(run["wall_s"]),
            "dc_same_status": res.status + ("" if run.get("success") else " (Moco did not converge: its objective "
                                                                          "is not its optimum)")}


class MocoInverse(OpenSimMethod):
    name = "moco_inverse"
    description = "OpenSim Moco MocoInverse (DeGrooteFregly2016 muscles, finite differences; optional extra)"
    backends = {"degroote_fregly": "rigid tendon, no passive fibre force, 1 N m reserves, mesh from the settings"}
    modes = ("trajectory",)
    file_modes = ("trajectory",)  # runs on problems from OpenSim files too
    extra_columns = {**IPOPT_COLUMNS, **SAME_PROBLEM_COLUMNS}
    #: Moco's CasADi solver takes every CPU: it runs in our lane, and alone (the other lane paused meanwhile)
    runs_beside = False
    takes_every_cpu = True
    stress_excludes_passive = True

    def time_limit_s(self, settings) -> float | None:
        return float(settings.opensim.moco_time_limit_s)  # Moco's own (minutes on a gait model)

    @staticmethod
    def headline_criterion(backend: str) -> str:
        """MocoInverse minimises squared activations (and controls): its headline gap is taken in that."""
        return "activation_p2"

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        if OPENSIM_FILES in capabilities(problem):
            return self._run_on_files(problem, backend, settings, workdir)
        # our arm, exported: the same path as a user's files, with 1 N m reserves on every coordinate
        # declared as actuators, certified on the processed model's frames (its DGF muscle curves)
        motion = problem.motion
        work, setup_s, extra = self.prepare(self.name, problem, backend, workdir, "muscles")
        loads = extra[1] if extra else None
        run = self._solve(str(work / "arm30.osim"), str(work / "motion.mot"), float(motion.t_s[0]),
                          float(motion.t_s[-1]), None, loads, None, 1.0, settings, work, problem.name)
        return replace(run, answer=replace(run.answer, time_setup_s=run.answer.time_setup_s + setup_s))

    def _run_on_files(self, problem, backend: str, settings, workdir: Path) -> Run:
        """MocoInverse on the user's model, motion, filter, window, loads and actuators (reserves only
        with ``opensim.moco_reserves_Nm``): see :meth:`_solve`."""
        source, fs = problem.source, problem.frames()
        work = self.work_folder(workdir)
        return self._solve(source.model, source.motion, float(fs.t_s[0]), float(fs.t_s[-1]), source.lowpass_hz,
                           source.external_loads, source.actuators, float(settings.opensim.moco_reserves_Nm),
                           settings, work, problem.name)

    def _solve(self, model: str, motion: str, t0: float, t1: float, lowpass_hz, external_loads, actuators,
               reserves_Nm: float, settings, work: Path, name: str = "model") -> Run:
        """MocoInverse on a model and motion; certified on frames built from the model Moco used (its
        processed model: DeGrooteFregly2016 muscles, rigid tendon; its reserves declared actuators) at
        its mesh times on the kinematics it prescribed, with its own tendon forces and actuations.
        Bounds: the processed muscles' own force at full activation."""
        from problems.arm.model_data import load_model_data
        from problems.opensim.problem import static_frames

        opts = settings.opensim
        work.mkdir(parents=True, exist_ok=True)
        args = ["moco_files", "--model", model, "--motion", motion, "--out", str(work),
                f"--t0={t0!r}", f"--t1={t1!r}",
                "--mesh", repr(opts.moco_mesh_interval_s), "--tolerance", repr(opts.moco_tolerance),
                "--constraint-tolerance", repr(opts.moco_constraint_tolerance),
                "--reserves-nm", repr(float(reserves_Nm)), "--name", name, "--tendon", opts.moco_tendon]
        if lowpass_hz is not None:
            args += ["--lowpass-hz", repr(lowpass_hz)]
        for flag, path in (("--external-loads", external_loads), ("--actuators", actuators)):
            if path is not None:
                args += [flag, str(path)]
        tool_runs.run(*args, cwd=work)  # its stop file (delete_this_to_stop_optimization_*) lands there
        run = json.loads((work / "moco_run.json").read_text())
        kin = np.load(run["kinematics_file"])
        bad = [str(d) for d, ok in zip(kin["dofs"], np.isfinite(kin["qdd"]).all(axis=0)) if not ok]
        if bad:  # e.g. Invalid_Number_Detected at its first iteration
            raise RuntimeError(f"MocoInverse: {run['status']}; its kinematics are not finite for "
                               f"{', '.join(bad[:6])}{' ...' if len(bad) > 6 else ''}")
        t0 = time.perf_counter()
        states = work / "states.npz"
        np.savez(states, t=kin["t"], q=kin["q"], qd=kin["qd"], qdd=kin["qdd"])
        frame_args = ["frames", "--model", run["processed_model"], "--states", str(states),
                      "--out", str(work / "terms.npz"), "--capacity", "tendon_force"]
        if external_loads is not None:
            frame_args += ["--external-loads", str(external_loads)]
        opensim_tool.run(*frame_args)
        terms = dict(np.load(work / "terms.npz"))
        # what the muscles exert whatever their activation (fibre damping) belongs to the frame's b: the
        # variables are the activation-driven stresses, bounded by [min, max] activation times the capacity
        raw, sigma0, frames, actuators = static_frames(terms, load_model_data().max_stress_Ncm2)
        nm = raw.n_muscles
        tendon = MuscleTendon.from_terms(terms) if run.get("tendon") == "compliant" else None
        setup_s = time.perf_counter() - t0
        _, labels, t_mesh, table = read_storage(Path(run["solution_file"]))
        if t_mesh.size != frames.n_frames or np.abs(t_mesh - frames.t_s).max() > 1e-9:
            raise RuntimeError(f"Moco's solution times differ from its kinematics' ({t_mesh.size} against "
                               f"{frames.n_frames})")
        _, flabels, t_forces, forces = read_storage(Path(run["forces_file"]))
        wanted = ([f"/forceset/{mu}|tendon_force" for mu in frames.muscles]
                  + [f"/forceset/{a}|actuation" for a in actuators])
        missing = [w for w in wanted if w not in flabels]
        missing += [f"/forceset/{mu}/activation" for mu in frames.muscles if f"/forceset/{mu}/activation" not in labels]
        if missing:
            raise RuntimeError(f"Moco's solution has no column {', '.join(missing[:3])} ({run['forces_file']})")
        if t_forces.size != t_mesh.size or np.abs(t_forces - t_mesh).max() > 1e-9:
            raise RuntimeError("Moco's forces and solution have different times")
        act = table[:, [labels.index(f"/forceset/{mu}/activation") for mu in frames.muscles]]
        force = forces[:, [flabels.index(w) for w in wanted]]  # Moco's own tendon forces and actuations
        scale = np.concatenate([frames.pcsa_cm2, frames.actuator_force_per_unit if actuators else np.zeros(0)])
        sigma = force / scale
        faced = replace(frames.problems(), t_s=t_mesh)
        static = (faced, sigma0)
        if tendon is not None:  # certified at Moco's own fibre states (solvers.trajectory.tendon_collocation)
            from solvers.trajectory.tendon_collocation import faced_frames

            states = [f"/forceset/{mu}/{kind}normalized_tendon_force" for kind in ("", "implicitderiv_")
                      for mu in frames.muscles]
            absent = [c for c in states if c not in labels]
            if absent:
                raise RuntimeError(f"Moco's solution has no column {', '.join(absent[:3])} ({run['solution_file']})")
            ft_dft = table[:, [labels.index(c) for c in states]]
            faced, sigma0 = faced_frames(replace(raw.problems(), t_s=t_mesh), tendon, raw.pcsa_cm2,
                                         ft_dft[:, :nm], ft_dft[:, nm:])
        sigma[:, :nm] -= sigma0  # the activation-driven part of Moco's own tendon forces
        n = t_mesh.size
        claim = Status.SOLVED if run["success"] else Status.FAILED
        activation = np.concatenate([act, np.zeros((n, len(actuators)))], axis=1) if actuators else act
        answer = Answer(sigma_Ncm2=sigma, activation=activation, method_status=[claim] * n,
                        iterations=np.full(n, run["iterations"]),
                        time_frame_s=np.full(n, run["wall_s"] / max(n - 1, 1)), time_setup_s=setup_s,
                        time_solve_s=run["wall_s"], converged=bool(run["success"]),
                        message=(f"Moco on the processed model {run['processed_model']}" if run["success"]
                                 else f"Moco: {run['status']}") + _welded(run.get("welded") or []),
                        extras={"ipopt_status": run["status"], "mesh_intervals": n - 1,
                                "passive_Ncm2": sigma0,  # the muscles' force is (sigma + this) x pcsa
                                "tendon": "compliant" if tendon is not None else "rigid",
                                **same_problem_collocation(static[0], force[:, :nm] / raw.pcsa_cm2 - static[1],
                                                           frames.pcsa_cm2, run, terms.get("max_control"),
                                                           None if tendon is None else (static[1], tendon))})
        return Run(faced=faced, answer=answer)


def _welded(coordinates: list[str]) -> str:
    """What the row says about the joints welded for Moco (their coordinates were locked)."""
    if not coordinates:
        return ""
    return (f"; the locked coordinates {', '.join(coordinates)} held by welds (Moco supports no locked coordinate; "
            "their joints are WeldJoints at the locked values in its model)")


METHODS = [MocoInverse()]
