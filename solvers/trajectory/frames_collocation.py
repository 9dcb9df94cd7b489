"""Direct collocation on a problem's own frames, the motion prescribed: ``dc_p2`` and ``dc_p3`` on a
user's OpenSim model, where the suite has no CasADi copy of the skeleton.

With the motion prescribed the frame builder already gives, at every frame ``j``, the dynamics as
``A_j sigma_j = b_j`` and the bounds ``lb_j <= sigma_j <= ub_j`` from OpenSim itself (muscles first, then
the declared actuators).  What couples the instants is the muscles' activation dynamics.  The nodes are
the frames (their own times, spacing need not be uniform), trapezoidal:

* variables per node: each muscle's activation ``a`` and excitation ``e``, each actuator's value ``s``
  (signed and unbounded where its bounds say so); a muscle's stress is ``sigma = a ub_j`` (``ub_j``: what
  it can deliver at the frame at full activation), so ``a`` lies in ``[lb_j / ub_j, 1]`` (a model's 0.01
  activation floor is its ``lb``) and so does ``e``;
* at every node exactly ``A_j sigma_j = b_j``;
* ``a_{j+1} - a_j = h_j / 2 (da/dt_j + da/dt_{j+1})`` with the activation dynamics of the arm's
  collocation (De Groote et al. 2016's smooth switch, time constants the settings');
* cost ``sum_j w_j sum_i |sigma_ij|^p`` (trapezoidal weights ``w``), the static criterion's.

The nodes are every frame, or as many as ``collocation.intervals`` asks, evenly spread over the frames
(:func:`node_frames`).

Without activation dynamics the variables are ``sigma`` itself within the frames' bounds, the nodes no
longer couple, and the optimum is each frame's exact static optimum (a test says so).

The dynamics are linear in the variables and the activation rate and the effort are elementwise, so the
NLP is a sparse matrix, a mapped scalar function and a sum: its exact derivatives cost little to form and
to evaluate whatever the model's size."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from problems.frames import Frames
from solvers.trajectory.collocation import IPOPT_LINEAR_OPTIONS, CollocationSettings, _activation_rate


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


def node_weights(t_s: np.ndarray) -> np.ndarray:
    """Trapezoidal quadrature weights at (possibly non-uniform) node times."""
    h = np.diff(t_s)
    w = np.zeros(t_s.size)
    w[:-1] += h / 2
    w[1:] += h / 2
    return w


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
    """One muscle's activation rate ``da/dt (e, a)`` (the arm collocation's, :func:`_activation_rate`), a
    scalar function that the transcription maps over every muscle at every node."""
    e, a = ca.SX.sym("e"), ca.SX.sym("a")
    return ca.Function("activation_rate", [e, a], [_activation_rate(e, a, settings)])


def _block_rows(fs: Frames, act: bool, nv: int) -> ca.DM:
    """The dynamics of every node as one sparse matrix over ``x``: ``J x = vec(b)``.  With activation
    dynamics a muscle's column is ``A_j[:, i] ub_ij`` (its variable is the activation), an actuator's
    ``A_j[:, i]``; without them the columns of ``A_j`` on ``sigma_j``."""
    big_f, n, width = fs.A.shape
    m = fs.n_muscles
    values = fs.A.copy()
    if act:
        values[:, :, :m] *= fs.ub[:, None, :m]  # the muscles' variables are activations
        cols = np.concatenate([np.arange(m), 2 * m + np.arange(width - m)])  # a, then s, within a node
    else:
        cols = np.arange(width)
    rows = (np.arange(big_f)[:, None, None] * n + np.arange(n)[None, :, None]) * np.ones((1, 1, width), int)
    columns = (np.arange(big_f)[:, None, None] * nv + cols[None, None, :]) * np.ones((1, n, 1), int)
    sparsity = ca.Sparsity.triplet(big_f * n, big_f * nv, rows.ravel().tolist(), columns.ravel().tolist())
    # triplet order may differ from CasADi's column-major storage: map the values through it
    order = np.lexsort((rows.ravel(), columns.ravel()))
    return ca.DM(sparsity, values.ravel()[order])


def solve_on_frames(fs: Frames, settings: CollocationSettings | None = None,
                    sigma0: np.ndarray | None = None) -> FramesCollocationResult:
    """Solve the prescribed-motion problem on the frames ``fs`` (see the module docstring).  ``sigma0``
    (F, m + k): the initial guess (default: each frame's exact static optimum at p = 2).

    The dynamics are linear in the variables (one constant sparse matrix, :func:`_block_rows`), the defects
    linear in the activations and the rates, the rates and the effort elementwise: CasADi's derivatives of
    that graph are cheap and exact, with no per-frame data in an expression graph."""
    settings = settings or CollocationSettings()
    why = check_frames(fs, settings.activation_dynamics)
    if why is not None:
        raise ValueError(why)
    t_setup = time.perf_counter()
    act = settings.activation_dynamics
    big_f, n = fs.b.shape
    m, width = fs.n_muscles, fs.A.shape[2]
    k = width - m
    nv = 2 * m + k if act else width
    ub_mus = fs.ub[:, :m]
    with np.errstate(divide="ignore", invalid="ignore"):
        a_lo = np.where(ub_mus > 0, fs.lb[:, :m] / np.where(ub_mus > 0, ub_mus, 1.0), 0.0)
    p = float(settings.p)
    weights = node_weights(fs.t_s)

    x = ca.MX.sym("x", nv * big_f)
    w_mx = ca.reshape(x, nv, big_f)  # a node a column
    dynamics = _block_rows(fs, act, nv)
    local = ca.mtimes(dynamics, x) - ca.DM(fs.b.ravel())
    if act:
        a_mx, e_mx, s_mx = w_mx[:m, :], w_mx[m:2 * m, :], w_mx[2 * m:, :]
        sigma_mus = a_mx * ca.DM(ub_mus.T)
        rate = _rate_function(settings).map(m * big_f)
        rates = ca.reshape(rate(ca.reshape(e_mx, 1, -1), ca.reshape(a_mx, 1, -1)), m, big_f)
        h = ca.repmat(ca.DM(np.diff(fs.t_s)).T / 2, m, 1)
        defects = a_mx[:, 1:] - a_mx[:, :-1] - h * (rates[:, :-1] + rates[:, 1:])
        sigma = ca.vertcat(sigma_mus, s_mx)
        g_expr = ca.vertcat(local, ca.vec(defects))
    else:
        sigma = w_mx
        g_expr = local
    per = ca.DM(np.repeat(weights[None, :], width, axis=0))  # the quadrature weight of every stress
    effort = sigma ** 2 if p == 2 else ca.fabs(sigma) ** p  # sigma^2 itself at p = 2 (its Hessian at 0 is 2)
    f_expr = ca.sum1(ca.sum2(per * effort))
    nlp = {"x": x, "f": f_expr, "g": g_expr}
    outputs = ca.Function("frames_collocation_values", [x], [local, g_expr[local.size1():], sigma])

    lbw, ubw = np.empty((nv, big_f)), np.empty((nv, big_f))
    if act:
        lbw[:m], ubw[:m] = a_lo.T, 1.0
        lbw[m:2 * m], ubw[m:2 * m] = a_lo.T, 1.0
        lbw[2 * m:], ubw[2 * m:] = fs.lb[:, m:].T, fs.ub[:, m:].T
    else:
        lbw[:], ubw[:] = fs.lb.T, fs.ub.T
    n_g = g_expr.size1()

    if sigma0 is None:
        from solvers.kernels.dual_newton import solve_dual

        sigma0, _, _, _ = solve_dual(fs.A, fs.b, fs.ub, p=2.0, lb=fs.lb, compiled=False)
        sigma0 = np.where(np.isfinite(sigma0), sigma0, 0.0)
    sigma0 = np.clip(sigma0, fs.lb, fs.ub)
    if act:
        with np.errstate(divide="ignore", invalid="ignore"):
            a0 = np.where(ub_mus > 0, sigma0[:, :m] / np.where(ub_mus > 0, ub_mus, 1.0), 0.0)
        w0 = np.vstack([a0.T, a0.T, sigma0[:, m:].T])
    else:
        w0 = sigma0.T
    w0 = np.clip(w0, lbw, ubw)

    # bounds kept exactly (IPOPT relaxes them by 1e-8 of their size by default: a bound of 100 would then
    # be crossed by more than the certificate's 1e-6)
    ipopt_opts = {"print_level": settings.print_level, "tol": settings.tol, "max_iter": settings.max_iter,
                  "linear_solver": "mumps", "hessian_approximation": "exact", "mu_strategy": "adaptive",
                  "bound_relax_factor": 0.0, **IPOPT_LINEAR_OPTIONS}
    solver = ca.nlpsol("frames_collocation", "ipopt", nlp,
                       {**{"ipopt." + key: val for key, val in ipopt_opts.items()}, "print_time": False,
                        "ipopt.sb": "yes", **settings.casadi_options})
    setup_s = time.perf_counter() - t_setup
    t_solve = time.perf_counter()
    note = ""
    try:
        sol = solver(x0=w0.ravel(order="F"), lbx=lbw.ravel(order="F"), ubx=ubw.ravel(order="F"),
                     lbg=np.zeros(n_g), ubg=np.zeros(n_g))
        x_opt = np.asarray(sol["x"]).ravel()
    except RuntimeError as exc:  # an evaluation error inside IPOPT's callbacks
        note = str(exc).strip().splitlines()[-1]
        x_opt = w0.ravel(order="F")
    solve_s = time.perf_counter() - t_solve
    stats = solver.stats()

    # The answer's stresses, and its own largest violation measured against the frames themselves
    w_opt = x_opt.reshape(big_f, nv).T
    _, defects_v, sigma_v = (np.asarray(v) for v in outputs(x_opt))
    sigma = sigma_v.T
    residual = np.einsum("fnm,fm->fn", fs.A, sigma) - fs.b
    violation = max(float(np.abs(residual).max()), float(np.abs(defects_v).max()) if defects_v.size else 0.0)
    from problems.arm.muscles import activation_from_stress

    activation = activation_from_stress(sigma, fs.ub)
    if act:
        activation[:, :m] = w_opt[:m].T
    status = str(stats.get("return_status", "")) or note
    timings = {key[len("t_wall_"):]: float(sec) for key, sec in stats.items() if key.startswith("t_wall_")}
    cost = float(weights @ (sigma ** 2 if p == 2 else np.abs(sigma) ** p).sum(axis=1))
    return FramesCollocationResult(
        success=bool(stats.get("success", False)) and not note, status=status,
        iterations=int(stats.get("iter_count", 0)), time_setup_s=setup_s, time_solve_s=solve_s,
        cost=cost, max_violation=violation,
        sigma_Ncm2=sigma, activation=activation, excitation=w_opt[m:2 * m].T.copy() if act else None,
        info={"variables": int(x.numel()), "constraints": int(n_g), "timings_s": timings, "note": note,
              "nodes": int(big_f)})
