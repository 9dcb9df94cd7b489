"""``dc_p2``, ``dc_p3``: direct collocation over the whole motion as Methods (mode
``trajectory``).  On our own models (the built-in arm, a model file of ours) the skeleton's equations are
in the NLP (:mod:`solvers.trajectory.collocation`) and the row is certified at the mesh nodes against the
frames at its own node states; on a problem from OpenSim files the motion is prescribed, the nodes are the
problem's frames and the row is certified on those very frames (:mod:`solvers.trajectory.frames_collocation`)."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from problems.protocol import EQUATIONS, FRAMES_AT, OPENSIM_FILES, capabilities
from solvers.base import Status
from solvers.method import IPOPT_COLUMNS, Answer, BaseMethod, Run
from solvers.trajectory.collocation_settings import CollocationSettings


class CollocationMethod(BaseMethod):
    modes = ("trajectory",)
    #: on a problem from OpenSim files: the motion prescribed, the nodes its frames
    file_modes = ("trajectory",)
    settings_sections = ("collocation",)
    sections = {"collocation": CollocationSettings}
    distinct_backends = ("hermite_simpson",)  # another transcription: plotted beside the trapezoidal rows
    #: IPOPT with sequential MUMPS and one BLAS thread (problems/__init__.py): one single-threaded program a
    #: case, whose solve time is its own; the harness runs it beside the per-frame methods' cases
    runs_beside = True
    extra_columns = {**IPOPT_COLUMNS,
                     "rigid_objective_value": "with compliant tendons: the objective of the same muscles with "
                                              "rigid tendons on the same points (collocation.compare_rigid_tendons; "
                                              "compare with objective_value less tendon_force_rate_term)",
                     "tendon_force_rate_term": "with compliant tendons: Moco's term for the tendon force's "
                                               "derivative in objective_value, w int sum (dF~t/dt)^2 dt",
                     "rigid_status": "IPOPT's status of that rigid-tendon solve",
                     "rigid_time_s": "its frames' build and solve time (s)",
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
        from solvers.trajectory.collocation_settings import SCHEMES

        return {s: f"{s} transcription" for s in SCHEMES}

    def skip(self, problem, backend: str, mode: str) -> str | None:
        if EQUATIONS not in capabilities(problem):  # no model of ours: the nodes are the problem's frames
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
        if EQUATIONS not in capabilities(problem):
            if opts.tendon == "compliant":
                return self._run_compliant(problem, opts, workdir)
            return self._run_on_frames(problem, opts)
        for key, value in (("objective", "stress"), ("tendon", "rigid")):  # (the arm's mesh is even, any mesh)
            if getattr(opts, key) != value:
                raise ValueError(f"collocation.{key} = {getattr(opts, key)!r} is for problems from OpenSim files; on "
                                 f"our own model it is {value!r}")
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

    @staticmethod
    def _point_frames(problem, opts):
        """The problem's frames at the transcription's points (``collocation.mesh``): its own frames, all of
        them (the points are then picked among them: :meth:`_points`), or, "even", frames built at an even mesh
        of ``collocation.intervals`` intervals over its span (with midpoints for Hermite-Simpson)."""
        every = problem.frames()
        if opts.mesh == "frames":
            return every
        if FRAMES_AT not in capabilities(problem):
            raise ValueError("collocation.mesh = 'even' builds frames at other times than the problem's: problems "
                             "from OpenSim files only")
        points = opts.intervals * (2 if opts.scheme == "hermite_simpson" else 1) + 1
        return problem.frames_at(np.linspace(float(every.t_s[0]), float(every.t_s[-1]), points))

    @staticmethod
    def _points(t_s: np.ndarray, opts) -> np.ndarray:
        """The frames that are the transcription's points: every frame, or ``collocation.intervals`` + 1
        of them evenly spread (trapezoidal); mesh points and midpoints that are frames (Hermite-Simpson)."""
        from solvers.trajectory.frames_collocation import hermite_simpson_points, node_frames

        if opts.mesh == "even":  # the frames are the mesh's points already
            return np.arange(t_s.size)
        if opts.scheme == "hermite_simpson":
            points = hermite_simpson_points(t_s, opts.intervals)
            if isinstance(points, str):
                raise ValueError(points)
            return points
        return node_frames(t_s.size, opts.intervals)

    def _run_on_frames(self, problem, opts) -> Run:
        """The prescribed-motion transcription on the problem's own frames, certified on them: every frame a
        node, or ``collocation.intervals`` + 1 of them evenly spread where the problem has more."""
        from solvers.trajectory.frames_collocation import solve_on_frames

        every = self._point_frames(problem, opts).problems()
        fs = every.take(self._points(every.t_s, opts))
        res = solve_on_frames(fs, opts)
        return self._answer(fs, res, opts)

    def _run_compliant(self, problem, opts, workdir: Path) -> Run:
        """With compliant tendons: the user's model with its muscles DeGrooteFregly2016 in Moco's implicit form
        (processed by OpenSim in the child process, passive fibre force off as MocoInverse's), its frames at
        the problem's own kinematics (static capacity: equilibrium at full activation, the tendon steady), and
        :func:`~solvers.trajectory.tendon_collocation.solve_compliant` on them; certified on the frames the
        answer faced (its own fibre states).  With ``collocation.compare_rigid_tendons`` the same muscles with
        rigid tendons are solved beside it on the same points and objective: both answers' tendon forces go
        to the row (``extras``: the tendon_compliance metric and figure compare them muscle by muscle)."""
        from problems.opensim import tool as opensim_tool
        from solvers.trajectory.frames_collocation import solve_on_frames
        from solvers.trajectory.tendon_collocation import MuscleTendon, solve_compliant

        source = problem.source if OPENSIM_FILES in capabilities(problem) else None
        if source is None or not opensim_tool.available():
            raise ValueError("collocation.tendon = 'compliant' needs a problem from OpenSim files and OpenSim "
                             "installed (the muscles become DeGrooteFregly2016 in OpenSim)")
        if source.min_control is not None:
            raise ValueError("collocation.tendon = 'compliant' runs on the model's own min_control (no --min-control)")
        every = self._point_frames(problem, opts)
        work = Path(workdir) / "compliant_tendons"
        work.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        raw, passive0, static, terms = _dgf_frames(source, every, work, "compliant")
        idx = self._points(static.t_s, opts)
        build_s = time.perf_counter() - t0
        res = solve_compliant(static.take(idx), passive0[idx], MuscleTendon.from_terms(terms).take(idx),
                              raw.pcsa_cm2, opts)
        res = replace(res, time_setup_s=res.time_setup_s + build_s)
        f_max = terms["max_isometric_force_N"]
        more = {"tendon": "compliant", "passive_Ncm2": res.info["passive_Ncm2"],
                "tendon_force_N": res.info["norm_tendon_force"] * f_max[None, :]}
        more["tendon_force_rate_term"] = res.info["tendon_force_rate_term"]
        if opts.compare_rigid_tendons:
            t1 = time.perf_counter()
            try:
                raw_r, passive_r, static_r, _ = _dgf_frames(source, every, work, "rigid")
                rigid = solve_on_frames(static_r.take(idx), replace(opts, tendon="rigid"))
            except Exception as exc:  # the comparison never costs the compliant row
                more["rigid_status"] = f"not run: {type(exc).__name__}: {str(exc).strip().splitlines()[0][:200]}"
            else:
                m = raw_r.n_muscles
                more.update({"rigid_tendon_force_N": (rigid.sigma_Ncm2[:, :m] + passive_r[idx])
                             * raw_r.pcsa_cm2[None, :], "rigid_objective_value": rigid.info["objective"],
                             "rigid_status": rigid.status, "rigid_time_s": time.perf_counter() - t1})
        return self._answer(res.info["faced"], res, opts, more)

    @staticmethod
    def _answer(fs, res, opts, more: dict | None = None) -> Run:
        """The row of a transcription on frames ``fs`` (the points), certified on them."""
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
                                "ipopt_own_share": ipopt_own_share(res.info["timings_s"], res.time_solve_s),
                                "tendon": opts.tendon, **(more or {})})
        return Run(faced=fs, answer=answer)


def _dgf_frames(source, every, work: Path, tendon: str):
    """The frames of ``source``'s model with its muscles DeGrooteFregly2016 (``tendon``: "rigid" or "compliant",
    passive fibre force off as MocoInverse's) at the kinematics of ``every``, built by OpenSim in the child
    process: (the frames with whole tendon forces in b, the muscles' stress at activation 0 (F, m), the frames
    as the static methods face them, the builder's terms)."""
    from problems.arm.model_data import load_model_data
    from problems.opensim import tool as opensim_tool
    from problems.opensim.problem import static_frames

    model, states, out = work / f"processed_{tendon}.osim", work / "states.npz", work / f"terms_{tendon}.npz"
    opensim_tool.run("dgf_model", "--model", str(source.model), "--tendon", tendon, "--passive", "0",
                     "--out", str(model))
    np.savez(states, t=every.t_s, q=every.q_rad, qd=every.qd_rad_s, qdd=every.qdd_rad_s2)
    args = ["frames", "--model", str(model), "--states", str(states), "--capacity", "tendon_force", "--out", str(out)]
    for flag, path in (("--external-loads", source.external_loads), ("--actuators", source.actuators)):
        if path is not None:
            args += [flag, str(path)]
    opensim_tool.run(*args)
    terms = dict(np.load(out))
    raw, passive0, static, _ = static_frames(terms, load_model_data().max_stress_Ncm2)
    return raw, passive0, static.problems(), terms


def ipopt_own_share(timings_s: dict, solve_s: float) -> float:
    """The share of ``solve_s`` outside the NLP's function evaluations (CasADi's ``t_wall_nlp_*``)."""
    functions = sum(v for key, v in timings_s.items() if key.startswith("nlp_"))
    return float(max(solve_s - functions, 0.0) / solve_s) if solve_s > 0 else float("nan")


METHODS = [CollocationMethod(2.0), CollocationMethod(3.0)]
