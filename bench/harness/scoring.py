"""One certificate and one scoring code for every case, on the frames it faced.

* **Certificate** (the one meaning of *solved*): a frame is solved when the stresses are
  finite, ``||A sigma - b||_inf <= residual_rel * max(1, ||b||_inf)`` and the bound violation
  is at most ``bound_Ncm2``, with the method's tolerances (``Method.tolerances``; the default
  1e-6, 1e-6 N/cm^2; pinv accepts stresses down to its ξ).  The method's own claim is kept
  in its own column (``method_status``) and counted (``frames_method_solved``).
* ``cost_p`` of eq. (1): ``C_p = (sum_j |sigma_j|^p)^(1/p)`` per frame (N/cm^2; every column,
  declared actuators included), averaged over the solved frames; ``gap_p_pct = 100 (mean C_p -
  mean C_p*) / mean C_p*`` against the exact optimum ``C_p*`` on the same frames of the problem
  in the Run (lb <= sigma <= ub; a method that relaxes a bound, as qp_nonneg, says so in its Run).
* active muscles: muscle stress above its lower bound by more than the threshold in the
  settings (default 1 % of the model data's sigma_max, 31.39 N/cm^2; the bound is 0 on the
  built-in problems, min_control times sigma_max on OpenSim models); declared actuators are
  reported in N m (or N) in their own columns.
* tracking error per DOF (deg): RMS and max over frames, where there is a trajectory.

Each of these is a registered metric in :mod:`bench.harness.metrics`, which declares every summary
column (with its unit) once; :func:`score` runs them all on the certificate's verdict.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pandas as pd

from bench.harness.metrics import Scoring, check_row, criterion, metrics
from solvers.base import TOLERANCES, Status, Tolerances, certify
from solvers.kernels.dual_newton import solve_dual
from solvers.method import Run

#: Cases that share frames share their optimum: keyed by the frames' content (a hash of A, b,
#: lb, ub) and p, so that runs that come back from worker processes as new arrays still hit.
_OPTIMA: dict[tuple[str, float, float], np.ndarray] = {}


def _content_key(*arrays: np.ndarray) -> str:
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=float)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _optimum(key, A, b, lb, ub, p: float, muscles: int | None = None) -> np.ndarray:
    """The exact optimum's criterion C_p per frame of these frame problems (NaN where not
    computable), cached by ``key`` (the frames' content); with ``muscles`` (the first that many
    variables), (F, 2): C_p of the whole optimum and of its muscles' part alone."""
    hit = _OPTIMA.get(key)
    if hit is None:
        ok = np.isfinite(A).all(axis=(1, 2)) & np.isfinite(b).all(axis=1) & ~np.isnan(ub).any(axis=1)
        hit = np.full((A.shape[0], A.shape[2] + 1), np.nan)  # the optimum itself, then its C_p
        if ok.any():
            x, _, _, conv = solve_dual(A[ok], b[ok], ub[ok], p=p, lb=lb[ok])
            x[~conv] = np.nan
            hit[ok, :-1] = x
            hit[ok, -1] = np.where(conv, criterion(x, p), np.nan)
        if len(_OPTIMA) > 64:
            _OPTIMA.clear()
        _OPTIMA[key] = hit
    if muscles is None:
        return hit[:, -1].copy()
    return np.stack([hit[:, -1], criterion(hit[:, :muscles], p)], axis=1)


def exact_optimum(run: Run, p: float, relax_Ncm2: float = 0.0) -> np.ndarray:
    """The exact optimum's criterion on the run's frames (its lb, ub, each widened by
    ``relax_Ncm2``: the problem a certificate with that bound tolerance accepts answers of; NaN
    where not computable)."""
    key = (_content_key(run.faced.A, run.faced.b, run.lb, run.ub), float(p), float(relax_Ncm2))
    return _optimum(key, run.faced.A, run.faced.b, run.lb - relax_Ncm2, run.ub + relax_Ncm2, p)


def exact_optimum_parts(run: Run, p: float, relax_Ncm2: float = 0.0) -> np.ndarray:
    """(F, 2): :func:`exact_optimum` and the criterion of that optimum's muscles alone (its actuators' part
    left out: on a gait model the pelvis residuals can be most of the whole)."""
    key = (_content_key(run.faced.A, run.faced.b, run.lb, run.ub), float(p), float(relax_Ncm2))
    return _optimum(key, run.faced.A, run.faced.b, run.lb - relax_Ncm2, run.ub + relax_Ncm2, p,
                    muscles=run.n_muscles)


def activation_optimum(run: Run, u: np.ndarray) -> np.ndarray:
    """The exact optimum of (sum (sigma/u)^2)^(1/2) on the run's frames and bounds (per frame; NaN
    where not computable): with y = sigma/u it is the p = 2 problem of A diag(u), lb/u <= y <= ub/u."""
    key = (_content_key(run.faced.A, run.faced.b, run.lb, run.ub, u), -2.0, 0.0)
    return _optimum(key, run.faced.A * u[:, None, :], run.faced.b, run.lb / u, run.ub / u, 2.0)


def certify_run(run: Run, tol: Tolerances = TOLERANCES) -> dict[str, np.ndarray]:
    """Our certificate on every frame of a run: residual (F,), bound violation (F,), passed (F,)."""
    sigma = np.asarray(run.answer.sigma_Ncm2, dtype=float)
    A, b = run.faced.A, run.faced.b
    finite = np.isfinite(sigma).all(axis=1) & np.isfinite(A).all(axis=(1, 2)) & np.isfinite(b).all(axis=1)
    sig0 = np.where(finite[:, None], sigma, 0.0)
    with np.errstate(invalid="ignore"):  # the per-frame certificate of every solver (solvers.base.certify)
        resid, viol, ok = certify(np.nan_to_num(A), np.nan_to_num(b), run.lb, np.nan_to_num(run.ub, nan=np.inf),
                                  sig0, tol)
    return {"residual": np.where(finite, resid, np.nan), "violation": np.where(finite, viol, np.nan),
            "passed": finite & ok, "finite": finite}


def certificate_verdict(run: Run, cert: dict, tol: Tolerances) -> str:
    """What the certificate rejected, in one sentence ("" when every frame passed): how many
    frames, which check, how far at worst, and where."""
    failed = ~cert["passed"]
    if not failed.any():
        return ""
    n, k = run.n_frames, int(failed.sum())
    parts = []
    bad_input = failed & ~cert["finite"]
    if bad_input.any():
        f = int(np.argmax(bad_input))
        parts.append(f"{int(bad_input.sum())} with non-finite stresses or frame arrays (first at frame {f}, "
                     f"t = {run.faced.t_s[f]:.4g} s)")
    scale = np.maximum(1.0, np.max(np.abs(np.nan_to_num(run.faced.b)), axis=1))
    with np.errstate(invalid="ignore"):
        over_res = failed & cert["finite"] & (cert["residual"] > tol.residual_rel * scale)
        over_bound = failed & cert["finite"] & (cert["violation"] > tol.bound_Ncm2)
    if over_res.any():
        f = int(np.nanargmax(np.where(over_res, cert["residual"], -np.inf)))
        parts.append(f"{int(over_res.sum())} with residual ||A sigma - b|| above {tol.residual_rel:g} x max(1, |b|) "
                     f"(worst {cert['residual'][f]:.3g} rad/s² at frame {f}, t = {run.faced.t_s[f]:.4g} s)")
    if over_bound.any():
        f = int(np.nanargmax(np.where(over_bound, cert["violation"], -np.inf)))
        sigma, lb = np.asarray(run.answer.sigma_Ncm2[f], dtype=float), run.lb[f]
        side = "below lb" if np.max(lb - sigma) >= np.max(sigma - np.nan_to_num(run.ub[f], nan=np.inf)) else "above ub"
        parts.append(f"{int(over_bound.sum())} with stresses outside their bounds by more than "
                     f"{tol.bound_Ncm2:g} N/cm² (worst {cert['violation'][f]:.3g} N/cm² {side} at frame {f}, "
                     f"t = {run.faced.t_s[f]:.4g} s)")
    return f"certificate rejected {k} of {n} frames: " + "; ".join(parts)


def frame_status(method_status: list, passed: np.ndarray) -> list[str]:
    """Certified per-frame status: ``solved`` where the certificate passed; otherwise the
    method's own non-success status, or ``inaccurate`` where it claimed success (or an
    inaccurate answer) that the certificate rejects."""
    out = []
    for claim, ok in zip(method_status, passed):
        claim = Status(claim)
        if ok:
            out.append(Status.SOLVED.value)
        elif claim in (Status.SOLVED, Status.INACCURATE):
            out.append(Status.INACCURATE.value)
        else:
            out.append(claim.value)
    return out


def _headline_of(case) -> str:
    """The criterion a row's headline gap is taken in: what its method says it minimises for this backend
    (``Method.headline_criterion``: SO with physiology on and MocoInverse the activation criterion), else C_2."""
    from solvers.registry import UnknownSolverError, get_method

    try:
        declared = getattr(get_method(case.solver), "headline_criterion", None)
    except UnknownSolverError:
        return "p2"
    return declared(case.backend) if declared is not None else "p2"


def score(case, run: Run, threshold_Ncm2: float, dofs: tuple[str, ...], tol: Tolerances = TOLERANCES,
          emg=None, muscles: tuple[str, ...] = (), loads=None) -> tuple[dict, pd.DataFrame]:
    """Summary row (dict) and per-frame table for one case: every registered metric
    (:mod:`bench.harness.metrics`) on our certificate's verdict, frame by frame; ``emg``: the measured
    activity the problem carries (problems.emg.Emg), scored against; ``muscles``: the names of the
    problem's muscles where the run does not carry them; ``loads``: the joint loads the problem gives its rows
    (problems.opensim.loads.JointLoads)."""
    cert = certify_run(run, tol)
    statuses = frame_status(run.answer.method_status, cert["passed"])
    frames = pd.DataFrame({"case_id": case.id, "problem": case.problem, "solver": case.solver,
                           "backend": case.backend, "mode": case.mode, "frame": np.arange(run.n_frames),
                           "t_s": run.faced.t_s, "status": statuses,
                           "method_status": [Status(s).value for s in run.answer.method_status]})
    ctx = Scoring(case=case, run=run, dofs=tuple(dofs), threshold_Ncm2=threshold_Ncm2, tol=tol, cert=cert,
                  statuses=statuses, frames=frames, optimum=lambda p: exact_optimum(run, p),
                  certified_optimum=lambda p: exact_optimum(run, p, tol.bound_Ncm2), emg=emg,
                  activation_optimum=lambda u: activation_optimum(run, u),
                  optimum_parts=lambda p, relax: exact_optimum_parts(run, p, relax),
                  headline=_headline_of(case), loads=loads,
                  muscles=tuple(run.faced.muscles or muscles))
    ctx.row.update({"case_id": case.id, "problem": case.problem, "solver": case.solver,
                    "backend": case.backend, "mode": case.mode})
    for m in metrics():
        ctx.row.update(m.fn(ctx))
    verdict = certificate_verdict(run, cert, tol)
    message = "; ".join(m for m in (verdict, run.answer.message) if m)
    row = {**ctx.row, "message": message, **run.answer.summary()}
    check_row(row, dofs)
    return row, ctx.frames
