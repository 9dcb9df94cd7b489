"""Direct collocation on a problem's own frames, the motion prescribed: ``dc_p2`` and ``dc_p3`` on a
user's OpenSim model, where the suite has no CasADi copy of the skeleton.

With the motion prescribed the frame builder already gives, at every frame ``j``, the dynamics as
``A_j sigma_j = b_j`` and the bounds ``lb_j <= sigma_j <= ub_j`` from OpenSim itself (muscles first, then
the declared actuators).  What couples the instants is the muscles' activation dynamics.  The points are
frames (their own times; spacing need not be uniform): every frame, or ``collocation.intervals`` + 1 of
them evenly spread (:func:`node_frames`), trapezoidal; or, ``hermite_simpson``, mesh points and the
midpoints between them, all frames (:func:`hermite_simpson_points`), separated Hermite-Simpson as
MocoInverse transcribes:

* variables per point: each muscle's activation ``a`` and excitation ``e``, each actuator's value ``s``
  (signed and unbounded where its bounds say so); a muscle's stress is ``sigma = a ub_j`` (``ub_j``: what
  it can deliver at the frame at full activation), so ``a`` lies in ``[lb_j / ub_j, 1]`` (a model's 0.01
  activation floor is its ``lb``) and so does ``e``;
* at every point exactly ``A_j sigma_j = b_j``;
* the activation dynamics of the arm's collocation (De Groote et al. 2016's smooth switch; time
  constants and the switch's ``b`` the settings', OpenSim's DeGrooteFregly2016Muscle having b = 0.1) as
  trapezoidal or Hermite-Simpson defects;
* cost (``collocation.objective``): ``"stress"``, the static criterion ``sum_j w_j sum_i |sigma_ij|^p``
  (quadrature weights ``w`` of the scheme); or ``"excitation"``, MocoInverse's: ``sum_j w_j (sum_muscles
  e^p + sum_actuators |control|^p)`` with the initial activation equal to the initial excitation.

Without activation dynamics the variables are ``sigma`` itself within the frames' bounds, the points no
longer couple, and the optimum is each frame's exact static optimum (of the stress criterion, or of the
activation criterion ``sum (sigma / ub)^p`` with the excitation objective: tests say so).

The dynamics are linear in the variables and the activation rate and the effort are elementwise, so the
NLP is a sparse matrix, a mapped scalar function and a sum: its exact derivatives cost little to form and
to evaluate whatever the model's size."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from problems.frames import Frames
from solvers.trajectory.collocation_settings import IPOPT_LINEAR_OPTIONS, CollocationSettings, activation_rate


@dataclass
class FramesCollocationResult:
    """The optimum at the frames (F nodes, m muscles, k actuators) and what IPOPT said."""

    success: bool
    status: str
    iterations: int
    time_setup_s: float
    time_solve_s: float
    cost: float
    max_violation: float  # our own largest |A sigma - b| and |activation defect| at the answer
    sigma_Ncm2: np.ndarray  # (F, m + k)
    activation: np.ndarray  # (F, m + k): muscles' activation state (sigma / ub without dynamics), actuators' sigma / ub
    excitation: np.ndarray | None  # (F, m)
    info: dict = field(default_factory=dict)


def node_weights(t_s: np.ndarray, scheme: str = "trapezoidal") -> np.ndarray:
    """Quadrature weights at (possibly non-uniform) point times: the trapezoidal rule, or Simpson's over
    each mesh interval (``hermite_simpson``: even points the mesh, odd ones its midpoints)."""
    w = np.zeros(t_s.size)
    if scheme == "hermite_simpson":
        big_h = t_s[2::2] - t_s[:-2:2]
        w[:-2:2] += big_h / 6
        w[1::2] += 4 * big_h / 6
        w[2::2] += big_h / 6
        return w
    h = np.diff(t_s)
    w[:-1] += h / 2
    w[1:] += h / 2
    return w


def hermite_simpson_points(t_s: np.ndarray, intervals: int) -> np.ndarray | str:
    """The frames that are the points of a Hermite-Simpson mesh (mesh points and their midpoints, in order):
    the most mesh intervals up to ``intervals`` whose points are frames with every midpoint halfway between
    its mesh points (to 1e-6 of its interval); or why there is none."""
    frames = t_s.size
    for n in range(min(intervals, (frames - 1) // 2), 0, -1):
        if (frames - 1) % (2 * n) == 0:
            idx = np.arange(0, frames, (frames - 1) // (2 * n))
            big_h = t_s[idx[2::2]] - t_s[idx[:-1:2]]
            # halfway to 1e-6 of the mesh interval (files print times to a few decimals: arm26's .mot to 8)
            if (np.abs(t_s[idx[1::2]] - 0.5 * (t_s[idx[:-1:2]] + t_s[idx[2::2]])) <= 1e-6 * big_h).all():
                return idx
    return (f"hermite_simpson needs frames at the mesh points and halfway between them: none of 1-{intervals} "
            f"mesh intervals fits the problem's {frames} frames (use the trapezoidal backend)")


def node_frames(frames: int, intervals: int) -> np.ndarray:
    """The frames that are the nodes: all of them where ``intervals`` >= frames - 1, else ``intervals`` + 1
    evenly spread over them (the first and the last always among them)."""
    if intervals >= frames - 1:
        return np.arange(frames)
    return np.unique(np.round(np.linspace(0, frames - 1, intervals + 1)).astype(int))


def check_frames(fs: Frames, activation_dynamics: bool) -> str | None:
    """Why these frames cannot be transcribed, or None."""
    m = fs.n_muscles
    if fs.n_frames < 2:
        return f"direct collocation needs 2 frames or more, the problem has {fs.n_frames}"
    if np.any(np.diff(fs.t_s) <= 0):
        return "the frames' times must increase"
    if activation_dynamics:
        ub, lb = fs.ub[:, :m], fs.lb[:, :m]
        if not np.isfinite(ub).all():
            return "a muscle has no finite upper bound: its activation (sigma / ub) is undefined"
        if np.any(lb < 0):
            return "a muscle's lower bound is below 0: a muscle's activation cannot be negative"
    return None


def _rate_function(settings: CollocationSettings) -> ca.Function:
    """One muscle's activation rate ``da/dt (e, a)`` (the arm collocation's,
    :func:`solvers.trajectory.collocation_settings.activation_rate`), a scalar function that the transcription
    maps over every muscle at every node."""
    e, a = ca.SX.sym("e"), ca.SX.sym("a")
    return ca.Function("activation_rate", [e, a], [activation_rate(e, a, settings)])


def _max_stress_Ncm2() -> float:
    """sigma_max, the unit of an actuator's variable (``control x sigma_max``: problems.actuators)."""
    from problems.arm.model_data import load_model_data

    return float(load_model_data().max_stress_Ncm2)


def _defects(a_mx, rates, t_s: np.ndarray, hs: bool, m: int):
    """The activation defects (m, intervals (x 2 for Hermite-Simpson)) over the points' activations and rates."""
    if not hs:
        h = ca.repmat(ca.DM(np.diff(t_s)).T / 2, m, 1)
        return a_mx[:, 1:] - a_mx[:, :-1] - h * (rates[:, :-1] + rates[:, 1:])
    big_h = ca.repmat(ca.DM(t_s[2::2] - t_s[:-2:2]).T, m, 1)
    ak, am, ak1 = a_mx[:, 0:-1:2], a_mx[:, 1::2], a_mx[:, 2::2]
    rk, rm, rk1 = rates[:, 0:-1:2], rates[:, 1::2], rates[:, 2::2]
    simpson = ak1 - ak - big_h / 6 * (rk + 4 * rm + rk1)
    hermite = am - 0.5 * (ak + ak1) - big_h / 8 * (rk - rk1)
    return ca.horzcat(simpson, hermite)


def _block_rows(fs: Frames, unit: np.ndarray, cols: np.ndarray, nv: int) -> ca.DM:
    """The dynamics of every point as one sparse matrix over ``x``: ``J x = vec(b)``, each column of ``A_j``
    times its variable's unit (``sigma = variable x unit``) at position ``cols`` within a point's ``nv``."""
    big_f, n, width = fs.A.shape
    values = fs.A * unit[:, None, :]
    rows = (np.arange(big_f)[:, None, None] * n + np.arange(n)[None, :, None]) * np.ones((1, 1, width), int)
    columns = (np.arange(big_f)[:, None, None] * nv + cols[None, None, :]) * np.ones((1, n, 1), int)
    sparsity = ca.Sparsity.triplet(big_f * n, big_f * nv, rows.ravel().tolist(), columns.ravel().tolist())
    # triplet order may differ from CasADi's column-major storage: map the values through it
    order = np.lexsort((rows.ravel(), columns.ravel()))
    return ca.DM(sparsity, values.ravel()[order])


def solve_nlp(x, f_expr, g_expr, w0: np.ndarray, lbw: np.ndarray, ubw: np.ndarray, settings: CollocationSettings):
    """IPOPT on ``min f(x) s.t. g(x) = 0, lbw <= x <= ubw`` from ``w0`` (points a column): (x at the end, IPOPT's
    stats, a note where an evaluation failed, the solver's set-up time s, its solve time s).  Bounds are kept
    exactly (IPOPT relaxes them by 1e-8 of their size by default: a bound of 100 would then be crossed by more
    than the certificate's 1e-6);
    an objective far below 1 at the start (the excitation effort of a short motion: 0.04 in a test) is scaled
    up to 1, or IPOPT, whose tolerances are absolute, stops 1e-3 of the peak stress away from its optimum."""
    t_build = time.perf_counter()
    ipopt_opts = {"print_level": settings.print_level, "tol": settings.tol, "max_iter": settings.max_iter,
                  "linear_solver": "mumps", "hessian_approximation": "exact", "mu_strategy": "adaptive",
                  "bound_relax_factor": 0.0, **IPOPT_LINEAR_OPTIONS}
    f0 = float(ca.Function("f0", [x], [f_expr])(w0.ravel(order="F")))
    if 0.0 < f0 < 1.0:
        ipopt_opts["obj_scaling_factor"] = min(1.0 / f0, 1e8)
    solver = ca.nlpsol("frames_collocation", "ipopt", {"x": x, "f": f_expr, "g": g_expr},
                       {**{"ipopt." + key: val for key, val in ipopt_opts.items()}, "print_time": False,
                        "ipopt.sb": "yes", **settings.casadi_options})
    n_g = g_expr.size1()
    t_solve = time.perf_counter()
    build_s = t_solve - t_build
    note = ""
    try:
        sol = solver(x0=w0.ravel(order="F"), lbx=lbw.ravel(order="F"), ubx=ubw.ravel(order="F"),
                     lbg=np.zeros(n_g), ubg=np.zeros(n_g))
        x_opt = np.asarray(sol["x"]).ravel()
    except RuntimeError as exc:  # an evaluation error inside IPOPT's callbacks
        note = str(exc).strip().splitlines()[-1]
        x_opt = w0.ravel(order="F")
    return x_opt, solver.stats(), note, build_s, time.perf_counter() - t_solve


def solve_on_frames(fs: Frames, settings: CollocationSettings | None = None,
                    sigma0: np.ndarray | None = None) -> FramesCollocationResult:
    """Solve the prescribed-motion problem on the frames ``fs`` (see the module docstring).  ``sigma0``
    (F, m + k): the initial guess (default: each frame's exact static optimum at p = 2).

    Each column's variable is its stress over a unit: a muscle's activation (unit ``ub``) with activation
    dynamics or the excitation objective, an actuator's control (unit sigma_max) with the excitation
    objective, else the stress itself; so the objective's terms are the variables themselves.  The dynamics
    are linear in the variables (one constant sparse matrix, :func:`_block_rows`), the defects linear in the
    activations and the rates, the rates and the effort elementwise: CasADi's derivatives of that graph are
    cheap and exact, with no per-frame data in an expression graph."""
    settings = settings or CollocationSettings()
    # the muscles' variables are activations with activation dynamics or the excitation objective
    why = check_frames(fs, settings.activation_dynamics or settings.objective == "excitation")
    if why is not None:
        raise ValueError(why)
    t_setup = time.perf_counter()
    act = settings.activation_dynamics
    excitation = settings.objective == "excitation"
    big_f, n = fs.b.shape
    m, width = fs.n_muscles, fs.A.shape[2]
    k = width - m
    nv = 2 * m + k if act else width
    ub_mus = fs.ub[:, :m]
    with np.errstate(divide="ignore", invalid="ignore"):
        a_lo = np.where(ub_mus > 0, fs.lb[:, :m] / np.where(ub_mus > 0, ub_mus, 1.0), 0.0)
    p = float(settings.p)
    hs = settings.scheme == "hermite_simpson"
    if hs and (big_f % 2 == 0 or big_f < 3):
        raise ValueError(f"hermite_simpson needs an odd number of points (mesh points and midpoints), got {big_f}")
    weights = node_weights(fs.t_s, settings.scheme)

    activations = act or excitation  # the muscles' variables are activations
    unit = np.ones((big_f, width))
    if activations:
        unit[:, :m] = ub_mus
    if excitation:
        unit[:, m:] = _max_stress_Ncm2()  # an actuator's variable is control x sigma_max (problems.actuators)
    # where within a point each column's variable sits: with dynamics [a, e, s], else [sigma]
    cols = np.concatenate([np.arange(m), 2 * m + np.arange(k)]) if act else np.arange(width)

    x = ca.MX.sym("x", nv * big_f)
    w_mx = ca.reshape(x, nv, big_f)  # a point a column
    local = ca.mtimes(_block_rows(fs, unit, cols, nv), x) - ca.DM(fs.b.ravel())
    if act:
        a_mx, e_mx, s_mx = w_mx[:m, :], w_mx[m:2 * m, :], w_mx[2 * m:, :]
        v_mx = ca.vertcat(a_mx, s_mx)
        rate = _rate_function(settings).map(m * big_f)
        rates = ca.reshape(rate(ca.reshape(e_mx, 1, -1), ca.reshape(a_mx, 1, -1)), m, big_f)
        parts = [local, ca.vec(_defects(a_mx, rates, fs.t_s, hs, m))]
        if excitation:  # Moco's initial activation goal: the initial activation is the initial excitation
            parts.append(a_mx[:, 0] - e_mx[:, 0])
        g_expr = ca.vertcat(*parts)
        terms = ca.vertcat(e_mx, s_mx) if excitation else v_mx * ca.DM(unit.T)
    else:
        v_mx = w_mx
        g_expr = local
        terms = v_mx if excitation else v_mx * ca.DM(unit.T)  # activations and controls, or stresses
    sigma = v_mx * ca.DM(unit.T)
    per = ca.DM(np.repeat(weights[None, :], width, axis=0))  # the quadrature weight of every term
    effort = terms ** 2 if p == 2 else ca.fabs(terms) ** p  # x^2 itself at p = 2 (its Hessian at 0 is 2)
    f_expr = ca.sum1(ca.sum2(per * effort))
    outputs = ca.Function("frames_collocation_values", [x], [local, g_expr[local.size1():], sigma, f_expr])

    with np.errstate(divide="ignore", invalid="ignore"):
        v_lo = np.where(unit > 0, fs.lb / np.where(unit > 0, unit, 1.0), 0.0)
        v_hi = np.where(unit > 0, fs.ub / np.where(unit > 0, unit, 1.0), 1.0)
    if activations:
        v_lo[:, :m], v_hi[:, :m] = a_lo, 1.0
    lbw, ubw = np.empty((nv, big_f)), np.empty((nv, big_f))
    lbw[cols], ubw[cols] = v_lo.T, v_hi.T
    if act:
        lbw[m:2 * m], ubw[m:2 * m] = a_lo.T, 1.0
    n_g = g_expr.size1()

    if sigma0 is None:
        from solvers.kernels.dual_newton import solve_dual

        sigma0, _, _, _ = solve_dual(fs.A, fs.b, fs.ub, p=2.0, lb=fs.lb, compiled=False)
        sigma0 = np.where(np.isfinite(sigma0), sigma0, 0.0)
    sigma0 = np.clip(sigma0, fs.lb, fs.ub)
    with np.errstate(divide="ignore", invalid="ignore"):
        v0 = np.where(unit > 0, sigma0 / np.where(unit > 0, unit, 1.0), 0.0)
    w0 = np.zeros((nv, big_f))
    w0[cols] = v0.T
    if act:
        w0[m:2 * m] = v0[:, :m].T  # excitations start at the activations
    w0 = np.clip(w0, lbw, ubw)

    x_opt, stats, note, build_s, solve_s = solve_nlp(x, f_expr, g_expr, w0, lbw, ubw, settings)
    setup_s = time.perf_counter() - t_setup - solve_s

    # The answer's stresses, and its own largest violation measured against the frames themselves
    w_opt = x_opt.reshape(big_f, nv).T
    _, defects_v, sigma_v, objective_v = (np.asarray(v) for v in outputs(x_opt))
    sigma = sigma_v.T
    residual = np.einsum("fnm,fm->fn", fs.A, sigma) - fs.b
    violation = max(float(np.abs(residual).max()), float(np.abs(defects_v).max()) if defects_v.size else 0.0)
    from problems.arm.muscles import activation_from_stress

    activation = activation_from_stress(sigma, fs.ub)
    if activations:
        activation[:, :m] = w_opt[:m].T  # the activation variables themselves (where ub = 0 too)
    status = str(stats.get("return_status", "")) or note
    timings = {key[len("t_wall_"):]: float(sec) for key, sec in stats.items() if key.startswith("t_wall_")}
    cost = float(weights @ (sigma ** 2 if p == 2 else np.abs(sigma) ** p).sum(axis=1))  # the static criterion's
    return FramesCollocationResult(
        success=bool(stats.get("success", False)) and not note, status=status,
        iterations=int(stats.get("iter_count", 0)), time_setup_s=setup_s, time_solve_s=solve_s,
        cost=cost, max_violation=violation,
        sigma_Ncm2=sigma, activation=activation, excitation=w_opt[m:2 * m].T.copy() if act else None,
        info={"variables": int(x.numel()), "constraints": int(n_g), "timings_s": timings, "note": note,
              "nodes": int(big_f), "objective": float(objective_v.item()), "objective_kind": settings.objective})
