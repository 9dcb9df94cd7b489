"""The per-frame methods: the note's ``pinv``, the exact QPs and the p = 3 criterion.

Each is a per-frame solver lifted to a Method by :class:`solvers.method.PerFrameMethod`
(open loop and tracking).  Tolerances differ from the default in one documented place:
``pinv`` accepts stresses down to its ξ (the note's method stops eliminating at ξ), so its
bound tolerance is ``max(1e-6, -ξ)`` N/cm².
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from problems.errors import UsageError
from problems.protocol import FINITE_STRENGTH, ZERO_LOWER_BOUNDS
from problems.schema import within
from solvers.base import TOLERANCES, Tolerances
from solvers.kernels.nlp import NLP_BACKENDS, NLPSolver
from solvers.kernels.pinv import BACKENDS as PINV_BACKENDS
from solvers.kernels.pinv import PinvSettings, PinvSolver
from solvers.kernels.precompile import DUAL_NEWTON, PINV, PRIMAL_NEWTON
from solvers.kernels.qp import OWN_BACKENDS, QPSolver, backend_unavailable, known_backend_names
from solvers.method import Answer, BaseMethod, PerFrameMethod, Run


def _pinv(backend: str, settings) -> PinvSolver:
    """``settings.pinv``: the note's ξ = -0.01 N/cm², Z = 1000, saturation pass by default."""
    return PinvSolver(settings.pinv, backend=backend)


def _pinv_tolerances(backend: str, settings) -> Tolerances:
    return replace(TOLERANCES, bound_Ncm2=max(TOLERANCES.bound_Ncm2, -float(settings.pinv.xi_Ncm2)))


def _qp_backends() -> dict:
    """Every QP backend the suite knows: one not installed here is skipped, saying what to install."""
    return {b: OWN_BACKENDS.get(b, f"{b} through qpsolvers (tight tolerances)") for b in known_backend_names()}


def _qp(bounded: bool):
    def make(backend: str, settings) -> QPSolver:
        return QPSolver(bounded=bounded, backend=backend, reserve_weight=settings.reserve_weight)
    return make


@dataclass(frozen=True)
class CriterionSettings:
    """The harness's ``criterion`` section: the exponent of ``nlp_p`` (sweeps vary it)."""

    p: float = field(default=3.0, metadata=within(1.0, 100.0, low_open=True,
                                                  why="|x|^p overflows double precision beyond"))

    def __post_init__(self) -> None:
        p = self.p
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not np.isfinite(p) or not p > 1:
            raise UsageError(f"criterion.p must be a finite number > 1, got {p!r}")


def _nlp_p(backend: str, settings) -> NLPSolver:
    return NLPSolver(p=float(settings.criterion.p), backend=backend)


class SOCriterion(BaseMethod):
    """OpenSim Static Optimization's own criterion, solved exactly: min sum a^2 over every actuator, a a
    muscle's stress over its deliverable stress in the frame (its ub: with physiology on F / (F_max f_L f_V
    cos alpha), rigid tendon, as ``calcInextensibleTendonActiveFiberForce``; off, F / F_max) and another
    actuator's control (F / optimal force: its variable over sigma_max), subject to A sigma = b and the
    frame's bounds (SO's, activation floor included).  The exact dual Newton with per-column weights
    w = 1/u^2 (a change of variables, :func:`solvers.kernels.dual_newton.solve_dual`)."""

    name = "so_criterion"
    description = ("exact min sum a^2 (SO's criterion: a = sigma / deliverable stress, an actuator's control), "
                   "A s = b, lb <= s <= ub")
    backends = {"dual_newton": "the compiled dual Newton with per-column weights 1/u^2"}
    modes = ("open_loop",)
    frame_modes = ("open_loop",)

    def headline_criterion(self, backend: str) -> str:
        return "activation_p2"

    @staticmethod
    def scale(frames) -> np.ndarray:
        """u (F, m + k): a muscle's deliverable stress in the frame, an actuator's sigma_max."""
        from problems.arm.model_data import load_model_data

        m = frames.n_muscles
        u = np.asarray(frames.ub, dtype=float).copy()
        u[:, m:] = load_model_data().max_stress_Ncm2
        return u

    def requires(self, mode: str, backend: str) -> frozenset[str]:
        return frozenset({FINITE_STRENGTH})  # SO's criterion: the deliverable stress is its activation's scale

    def run(self, problem, backend: str, mode: str, settings, workdir) -> Run:
        import time

        from problems.arm.muscles import activation_from_stress
        from solvers.base import Status
        from solvers.kernels.dual_newton import solve_dual
        from solvers.kernels.dual_newton_compiled import warm_up

        frames = problem.frames()
        t0 = time.perf_counter()
        warm_up(frames.A.shape[1], frames.A.shape[2], 2.0)
        u = self.scale(frames)
        setup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        sigma, _, iters, conv = solve_dual(frames.A, frames.b, frames.ub, p=2.0, lb=frames.lb, weights=1.0 / u ** 2)
        solve_s = time.perf_counter() - t0
        n = frames.n_frames
        sigma = np.where(conv[:, None], sigma, np.nan)
        activation = activation_from_stress(sigma, frames.ub)
        activation[:, frames.n_muscles:] = sigma[:, frames.n_muscles:] / u[:, frames.n_muscles:]
        answer = Answer(sigma_Ncm2=sigma, activation=activation,
                        method_status=[Status.SOLVED if c else Status.FAILED for c in conv],
                        iterations=np.asarray(iters), time_frame_s=np.full(n, solve_s / max(n, 1)),
                        time_setup_s=setup_s, time_solve_s=solve_s)
        return Run(faced=frames.problems(), answer=answer)


#: The compiled kernels each backend needs, compiled by the harness before its first case.
_DUAL = {"dual_newton": (DUAL_NEWTON,)}
_DUAL_PRIMAL = {"dual_newton": (DUAL_NEWTON, PRIMAL_NEWTON)}

METHODS = [
    PerFrameMethod(name="pinv", description=PinvSolver.description, factory=_pinv,
                   backend_table=PINV_BACKENDS, settings_sections=("pinv",), sections={"pinv": PinvSettings},
                   kernel_table={"numba": (PINV,)}, tolerance_rule=_pinv_tolerances,
                   required=frozenset({ZERO_LOWER_BOUNDS})),  # the note's method only removes negative stresses
    PerFrameMethod(name="qp_nonneg", factory=_qp(False), backend_table=_qp_backends,
                   description="exact QP: min sum s^2, A s = b, s >= lb (what the note's heuristic approximates)",
                   settings_sections=("reserve_weight",), same_kernel_as="qp_bounded", kernel_table=_DUAL,
                   availability=backend_unavailable),
    PerFrameMethod(name="qp_bounded", factory=_qp(True), backend_table=_qp_backends,
                   description="exact QP: min sum s^2, A s = b, lb <= s <= ub (deliverable stress)",
                   settings_sections=("reserve_weight",), kernel_table=_DUAL, exact_p=2.0,
                   availability=backend_unavailable),
    PerFrameMethod(name="nlp_p3", factory=lambda backend, settings: NLPSolver(p=3.0, backend=backend),
                   backend_table=NLP_BACKENDS, kernel_table=_DUAL_PRIMAL, exact_p=3.0,
                   description="exact min sum s^3, A s = b, lb <= s <= ub (Crowninshield-Brand p = 3)"),
    PerFrameMethod(name="nlp_p", factory=_nlp_p, backend_table=NLP_BACKENDS, settings_sections=("criterion",),
                   sections={"criterion": CriterionSettings}, kernel_table=_DUAL_PRIMAL,
                   exact_p=lambda settings: float(settings.criterion.p),
                   description="exact min sum |s|^p, A s = b, lb <= s <= ub, p = criterion.p (default 3; sweeps)"),
    SOCriterion(),
]
