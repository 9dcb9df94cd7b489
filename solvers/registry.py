"""Named per-frame solvers and their backends: one place the harness and the CLI look up."""

from __future__ import annotations

from solvers.nlp import NLP_BACKENDS, NLPSolver
from solvers.pinv import PinvSolver
from solvers.qp import OWN_BACKENDS, QPSolver, UnknownBackendError, backend_names

SOLVER_DESCRIPTIONS = {
    "pinv": PinvSolver.description,
    "qp_nonneg": "exact QP: min sum s^2, A s = b, s >= 0 (what the note's heuristic approximates)",
    "qp_bounded": "exact QP: min sum s^2, A s = b, 0 <= s <= ub (deliverable stress)",
    "nlp_p3": "exact min sum s^3, A s = b, 0 <= s <= ub (Crowninshield-Brand p = 3)",
    "opensim_so": "OpenSim 4.6 Static Optimization (sum a^2) on our exported model (optional extra)",
    "moco_inverse": "OpenSim Moco MocoInverse (DeGrooteFregly2016 muscles, finite differences; optional extra)",
    "opensim_cmc": "OpenSim Computed Muscle Control (rigid-tendon DGF muscles, 1 N m reserves; optional extra)",
    "dc_p2": "direct collocation, whole motion: min integral sum s^2 + tracking (CasADi + IPOPT)",
    "dc_p3": "direct collocation, whole motion: min integral sum s^3 + tracking (CasADi + IPOPT)",
}


class UnknownSolverError(ValueError):
    pass


def solver_names() -> tuple[str, ...]:
    return tuple(SOLVER_DESCRIPTIONS)


def backends_for(solver: str) -> list[str]:
    """Valid backends of a solver (``pinv`` has one, named ``numpy``)."""
    if solver == "pinv":
        from solvers.pinv import BACKENDS

        return list(BACKENDS)
    if solver in ("qp_nonneg", "qp_bounded"):
        return backend_names()
    if solver == "nlp_p3":
        return list(NLP_BACKENDS)
    if solver == "opensim_so":
        return ["physiology_off", "physiology_on"]
    if solver == "moco_inverse":
        return ["degroote_fregly"]
    if solver == "opensim_cmc":
        return ["degroote_fregly"]
    if solver in ("dc_p2", "dc_p3"):
        from solvers.collocation import SCHEMES

        return list(SCHEMES)
    raise UnknownSolverError(f"unknown solver '{solver}' (valid: {', '.join(solver_names())})")


def backend_description(solver: str, backend: str) -> str:
    if solver == "pinv":
        from solvers.pinv import BACKENDS

        return BACKENDS[backend]
    if solver == "nlp_p3":
        return NLP_BACKENDS[backend]
    if solver in ("dc_p2", "dc_p3"):
        return f"{backend} transcription"
    if solver == "opensim_cmc":
        return "DeGrooteFregly2016 muscles, rigid tendon, no passive force, fast target, 10 ms window"
    if solver == "moco_inverse":
        return "rigid tendon, no passive fibre force, 1 N m reserves, mesh from the settings"
    if solver == "opensim_so":
        return {"physiology_off": "PathActuators, F = a F_max (same criterion as qp_nonneg)",
                "physiology_on": "Thelen2003 muscles, F = a F_max f_L f_V cos(alpha)"}[backend]
    return OWN_BACKENDS.get(backend, f"{backend} through qpsolvers (tight tolerances)")


def make_solver(name: str, backend: str | None = None, **settings):
    """A fresh solver object; unknown names and backends raise errors listing the valid ones."""
    valid = backends_for(name)
    if name in ("dc_p2", "dc_p3"):
        raise UnknownSolverError(f"{name} is a whole-trajectory method: run it with mode 'trajectory'")
    backend = backend or valid[0]
    if backend not in valid:
        raise UnknownBackendError(f"unknown backend '{backend}' for {name} (valid: {', '.join(valid)})")
    if name == "pinv":
        return PinvSolver(backend=backend, **settings)
    if name in ("qp_nonneg", "qp_bounded"):
        return QPSolver(bounded=(name == "qp_bounded"), backend=backend, **settings)
    return NLPSolver(p=3.0, backend=backend, **settings)
