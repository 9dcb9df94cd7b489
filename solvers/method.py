"""The one contract every method of the benchmark meets, and the one result it returns.

A *method* (``pinv``, ``qp_bounded``, ``dc_p2``, ``opensim_so``, ...) has backends and modes
and turns a problem into a :class:`Run`: the frames it faced (enough to rebuild them), its
stresses, its own per-frame claim, iterations and times.  Whether a frame is *solved* is not
the method's to say: the harness certifies every frame of every Run in one place
(``bench.harness.scoring``), against the frames in the Run, with the method's :class:`Tolerances`.

A per-frame solver (``setup``, ``solve_frame``, ``solve_frames``; :mod:`solvers.base`) becomes
a method through :class:`PerFrameMethod`, whose two adapters run it open loop (batched, on
the desired frames) and in the tracking loop (frames built at the simulated state).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from problems.frames import Frames
from solvers.base import TOLERANCES, Status, Tolerances

MODES = ("open_loop", "tracking", "trajectory")


@dataclass(frozen=True, kw_only=True)
class Answer:
    """What a method answered on F frames (m muscles and k declared actuators per frame).

    ``extras`` is the one free dict: an entry that is an array whose first axis has F entries
    is a per-frame quantity (stored with the run, e.g. pinv's ``eliminated``/``saturated``
    counts, a relaxing option's ``reserves_rad_s2``, CMC's ``reserves_Nm``); any other entry is
    a summary column the method declares (``extra_columns``).  ``extras['passive_Ncm2']`` (F, m): what
    the muscles exert whatever their activation (a tendon force at activation 0, left out of sigma and of
    b): their force is (sigma + it) x pcsa (the joint loads use it).
    """

    sigma_Ncm2: np.ndarray  # (F, m + k), NaN where the method gave no answer
    activation: np.ndarray  # (F, m + k)
    method_status: list  # the method's own claim per frame (Status)
    iterations: np.ndarray  # (F,)
    time_frame_s: np.ndarray  # (F,)
    time_setup_s: float = 0.0
    time_solve_s: float = 0.0
    messages: list = field(default_factory=list)  # per frame, "" where nothing to say
    #: Where the method solves the frames with bounds of its own (qp_nonneg: ub = inf), those
    #: bounds ((F, m + k) each): it is certified and scored on them.  None: the frames' own.
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    #: Whole-trajectory methods: whether the method's own solve of the whole motion converged
    #: (IPOPT's status).  Each node can meet its own dynamics while the trajectory is not a
    #: solution of the method's problem; such a row is "unconverged", never "ok".
    converged: bool | None = None
    message: str = ""
    extras: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.sigma_Ncm2.shape[0])

    def per_frame(self) -> dict[str, np.ndarray]:
        """The per-frame entries of ``extras``."""
        n = self.n_frames
        return {k: v for k, v in self.extras.items()
                if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == n}

    def summary(self) -> dict:
        """The summary-column entries of ``extras``."""
        per = self.per_frame()
        return {k: v for k, v in self.extras.items() if k not in per}

    def reserves(self) -> tuple[np.ndarray, str] | None:
        """What a relaxing option or the method's own reserves supplied (F, j) and its unit
        ("rad_s2", "Nm"), from ``extras['reserves_<unit>']``; None when there is none."""
        for k, v in self.per_frame().items():
            if k.startswith("reserves_"):
                return v, k[len("reserves_"):]
        return None


@dataclass(frozen=True, kw_only=True)
class Run:
    """What one case produced: the frame problems it faced and the method's answer on them.

    ``faced`` (:class:`~problems.frames.Frames`): the frames the method is certified
    against, with the states they were built at.  ``desired`` (optional): the problem's own
    desired frames at the same times, for rows whose frames are not those (OpenSim rows,
    collocation), so that a row is also scored against the motion that was asked for (its
    static optimum, the gap to it, |qd - qd_d|, |qdd - qdd_d|): ``Run.desired_at`` builds it.
    ``q_desired_rad`` (F, n): the trajectory a tracking or trajectory row followed.
    """

    faced: Frames
    answer: Answer
    desired: Frames | None = None
    q_desired_rad: np.ndarray | None = None
    #: Set by the harness (``bench.harness.runs.plan``): which parts the problem rebuilds exactly, so
    #: that the stored run leaves them out.
    rebuildable: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return self.faced.n_frames

    @property
    def n_muscles(self) -> int:
        return self.faced.n_muscles

    @property
    def lb(self) -> np.ndarray:
        """The lower bounds the row is certified on (the method's own where it has them)."""
        return self.faced.lb if self.answer.bounds is None else self.answer.bounds[0]

    @property
    def ub(self) -> np.ndarray:
        """The upper bounds the row is certified on (the method's own where it has them)."""
        return self.faced.ub if self.answer.bounds is None else self.answer.bounds[1]

    @staticmethod
    def desired_at(problem, t_s: np.ndarray) -> Frames:
        """The problem's desired frames at the motion samples nearest to ``t_s``."""
        fs = problem.frames()
        idx = np.clip(np.searchsorted(fs.t_s, t_s - 1e-9), 0, fs.n_frames - 1)
        return fs.take(idx)

    @property
    def actuator_force(self) -> np.ndarray | None:
        """Actuator torques (N m) and forces (N) (F, k) (``units``), or None when the problem
        declares none."""
        if not self.faced.actuators:
            return None
        return self.answer.sigma_Ncm2[:, self.n_muscles:] * self.faced.actuator_force_per_unit

    @property
    def units(self) -> tuple[str, ...]:
        return self.faced.actuator_units or ("Nm",) * len(self.faced.actuators)

    @property
    def error_deg(self) -> np.ndarray | None:
        """Tracking error (F, n) in degrees where the row has a desired trajectory."""
        if self.q_desired_rad is None:
            return None
        return np.degrees(self.faced.q_rad - self.q_desired_rad)


#: Columns of methods that solve the whole motion with IPOPT (collocation, MocoInverse).
IPOPT_COLUMNS = {"ipopt_status": "IPOPT's return status of the whole-motion solve",
                 "mesh_intervals": "mesh intervals of the transcription",
                 "tendon": "the muscles' tendons as the row solved them: rigid, or compliant (DeGrooteFregly2016 "
                           "muscles in Moco's implicit form, certified at the row's own fibre states)"}


@runtime_checkable
class Method(Protocol):
    """Everything the harness knows about a method."""

    name: str
    description: str
    backends: Mapping[str, str]  # backend name -> one-line description
    modes: tuple[str, ...]
    #: Modes whose answer comes from the problem's own frame problems (``problem.frames()``):
    #: they honour what a problem declares at the frame level (actuators, strength_scale); the
    #: harness skips the other modes, with the reason, on problems that declare such things.
    frame_modes: tuple[str, ...]
    #: Modes that run on problems from OpenSim files (no model of ours to simulate): the frame
    #: modes (:class:`BaseMethod`'s default), or a method's own (OpenSim's tools: their modes).
    file_modes: tuple[str, ...]

    def unavailable(self, backend: str) -> str | None:
        """Why this backend cannot run on this machine (a package not installed: what to install), or None."""

    def requires(self, mode: str, backend: str) -> frozenset[str]:
        """What a problem must offer for this mode and backend to run on it (``problems.protocol.CAPABILITIES``);
        a mode outside ``file_modes`` also requires our equations, one outside ``frame_modes`` frames that are
        the model's own with its declared actuators in the model (the harness adds these)."""

    def skip(self, problem, backend: str, mode: str) -> str | None:
        """What else in the problem's data refuses this case (a check of the frames no capability states),
        or None.  The harness asks it last, in its one rule (``bench.harness.cases.skip_reason``)."""

    def tolerances(self, backend: str, settings) -> Tolerances:
        """The certificate's tolerances for this method (documented where they differ)."""

    def time_limit_s(self, settings) -> float | None:
        """This method's own time limit per case (s), or None: the harness's ``case_time_limit_s``."""

    #: The settings sections this method declares (name -> its dataclass, each default stated there): the
    #: harness's Settings holds one of each registered method's (``--set <section>.<entry>``, sweeps, case ids).
    sections: Mapping[str, type]
    #: Backends that solve another problem than the method's first one (muscle physiology, another
    #: transcription): plotted beside the first.
    distinct_backends: tuple[str, ...]
    #: Its stresses leave out what the muscles exert whatever their activation; its runs carry that force in
    #: ``extras['passive_Ncm2']`` (a run stored without it cannot give joint loads).
    stress_excludes_passive: bool

    def kernels(self, backend: str) -> tuple:
        """The compiled kernels this backend needs (``solvers.kernels.precompile.Kernel``): the harness
        compiles them before its first case, announced and timed, never inside a case's time."""

    def exact_criterion_p(self, backend: str, settings) -> float | None:
        """The exponent p of the criterion sum |s|^p this backend minimises exactly on the frames' own
        bounds (its KKT point is checked: metric ``kkt``), or None."""

    def headline_criterion(self, backend: str) -> str:
        """The criterion its rows' headline gap (``gap_headline_pct``) is taken in: "p2" (C_2, the default)
        or "activation_p2" (the activation criterion, for a method that minimises activations)."""

    def check(self, backend: str, mode: str, settings) -> None:
        """Refuse settings this method cannot run with (raise UsageError naming the setting),
        before anything runs."""

    def parameters(self, backend: str, mode: str, settings) -> dict:
        """The settings that change this method's answer (part of the case's identity)."""

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        """Solve; failures of single frames are values in the Run, not exceptions.  ``workdir``: this
        case's own folder for any files the method writes (``<out>/opensim/<case slug>``, not yet made;
        the harness packs it into ``<workdir>.tar.xz`` after the run); nothing is written elsewhere."""


class BaseMethod:
    """Defaults for the optional parts of :class:`Method`."""

    name = ""
    description = ""
    backends: Mapping[str, str] = {}
    modes: tuple[str, ...] = ()
    frame_modes: tuple[str, ...] = ()
    settings_sections: tuple[str, ...] = ()  # sections of the settings this method reads
    #: its case is one single-threaded program whose time is its own (OpenSim's SO and CMC, our collocation's
    #: IPOPT): on a machine with two CPUs the harness runs such cases in a lane beside ours
    #: (bench.harness.run.lanes), not one at a time with the per-frame methods
    runs_beside = False
    #: its solver takes every CPU (MocoInverse's): with two lanes its case runs alone, the other lane paused
    takes_every_cpu = False

    @property
    def file_modes(self) -> tuple[str, ...]:
        """The frame modes, unless a method names its own (a class attribute)."""
        return self.frame_modes

    #: Summary columns this method reports itself (``Run.extras``): name -> description with unit
    extra_columns: Mapping[str, str] = {}
    sections: Mapping[str, type] = {}
    distinct_backends: tuple[str, ...] = ()
    stress_excludes_passive = False

    def kernels(self, backend: str) -> tuple:
        return ()

    def requires(self, mode: str, backend: str) -> frozenset[str]:
        return frozenset()

    def unavailable(self, backend: str) -> str | None:
        return None

    def exact_criterion_p(self, backend: str, settings) -> float | None:
        return None

    def skip(self, problem, backend: str, mode: str) -> str | None:
        return None

    def tolerances(self, backend: str, settings) -> Tolerances:
        return TOLERANCES

    def time_limit_s(self, settings) -> float | None:
        return None

    def headline_criterion(self, backend: str) -> str:
        return "p2"

    def check(self, backend: str, mode: str, settings) -> None:
        return None

    def parameters(self, backend: str, mode: str, settings) -> dict:
        return {s: settings.section(s) for s in self.settings_sections}

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        raise NotImplementedError


def _per_frame_extras(info, n: int) -> dict[str, np.ndarray]:
    """A per-frame solver's counts and reserves (``Solution.info``) as Answer extras (F entries;
    frames past ``len(info)`` count 0, reserves NaN)."""
    info = list(info) + [{} for _ in range(n - len(info))]
    out = {k: np.array([len(i.get(k, [])) for i in info], dtype=float) for k in ("eliminated", "saturated")}
    rows = [i.get("reserve_rad_s2") for i in info]
    if any(r is not None for r in rows):
        width = len(next(r for r in rows if r is not None))
        out["reserves_rad_s2"] = np.array([r if r is not None else [np.nan] * width for r in rows], dtype=float)
    return out


def solved_bounds(solver, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounds of the problem a per-frame solver solves where it relaxes the frames' own
    (optional ``problem_bounds(lb, ub)``, e.g. ``qp_nonneg`` drops ub); None: the frames' own."""
    relax = getattr(solver, "problem_bounds", None)
    return relax(lb, ub) if relax else None


def run_open_loop(solver, frames) -> Run:
    """Adapter 1: a per-frame solver on a problem's desired frames (batched), declared
    actuators included (columns after the muscles')."""
    from problems.arm.muscles import activation_from_stress

    t0 = time.perf_counter()
    solver.setup(*frames.A.shape[1:])
    setup_s = time.perf_counter() - t0
    sol = solver.solve_frames(frames.A, frames.b, frames.lb, frames.ub)
    sigma = np.asarray(sol.sigma_Ncm2, dtype=float)
    answer = Answer(sigma_Ncm2=sigma, activation=activation_from_stress(sigma, frames.ub),
                    method_status=list(sol.status), iterations=np.asarray(sol.iterations),
                    time_frame_s=np.asarray(sol.time_frame_s), time_setup_s=setup_s,
                    time_solve_s=sol.time_solve_s, messages=list(sol.messages),
                    bounds=solved_bounds(solver, frames.lb, frames.ub),
                    message="; ".join([m for m in sol.messages if m][:3]),
                    extras=_per_frame_extras(sol.info, frames.n_frames))
    return Run(faced=frames.problems(), answer=answer)


def run_tracking(solver, problem, tracking_settings) -> Run:
    """Adapter 2: a per-frame solver driving the forward simulation (frames at the simulated
    state; see :mod:`solvers.trajectory.tracking`)."""
    from solvers.trajectory.tracking import track

    data = problem.model.data
    t0 = time.perf_counter()
    solver.setup(data.n_dof, data.n_muscles)
    setup_s = time.perf_counter() - t0
    res = track(problem.model, problem.motion, solver, tracking_settings)
    status = [s if k < res.frames_done else Status.FAILED for k, s in enumerate(res.status)]
    shown = [m for m in res.messages[: res.frames_done + 1] if m and m != "not reached"]
    reached = res.frames_done
    motion = problem.motion
    faced = Frames(t_s=res.t_s, q_rad=res.q_rad, qd_rad_s=res.qd_rad_s, qdd_rad_s2=res.qdd_target_rad_s2,
                   f_hand_N=motion.f_hand_N, A=res.A, b=res.b, lb=res.lb, ub=res.ub)
    extras = _per_frame_extras(res.info[:reached], res.t_s.size)
    if not reached:
        extras.pop("reserves_rad_s2", None)
    answer = Answer(sigma_Ncm2=res.sigma_Ncm2, activation=res.activation, method_status=status,
                    iterations=res.iterations, time_frame_s=res.time_frame_s, time_setup_s=setup_s,
                    time_solve_s=res.time_total_s, messages=list(res.messages),
                    bounds=solved_bounds(solver, res.lb, res.ub), message="; ".join(shown[:3]), extras=extras)
    return Run(faced=faced, answer=answer, q_desired_rad=motion.q_rad)


@dataclass(kw_only=True, eq=False)
class PerFrameMethod(BaseMethod):
    """Lifts a per-frame solver to a :class:`Method` (modes ``open_loop`` and ``tracking``).

    ``factory(backend, settings)`` returns a fresh solver object; ``backends`` maps backend
    names to descriptions (a callable is evaluated when first asked, for optional packages).
    """

    name: str
    description: str
    factory: Callable[[str, Any], Any]
    backend_table: Mapping[str, str] | Callable[[], Mapping[str, str]]
    modes: tuple[str, ...] = ("open_loop", "tracking")
    frame_modes: tuple[str, ...] = ("open_loop",)
    settings_sections: tuple[str, ...] = ()
    tolerance_rule: Callable[[str, Any], Tolerances] | None = None
    #: Another method whose solver code this one runs (with other bounds): speed checks time it once.
    same_kernel_as: str | None = None
    #: What a problem must offer (``problems.protocol.CAPABILITIES``), every mode and backend: e.g. the note's
    #: pinv, which only removes negative stresses, requires lower bounds 0.
    required: frozenset[str] = frozenset()
    #: backend -> why it cannot run here (a package not installed), or None: ``unavailable``
    availability: Callable[[str], str | None] | None = None
    sections: Mapping[str, type] = field(default_factory=dict)
    #: backend -> the compiled kernels it needs (``solvers.kernels.precompile.Kernel``)
    kernel_table: Mapping[str, tuple] = field(default_factory=dict)
    #: the exponent of the criterion it minimises exactly (every backend), a function of the settings
    #: (``nlp_p``: its ``criterion.p``), or None
    exact_p: float | Callable[[Any], float] | None = None

    @property
    def backends(self) -> Mapping[str, str]:  # type: ignore[override]
        table = self.backend_table
        return table() if callable(table) else table

    def requires(self, mode: str, backend: str) -> frozenset[str]:
        return frozenset(self.required)

    def unavailable(self, backend: str) -> str | None:
        return self.availability(backend) if self.availability else None

    def tolerances(self, backend: str, settings) -> Tolerances:
        return self.tolerance_rule(backend, settings) if self.tolerance_rule else TOLERANCES

    def parameters(self, backend: str, mode: str, settings) -> dict:
        out = {s: settings.section(s) for s in self.settings_sections}
        if mode == "tracking":
            out["tracking"] = settings.section("tracking")
        return out

    def make(self, backend: str, settings):
        return self.factory(backend, settings)

    def kernels(self, backend: str) -> tuple:
        return tuple(self.kernel_table.get(backend, ()))

    def exact_criterion_p(self, backend: str, settings) -> float | None:
        p = self.exact_p
        return float(p(settings)) if callable(p) else (None if p is None else float(p))

    def check(self, backend: str, mode: str, settings) -> None:
        """Building the solver runs its own checks of the settings (Z, xi, reserve weight)."""
        self.make(backend, settings)  # the tracking section checked itself when it was made

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        solver = self.make(backend, settings)
        if mode == "open_loop":
            return run_open_loop(solver, problem.frames())
        if mode == "tracking":
            return run_tracking(solver, problem, settings.tracking)
        raise ValueError(f"{self.name}: unknown mode '{mode}' (valid: {', '.join(self.modes)})")
