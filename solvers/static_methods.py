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
from problems.schema import within
from solvers.base import TOLERANCES, Tolerances
from solvers.kernels.nlp import NLP_BACKENDS, NLPSolver
from solvers.kernels.pinv import BACKENDS as PINV_BACKENDS
from solvers.kernels.pinv import PinvSolver
from solvers.kernels.qp import OWN_BACKENDS, QPSolver, backend_names
from solvers.method import PerFrameMethod


def _pinv(backend: str, settings) -> PinvSolver:
    """``settings.pinv``: the note's ξ = -0.01 N/cm², Z = 1000, saturation pass by default."""
    return PinvSolver(settings.pinv, backend=backend)


def _pinv_skip(problem, backend: str, mode: str) -> str | None:
    if problem.has_lower_bounds:
        return ("pinv cannot honour lower bounds other than 0: the note's method only removes "
                "negative stresses (this problem has lb != 0)")
    return None


def _pinv_tolerances(backend: str, settings) -> Tolerances:
    return replace(TOLERANCES, bound_Ncm2=max(TOLERANCES.bound_Ncm2, -float(settings.pinv.xi_Ncm2)))


def _qp_backends() -> dict:
    return {b: OWN_BACKENDS.get(b, f"{b} through qpsolvers (tight tolerances)") for b in backend_names()}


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


METHODS = [
    PerFrameMethod(name="pinv", description=PinvSolver.description, factory=_pinv,
                   backend_table=PINV_BACKENDS, settings_sections=("pinv",), skip_rule=_pinv_skip,
                   tolerance_rule=_pinv_tolerances, zero_lower_bounds_only=True),
    PerFrameMethod(name="qp_nonneg", factory=_qp(False), backend_table=_qp_backends,
                   description="exact QP: min sum s^2, A s = b, s >= lb (what the note's heuristic approximates)",
                   settings_sections=("reserve_weight",), same_kernel_as="qp_bounded"),
    PerFrameMethod(name="qp_bounded", factory=_qp(True), backend_table=_qp_backends,
                   description="exact QP: min sum s^2, A s = b, lb <= s <= ub (deliverable stress)",
                   settings_sections=("reserve_weight",)),
    PerFrameMethod(name="nlp_p3", factory=lambda backend, settings: NLPSolver(p=3.0, backend=backend),
                   backend_table=NLP_BACKENDS,
                   description="exact min sum s^3, A s = b, lb <= s <= ub (Crowninshield-Brand p = 3)"),
    PerFrameMethod(name="nlp_p", factory=_nlp_p, backend_table=NLP_BACKENDS, settings_sections=("criterion",),
                   description="exact min sum |s|^p, A s = b, lb <= s <= ub, p = criterion.p (default 3; sweeps)"),
]
