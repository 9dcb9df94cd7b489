"""``dc_p2``, ``dc_p3``: direct collocation over the whole motion as Methods (mode
``trajectory``).  On our own models (the built-in arm, a model file of ours) the skeleton's equations are
in the NLP (:mod:`solvers.trajectory.collocation`) and the row is certified at the mesh nodes against the
frames at its own node states; on a problem from OpenSim files the motion is prescribed, the nodes are the
problem's frames and the row is certified on those very frames (:mod:`solvers.trajectory.frames_collocation`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from solvers.base import Status
from solvers.method import IPOPT_COLUMNS, Answer, BaseMethod, Run


class CollocationMethod(BaseMethod):
    modes = ("trajectory",)
    #: on a problem from OpenSim files: the motion prescribed, the nodes its frames
    file_modes = ("trajectory",)
    settings_sections = ("collocation",)
    #: IPOPT with sequential MUMPS and one BLAS thread (problems/__init__.py): one single-threaded program a
    #: case, whose solve time is its own; the harness runs it beside the per-frame methods' cases
    runs_beside = True
    extra_columns = {**IPOPT_COLUMNS,
                     "replay_drift_deg_max": "largest angle drift when the stresses are replayed forward (deg)",
                     "replay_time_to_1deg_s": "time until the forward replay drifts 1 deg (s)",
                     "constraint_violation_max": "IPOPT's largest constraint violation at its solution",
                     "compile_s": "time to generate and compile the derivatives (s; 0 when cached)",
                     "derivatives": "how derivatives were evaluated: compiled C or CasADi's VM",
                     "objective_value": "the transcription's own objective at its answer (collocation.objective: "
                                        "the stress criterion's or MocoInverse's excitation effort; OpenSim files)",
                     "ipopt_own_share": "share of the solve time spent outside the NLP's function evaluations "
                                        "(IPOPT's own work, most of it its linear algebra, MUMPS)"}

    def __init__(self, p: float):
        self.p = float(p)
        self.name = f"dc_p{p:g}"
        self.description = (f"direct collocation, whole motion: min integral sum s^{p:g} + tracking "
                            "(CasADi + IPOPT)")

    @property
    def backends(self) -> dict:
        from solvers.trajectory.collocation import SCHEMES

        return {s: f"{s} transcription" for s in SCHEMES}

    def skip(self, problem, backend: str, mode: str) -> str | None:
        if problem.model is None:  # from OpenSim files: the nodes are the problem's frames
            from solvers.trajectory.frames_collocation import check_frames

            # what holds with activation dynamics or without (the run refuses the rest, in one line)
            why = check_frames(problem.frames(), activation_dynamics=False)
            return None if why is None else f"{self.name} on the problem's frames: {why}"
        if problem.has_lower_bounds:
            return f"{self.name} bounds stresses below by 0 only (this problem has lb != 0)"
        return None

    def options(self, backend: str, settings):
        """The harness's ``collocation`` section with this method's p and the backend's scheme."""
        return replace(settings.collocation, p=self.p, scheme=backend)

    def check(self, backend: str, mode: str, settings) -> None:
        self.options(backend, settings)

    def parameters(self, backend: str, mode: str, settings) -> dict:
        return {"collocation": settings.section("collocation", without=("p", "scheme"))}

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        from solvers.trajectory.collocation import forward_replay, nodes_frame_problems, solve_collocation

        opts = self.options(backend, settings)
        if problem.model is None:
            return self._run_on_frames(problem, opts)
        if opts.objective != "stress":
            raise ValueError(f"collocation.objective = {opts.objective!r} is for problems from OpenSim files; on our "
                             "own model the objective is the stress criterion's")
        res = solve_collocation(problem.model, problem.motion, opts)
        fs = nodes_frame_problems(problem.model, res)
        frames = res.t_s.size
        drift = forward_replay(problem.model, res) if res.success else np.full_like(res.q_rad, np.nan)
        worst = np.fmax.reduce(np.abs(drift), axis=1)  # NaN (not replayed) where a row has no number
        over = np.flatnonzero(worst > 1.0)
        claim = Status.SOLVED if res.success else Status.FAILED
        faced = replace(fs.problems(), t_s=res.t_s, q_rad=res.q_rad, qd_rad_s=res.qd_rad_s,
                        qdd_rad_s2=res.qdd_rad_s2, muscles=(), dofs=())
        answer = Answer(sigma_Ncm2=res.sigma_Ncm2, activation=res.activation, method_status=[claim] * frames,
                        iterations=np.full(frames, res.iterations),
                        time_frame_s=np.full(frames, res.time_solve_s / max(frames - 1, 1)),
                        time_setup_s=res.time_setup_s, time_solve_s=res.time_solve_s,
                        converged=bool(res.success), message="" if res.success else f"IPOPT: {res.status}",
                        extras={"replay_drift_deg_max": float(np.fmax.reduce(worst)),
                                "replay_time_to_1deg_s": float(res.t_s[over[0]] - res.t_s[0]) if over.size else np.nan,
                                "constraint_violation_max": res.max_violation, "ipopt_status": res.status,
                                "mesh_intervals": opts.intervals, "compile_s": res.info.get("compile_s", 0.0),
                                "derivatives": res.info.get("derivatives", ""),
                                "ipopt_own_share": ipopt_own_share(res.info.get("timings_s", {}), res.time_solve_s)})
        return Run(faced=faced, answer=answer, desired=Run.desired_at(problem, res.t_s),
                   q_desired_rad=res.q_desired_rad)

    def _run_on_frames(self, problem, opts) -> Run:
        """The prescribed-motion transcription on the problem's own frames, certified on them: every frame a
        node, or ``collocation.intervals`` + 1 of them evenly spread where the problem has more."""
        from solvers.trajectory.frames_collocation import hermite_simpson_points, node_frames, solve_on_frames

        every = problem.frames().problems()
        if opts.scheme == "hermite_simpson":
            points = hermite_simpson_points(every.t_s, opts.intervals)
            if isinstance(points, str):
                raise ValueError(points)
        else:
            points = node_frames(every.n_frames, opts.intervals)
        fs = every.take(points)
        res = solve_on_frames(fs, opts)
        frames = fs.n_frames
        intervals = (frames - 1) // 2 if opts.scheme == "hermite_simpson" else frames - 1
        claim = Status.SOLVED if res.success else Status.FAILED
        answer = Answer(sigma_Ncm2=res.sigma_Ncm2, activation=res.activation, method_status=[claim] * frames,
                        iterations=np.full(frames, res.iterations),
                        time_frame_s=np.full(frames, res.time_solve_s / max(intervals, 1)),
                        time_setup_s=res.time_setup_s, time_solve_s=res.time_solve_s,
                        converged=bool(res.success), message="" if res.success else f"IPOPT: {res.status}",
                        extras={"constraint_violation_max": res.max_violation, "ipopt_status": res.status,
                                "mesh_intervals": intervals, "compile_s": 0.0,
                                "objective_value": res.info["objective"],
                                "derivatives": "casadi (CasADi's AD of the whole NLP: linear dynamics, "
                                               "elementwise rates; the nodes are the problem's frames)",
                                "ipopt_own_share": ipopt_own_share(res.info["timings_s"], res.time_solve_s)})
        return Run(faced=fs, answer=answer)


def ipopt_own_share(timings_s: dict, solve_s: float) -> float:
    """The share of ``solve_s`` outside the NLP's function evaluations (CasADi's ``t_wall_nlp_*``)."""
    functions = sum(v for key, v in timings_s.items() if key.startswith("nlp_"))
    return float(max(solve_s - functions, 0.0) / solve_s) if solve_s > 0 else float("nan")


METHODS = [CollocationMethod(2.0), CollocationMethod(3.0)]
