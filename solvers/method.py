"""The one contract every method of the benchmark meets, and the one result it returns.

A *method* (``pinv``, ``qp_bounded``, ``dc_p2``, ``opensim_so``, ...) has backends and modes
and turns a problem into a :class:`Run`: the frames it faced (enough to rebuild them), its
stresses, its own per-frame claim, iterations and times.  Whether a frame is *solved* is not
the method's to say: the harness certifies every frame of every Run in one place
(``bench.scoring``), against the frames in the Run, with the method's :class:`Tolerances`.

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

from solvers.base import TOLERANCES, Status, Tolerances

MODES = ("open_loop", "tracking", "trajectory")


@dataclass(frozen=True, kw_only=True)
class Run:
    """What one case produced (F frames faced, n DOF, m muscles).

    ``A, b, lb, ub`` are the frame problems the method faced and is certified against;
    ``t_s, q_rad, qd_rad_s, qdd_rad_s2, f_hand_N`` the states and target accelerations they
    were built from.  ``A_desired``/``b_desired`` (optional): the problem's own desired frames
    at the same times, for methods that differentiate the motion themselves (OpenSim), so that
    the residual on our frames is reported beside the certified one.
    """

    t_s: np.ndarray  # (F,)
    q_rad: np.ndarray  # (F, n) state the frame was built at
    qd_rad_s: np.ndarray  # (F, n)
    qdd_rad_s2: np.ndarray  # (F, n) target accelerations
    f_hand_N: np.ndarray  # (F, 3)
    A: np.ndarray  # (F, n, m) rad/s^2 per N/cm^2
    b: np.ndarray  # (F, n) rad/s^2
    lb: np.ndarray  # (F, m) N/cm^2
    ub: np.ndarray  # (F, m) N/cm^2
    sigma_Ncm2: np.ndarray  # (F, m), NaN where the method gave no answer
    activation: np.ndarray  # (F, m)
    method_status: list  # the method's own claim per frame (Status)
    iterations: np.ndarray  # (F,)
    time_frame_s: np.ndarray  # (F,)
    time_setup_s: float
    time_solve_s: float
    messages: list = field(default_factory=list)  # per frame, "" where nothing to say
    q_desired_rad: np.ndarray | None = None  # (F, n) for tracking and trajectory rows
    eliminated: np.ndarray | None = None  # (F,) pinv's serial eliminations
    saturated: np.ndarray | None = None  # (F,)
    reserves: np.ndarray | None = None  # (F, k) what a relaxing option (reserves) supplied
    reserve_unit: str = ""  # unit of ``reserves`` ("rad_s2", "Nm")
    A_desired: np.ndarray | None = None
    b_desired: np.ndarray | None = None
    #: With A_desired/b_desired: the desired frames' bounds and rates at the same times, so
    #: that a row is also scored against the motion that was asked for (its static optimum,
    #: the gap to it, |qd - qd_d|, |qdd - qdd_d|): ``Run.desired`` fills all of them.
    lb_desired: np.ndarray | None = None
    ub_desired: np.ndarray | None = None
    qd_desired_rad_s: np.ndarray | None = None
    qdd_desired_rad_s2: np.ndarray | None = None
    #: The problem's declared actuators: the last k columns of A, lb, ub and sigma_Ncm2 are
    #: theirs (``problems.actuators``); ``actuator_force_per_unit`` (k,) turns them into the
    #: actuator's force in ``actuator_units`` ("Nm" for torques, "N" for forces).
    actuators: tuple[str, ...] = ()
    actuator_force_per_unit: np.ndarray | None = None
    actuator_units: tuple[str, ...] = ()  # per actuator; empty: all "Nm"
    #: Names of the coordinates (n) and muscles (m) of the problem's model; empty: the built-in arm's.
    dofs: tuple[str, ...] = ()
    muscles: tuple[str, ...] = ()
    #: Whole-trajectory methods: whether the method's own solve of the whole motion converged
    #: (IPOPT's status).  Each node can meet its own dynamics while the trajectory is not a
    #: solution of the method's problem; such a row is "unconverged", never "ok".
    converged: bool | None = None
    message: str = ""
    extras: dict = field(default_factory=dict)  # method-specific summary columns
    #: Set by the harness (``bench.runs.plan``): which arrays the problem rebuilds exactly, so
    #: that the stored run leaves them out.
    rebuildable: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.t_s.shape[0])

    @staticmethod
    def desired(problem, t_s: np.ndarray) -> dict:
        """The problem's desired frames at the motion samples nearest to ``t_s`` (as keyword
        arguments of Run: A_desired, b_desired, lb_desired, ub_desired, qd/qdd_desired)."""
        fs = problem.frames()
        idx = np.clip(np.searchsorted(fs.t_s, t_s - 1e-9), 0, fs.n_frames - 1)
        return {"A_desired": fs.A[idx], "b_desired": fs.b[idx], "lb_desired": fs.lb[idx], "ub_desired": fs.ub[idx],
                "qd_desired_rad_s": fs.qd_rad_s[idx], "qdd_desired_rad_s2": fs.qdd_rad_s2[idx]}

    @property
    def n_muscles(self) -> int:
        return int(self.A.shape[2]) - len(self.actuators)

    @property
    def actuator_force(self) -> np.ndarray | None:
        """Actuator torques (N m) and forces (N) (F, k) (``units``), or None when the problem
        declares none."""
        if not self.actuators:
            return None
        return self.sigma_Ncm2[:, self.n_muscles:] * self.actuator_force_per_unit

    @property
    def units(self) -> tuple[str, ...]:
        return self.actuator_units or ("Nm",) * len(self.actuators)

    @property
    def error_deg(self) -> np.ndarray | None:
        """Tracking error (F, n) in degrees where the row has a desired trajectory."""
        if self.q_desired_rad is None:
            return None
        return np.degrees(self.q_rad - self.q_desired_rad)


#: Columns of methods that solve the whole motion with IPOPT (collocation, MocoInverse).
IPOPT_COLUMNS = {"ipopt_status": "IPOPT's return status of the whole-motion solve",
                 "mesh_intervals": "mesh intervals of the transcription"}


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

    def skip(self, problem, backend: str, mode: str) -> str | None:
        """Why this (problem, backend, mode) cannot run, or None."""

    def tolerances(self, backend: str, settings) -> Tolerances:
        """The certificate's tolerances for this method (documented where they differ)."""

    def check(self, backend: str, mode: str, settings) -> None:
        """Refuse settings this method cannot run with (raise UsageError naming the setting),
        before anything runs."""

    def parameters(self, backend: str, mode: str, settings) -> dict:
        """The settings that change this method's answer (part of the case's identity)."""

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        """Solve; failures of single frames are values in the Run, not exceptions."""


class BaseMethod:
    """Defaults for the optional parts of :class:`Method`."""

    name = ""
    description = ""
    backends: Mapping[str, str] = {}
    modes: tuple[str, ...] = ()
    frame_modes: tuple[str, ...] = ()
    settings_sections: tuple[str, ...] = ()  # sections of the settings this method reads
    #: Summary columns this method reports itself (``Run.extras``): name -> description with unit
    extra_columns: Mapping[str, str] = {}

    def skip(self, problem, backend: str, mode: str) -> str | None:
        return None

    def tolerances(self, backend: str, settings) -> Tolerances:
        return TOLERANCES

    def check(self, backend: str, mode: str, settings) -> None:
        return None

    def parameters(self, backend: str, mode: str, settings) -> dict:
        return {s: settings.section(s) for s in self.settings_sections}

    def run(self, problem, backend: str, mode: str, settings, workdir: Path) -> Run:
        raise NotImplementedError


def _counts(info, key: str) -> np.ndarray:
    return np.array([len(i.get(key, [])) for i in info], dtype=float)


def _reserves(info) -> np.ndarray | None:
    rows = [i.get("reserve_rad_s2") for i in info]
    if not any(r is not None for r in rows):
        return None
    width = len(next(r for r in rows if r is not None))
    return np.array([r if r is not None else [np.nan] * width for r in rows], dtype=float)


def solved_bounds(solver, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of the problem a per-frame solver solves: the frames' own, unless the
    solver relaxes them (optional ``problem_bounds(lb, ub)``, e.g. ``qp_nonneg`` drops ub)."""
    relax = getattr(solver, "problem_bounds", None)
    return relax(lb, ub) if relax else (lb, ub)


def run_open_loop(solver, frames) -> Run:
    """Adapter 1: a per-frame solver on a problem's desired frames (batched), declared
    actuators included (columns after the muscles')."""
    from problems.muscles import activation_from_stress

    t0 = time.perf_counter()
    solver.setup(*frames.A.shape[1:])
    setup_s = time.perf_counter() - t0
    sol = solver.solve_frames(frames.A, frames.b, frames.lb, frames.ub)
    sigma = np.asarray(sol.sigma_Ncm2, dtype=float)
    lb, ub = solved_bounds(solver, frames.lb, frames.ub)
    return Run(t_s=frames.t_s, q_rad=frames.q_rad, qd_rad_s=frames.qd_rad_s, qdd_rad_s2=frames.qdd_rad_s2,
               f_hand_N=frames.f_hand_N, A=frames.A, b=frames.b, lb=lb, ub=ub,
               sigma_Ncm2=sigma, activation=activation_from_stress(sigma, frames.ub),
               method_status=list(sol.status), iterations=np.asarray(sol.iterations),
               time_frame_s=np.asarray(sol.time_frame_s), time_setup_s=setup_s,
               time_solve_s=sol.time_solve_s, messages=list(sol.messages),
               eliminated=_counts(sol.info, "eliminated"), saturated=_counts(sol.info, "saturated"),
               reserves=_reserves(sol.info), reserve_unit="rad_s2",
               actuators=frames.actuators, actuator_force_per_unit=frames.actuator_force_per_unit,
               actuator_units=tuple(getattr(frames, "actuator_units", ())),
               dofs=tuple(getattr(frames, "dofs", ())), muscles=tuple(getattr(frames, "muscles", ())),
               message="; ".join([m for m in sol.messages if m][:3]))


def run_tracking(solver, problem, tracking_settings) -> Run:
    """Adapter 2: a per-frame solver driving the forward simulation (frames at the simulated
    state; see :mod:`solvers.tracking`)."""
    from solvers.tracking import track

    data = problem.model.data
    t0 = time.perf_counter()
    solver.setup(data.n_dof, data.n_muscles)
    setup_s = time.perf_counter() - t0
    res = track(problem.model, problem.motion, solver, tracking_settings)
    status = [s if k < res.frames_done else Status.FAILED for k, s in enumerate(res.status)]
    shown = [m for m in res.messages[: res.frames_done + 1] if m and m != "not reached"]
    reached = res.frames_done
    info = list(res.info[:reached]) + [{} for _ in range(res.t_s.size - reached)]
    motion = problem.motion
    lb, ub = solved_bounds(solver, res.lb, res.ub)
    return Run(t_s=res.t_s, q_rad=res.q_rad, qd_rad_s=res.qd_rad_s, qdd_rad_s2=res.qdd_target_rad_s2,
               f_hand_N=motion.f_hand_N, A=res.A, b=res.b, lb=lb, ub=ub,
               sigma_Ncm2=res.sigma_Ncm2, activation=res.activation, method_status=status,
               iterations=res.iterations, time_frame_s=res.time_frame_s, time_setup_s=setup_s,
               time_solve_s=res.time_total_s, messages=list(res.messages), q_desired_rad=motion.q_rad,
               eliminated=_counts(info, "eliminated"), saturated=_counts(info, "saturated"),
               reserves=_reserves(info[:reached]) if reached else None, reserve_unit="rad_s2",
               message="; ".join(shown[:3]))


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
    skip_rule: Callable[[Any, str, str], str | None] | None = None
    tolerance_rule: Callable[[str, Any], Tolerances] | None = None

    @property
    def backends(self) -> Mapping[str, str]:  # type: ignore[override]
        table = self.backend_table
        return table() if callable(table) else table

    def skip(self, problem, backend: str, mode: str) -> str | None:
        return self.skip_rule(problem, backend, mode) if self.skip_rule else None

    def tolerances(self, backend: str, settings) -> Tolerances:
        return self.tolerance_rule(backend, settings) if self.tolerance_rule else TOLERANCES

    def parameters(self, backend: str, mode: str, settings) -> dict:
        out = {s: settings.section(s) for s in self.settings_sections}
        if mode == "tracking":
            out["tracking"] = settings.section("tracking")
        return out

    def make(self, backend: str, settings):
        return self.factory(backend, settings)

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
