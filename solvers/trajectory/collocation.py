"""Direct collocation over the whole motion (``dc_p2``, ``dc_p3``): CasADi + IPOPT.

States ``q, qd`` (and activations ``a`` with activation dynamics), controls the stresses
``sigma`` (or excitations ``e``), accelerations ``qdd`` as variables with eq. (2) imposed
implicitly through the model's ``dynamics_residual`` (the same CasADi model as every other
method), ``0 <= sigma <= ub(q, qd)``.  Cost ``integral sum sigma^p dt`` plus, by default, a
weighted tracking term ``w integral |q - q_d|^2 dt`` (or hard ``q = q_d`` at the nodes).

With activation dynamics, ``sigma = a ub(q, qd)`` and ``da/dt = (e - a) / tau(e, a)`` with
the smooth switch of De Groote et al. (2016): ``tau`` blends the activation (15 ms) and
deactivation (60 ms) time constants, scaled by ``0.5 + 1.5 a``.

Transcriptions are swappable objects (:class:`Trapezoidal`, :class:`HermiteSimpson`); IPOPT
uses exact derivatives from CasADi's AD and MUMPS.

How the derivatives are made fast.  Every nonlinear term of the NLP belongs to one
collocation point: the dynamics residual and the stress bound contain the arm's geometry, the
activation rate and the effort are per point, and the defects are *linear* in the points'
variables and rates (``D_w x + D_r rates``).  So the constraint Jacobian is a block-diagonal
matrix of per-point blocks (plus ``D_w + D_r J_rates``) and the Hessian of the Lagrangian is
block diagonal, each block the Hessian of one point's Lagrangian
``s effort + s_q track + lam . local + mu . rates`` with ``mu = D_r^T lam_defects``.  These
per-point functions are formed once with CasADi's AD, compiled to C (:mod:`solvers.trajectory.compiled`,
cached on disk), mapped over the points on both cores, and handed to IPOPT as ``grad_f``,
``jac_g`` and ``hess_lag``.  ``derivatives="vm"`` runs the same blocks in CasADi's virtual
machine; ``derivatives="casadi"`` lets CasADi differentiate the whole NLP graph itself (the
independent path the tests compare against).
"""

from __future__ import annotations

import hashlib
import pickle
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from problems.arm.equations import ArmModel
from problems.arm.motions import Motion
from problems.frames import build_frames
from solvers.kernels.dual_newton import dual_newton
from solvers.trajectory.collocation_settings import (
    IPOPT_LINEAR_OPTIONS,
    SCHEMES,
    CollocationSettings,
    activation_rate,
)
from solvers.trajectory.compiled import compile_functions, source_digest


@dataclass
class CollocationResult:
    """Solution at the mesh nodes (N + 1): times, states, controls, and what IPOPT said."""

    success: bool
    status: str  # IPOPT's return status
    iterations: int
    time_setup_s: float
    time_solve_s: float
    cost: float
    max_violation: float  # our own max |constraint| at the solution (defects, dynamics)
    t_s: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    qdd_rad_s2: np.ndarray
    sigma_Ncm2: np.ndarray
    activation: np.ndarray
    excitation: np.ndarray | None
    q_desired_rad: np.ndarray
    settings: CollocationSettings = field(default_factory=CollocationSettings)
    info: dict = field(default_factory=dict)


def _hermite_interp(t_s, q, qd, t_new):
    """Cubic Hermite interpolation of sampled q (F, n) with derivatives qd at times t_new."""
    idx = np.clip(np.searchsorted(t_s, t_new, side="right") - 1, 0, len(t_s) - 2)
    h = t_s[idx + 1] - t_s[idx]
    s = ((t_new - t_s[idx]) / h)[:, None]
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    hh = h[:, None]
    qi = h00 * q[idx] + h10 * hh * qd[idx] + h01 * q[idx + 1] + h11 * hh * qd[idx + 1]
    return qi


_POINT_NAMES = ("colloc_point", "colloc_point_grad", "colloc_point_jac", "colloc_point_hess")


def _point_functions_sx(model: ArmModel, settings: CollocationSettings) -> list[ca.Function]:
    """The per-point functions of the transcription (CasADi SX).

    A point's variables are ``w = [q, qd, qdd, u (, a)]``.  Its local constraints ``c`` are
    the ones that contain the arm's geometry: the dynamics residual and, without activation
    dynamics, ``u - ub(q, qd) <= 0``.  Its ``rates`` are the state derivatives the defects
    use, ``[qd; qdd (; da/dt)]``, so that every defect is linear in ``w`` and ``rates``.
    ``effort = sum |sigma|^p`` with ``p`` (>= 2) an input (the same function for every criterion; at
    p = 2 it is sum sigma^2, derivatives included), ``track = |q - q_d|^2``.
    The point's Lagrangian
    ``s effort + s_q track + lam . c + mu . rates`` has its Hessian formed here, once: the
    NLP-wide derivatives are then a block-diagonal assembly of these blocks.
    """
    n, m = model.data.n_dof, model.data.n_muscles
    act = settings.activation_dynamics
    q, qd, qdd = (ca.SX.sym(nm, n) for nm in ("q_rad", "qd_rad_s", "qdd_rad_s2"))
    u = ca.SX.sym("u", m)
    parts = [q, qd, qdd, u]
    ub = model.deliverable_stress(q, qd)
    if act:
        a = ca.SX.sym("a", m)
        parts.append(a)
        sigma = a * ub
        rates = ca.vertcat(qd, qdd, activation_rate(u, a, settings))
    else:
        sigma = u
        rates = ca.vertcat(qd, qdd)
    w = ca.vertcat(*parts)
    f_hand, q_des = ca.SX.sym("f_hand_N", 3), ca.SX.sym("q_desired_rad", n)
    residual = model.dynamics_residual(q, qd, qdd, sigma, f_hand)
    local = residual if act else ca.vertcat(residual, u - ub)
    p = ca.SX.sym("p")
    # sigma^2 itself at p = 2 (|sigma|^p's derivatives pass through sign(sigma), 0 at sigma = 0, where the
    # Hessian of sigma^2 is 2); CasADi's if_else evaluates the branch taken, so the other cannot poison it
    effort = ca.sum1(ca.if_else(p == 2, sigma ** 2, ca.fabs(sigma) ** p))
    track = ca.sumsqr(q - q_des)
    s, s_q = ca.SX.sym("s"), ca.SX.sym("s_q")
    lam, mu = ca.SX.sym("lam", local.numel()), ca.SX.sym("mu", rates.numel())
    lagrangian = s * effort + s_q * track + ca.dot(lam, local) + ca.dot(mu, rates)
    hess = ca.triu(ca.hessian(lagrangian, w)[0])
    return [
        ca.Function(_POINT_NAMES[0], [w, f_hand, q_des, p], [local, rates, effort, track, sigma, ub],
                    ["w", "f_hand_N", "q_desired_rad", "p"],
                    ["local", "rates", "effort", "track", "sigma_Ncm2", "ub_Ncm2"]),
        ca.Function(_POINT_NAMES[1], [w, q_des, p], [ca.gradient(effort, w), ca.gradient(track, w)]),
        ca.Function(_POINT_NAMES[2], [w, f_hand], [ca.jacobian(local, w), ca.jacobian(rates, w)]),
        ca.Function(_POINT_NAMES[3], [w, f_hand, s, s_q, lam, mu, p], [hess]),
    ]


_POINT_CACHE: dict[tuple, tuple[dict[str, ca.Function], dict]] = {}


def _point_functions(model: ArmModel, settings: CollocationSettings) -> tuple[dict[str, ca.Function], dict]:
    """The per-point functions by name, compiled (cached on disk) or in the VM, and a note
    of which ones ran and what compiling cost."""
    shape = (settings.activation_dynamics, settings.tau_activation_s, settings.tau_deactivation_s,
             settings.activation_smoothing)  # not p: an input
    # by the model's content (an object's id can be reused by another model once it is freed)
    key = (hashlib.sha1(pickle.dumps(model.data, protocol=4)).hexdigest(), shape, settings.derivatives)
    if key in _POINT_CACHE:
        funcs, info = _POINT_CACHE[key]
        return funcs, {**info, "compile_s": 0.0}
    info = {"derivatives": settings.derivatives, "compile_s": 0.0}
    built: list[ca.Function] = []

    def build() -> list[ca.Function]:
        built.extend(_point_functions_sx(model, settings))
        return built

    def build_with_adjoint() -> list[ca.Function]:
        # CasADi differentiates the point values once, for the multipliers at the solution.
        return build() + [built[0].reverse(1), built[0].forward(1)]

    funcs = None
    if settings.derivatives == "compiled":
        import problems.arm.equations
        import problems.arm.muscles

        digest = (pickle.dumps(model.data, protocol=4) + repr(shape).encode()
                  + source_digest(problems.arm.equations, problems.arm.muscles, _point_functions_sx, activation_rate))
        compiled, reason = compile_functions(build_with_adjoint, list(_POINT_NAMES), digest, "collocation_point")
        if compiled is None:
            info["derivatives"] = f"vm (compiling failed: {reason})"
        else:
            funcs = compiled.functions
            info.update(compile_s=compiled.compile_s, library=str(compiled.library))
    if funcs is None:
        funcs = {fn.name(): fn for fn in (built[: len(_POINT_NAMES)] or build())}
    _POINT_CACHE[key] = (funcs, info)
    return funcs, info


def _block_diagonal(block: ca.Sparsity, count: int) -> ca.Sparsity:
    rows, cols = (np.asarray(v) for v in block.get_triplet())
    r = (rows[None, :] + block.size1() * np.arange(count)[:, None]).ravel()
    c = (cols[None, :] + block.size2() * np.arange(count)[:, None]).ravel()
    return ca.Sparsity.triplet(block.size1() * count, block.size2() * count, r.tolist(), c.tolist())


def _defect_matrices(scheme, rows: dict, nw: int, nr: int, k: int, h: float, act: bool):
    """Defects are linear: ``D_w vec(W) + D_r vec(RATES)``; both constant sparse matrices."""
    w_sym, r_sym = ca.SX.sym("w", nw, k), ca.SX.sym("r", nr, k)
    state = [w_sym[rows["q"], :], w_sym[rows["qd"], :]] + ([w_sym[rows["a"], :]] if act else [])
    defects = ca.vec(scheme.defects(ca.vertcat(*state), r_sym, h))
    d_w = ca.evalf(ca.jacobian(defects, ca.vec(w_sym)))
    d_r = ca.evalf(ca.jacobian(defects, ca.vec(r_sym)))
    return ca.DM(d_w), ca.DM(d_r)


@dataclass
class Transcription:
    """The NLP of one collocation problem: CasADi expressions, IPOPT's derivative functions
    (``grad_f``, ``jac_g``, ``hess_lag``; empty with ``derivatives="casadi"``), bounds and the
    initial guess, over ``x = vec(W)`` with one column of ``W`` per collocation point."""

    nlp: dict
    derivative_functions: dict
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    x0: np.ndarray
    points: int
    rows: dict
    t_s: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray
    q_desired_rad: np.ndarray
    f_hand_N: np.ndarray
    tracking_weight: float
    point: ca.Function
    p: float  # the criterion's exponent, the point function's last input
    d_w: ca.DM
    d_r: ca.DM
    info: dict
    kept_defects: np.ndarray | None = None  # (rows,) False where a defect is dropped (prescribed motion)

    def evaluate(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Point values at ``x``: local constraints, rates, effort, track, sigma, ub (rows, k)
        and the defects (flat)."""
        w = np.asarray(x, dtype=float).reshape(self.points, -1).T
        names = ("local", "rates", "effort", "track", "sigma_Ncm2", "ub_Ncm2")
        vals = self.point.map(self.points)(w, ca.DM(self.f_hand_N.T), ca.DM(self.q_desired_rad.T),
                                            ca.DM.ones(1, self.points) * self.p)
        out = {name: np.asarray(v) for name, v in zip(names, vals)}
        out["defects"] = np.asarray(ca.mtimes(self.d_w, ca.DM(x)) + ca.mtimes(
            self.d_r, ca.DM(out["rates"].ravel(order="F")))).ravel()
        out["w"] = w
        return out


def transcribe(model: ArmModel, motion: Motion, settings: CollocationSettings) -> Transcription:
    """Build the NLP (see the module docstring) for ``motion`` on ``model``."""
    motion.validate(model.data)
    scheme = SCHEMES[settings.scheme]()
    n, m = model.data.n_dof, model.data.n_muscles
    act = settings.activation_dynamics
    big_n = settings.intervals
    duration = motion.t_s[-1] - motion.t_s[0]
    h = duration / big_n
    k = big_n * scheme.points_per_interval + 1
    t_pts = motion.t_s[0] + np.linspace(0.0, duration, k)
    q_des = _hermite_interp(motion.t_s, motion.q_rad, motion.qd_rad_s, t_pts)
    qd_des = _hermite_interp(motion.t_s, motion.qd_rad_s, motion.qdd_rad_s2, t_pts)
    qdd_des = np.array([np.interp(t_pts, motion.t_s, motion.qdd_rad_s2[:, j]) for j in range(n)]).T
    frame_of = np.clip(np.searchsorted(motion.t_s, t_pts + 1e-12, side="right") - 1, 0, motion.n_frames - 1)
    f_hand = motion.f_hand_N[frame_of]
    nodes = scheme.nodes(big_n)
    weights = scheme.weights(big_n, h)

    funcs, deriv_info = _point_functions(model, settings)
    point, point_grad, point_jac, point_hess = (funcs[name] for name in _POINT_NAMES)
    nw, nc, nr = point.size1_in(0), point.size1_out(0), point.size1_out(1)
    rows = {"q": slice(0, n), "qd": slice(n, 2 * n), "qdd": slice(2 * n, 3 * n), "u": slice(3 * n, 3 * n + m),
            "a": slice(3 * n + m, 3 * n + 2 * m)}
    d_w, d_r = _defect_matrices(scheme, rows, nw, nr, k, h, act)
    tracking_weight = settings.tracking_weight if settings.tracking == "weighted" else 0.0

    # The NLP over x = vec(W), W = [w_0 ... w_{k-1}]: local constraints, then the defects.
    par = ("serial",)
    x, p_nlp = ca.MX.sym("x", nw * k), ca.MX.sym("p", 0)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", nc * k + d_w.size1())
    w_mx = ca.reshape(x, nw, k)
    f_hand_dm, q_des_dm, weights_row = ca.DM(f_hand.T), ca.DM(q_des.T), ca.DM(weights).T
    p_row = ca.DM.ones(1, k) * float(settings.p)  # the criterion's exponent at every point
    local, rates, effort, track, _, _ = point.map(k, *par)(w_mx, f_hand_dm, q_des_dm, p_row)
    f_expr = (effort + tracking_weight * track) @ weights_row.T
    g_expr = ca.vertcat(ca.vec(local), ca.mtimes(d_w, x) + ca.mtimes(d_r, ca.vec(rates)))
    nlp = {"x": x, "f": f_expr, "g": g_expr}
    custom = {}
    if settings.derivatives != "casadi":
        grad_effort, grad_track = point_grad.map(k, *par)(w_mx, q_des_dm, p_row)
        grad = ca.vec((grad_effort + tracking_weight * grad_track) * ca.repmat(weights_row, nw, 1))
        jac_local, jac_rates = point_jac.map(k, *par)(w_mx, f_hand_dm)
        jac_local = ca.sparsity_cast(jac_local, _block_diagonal(point_jac.sparsity_out(0), k))
        jac_rates = ca.sparsity_cast(jac_rates, _block_diagonal(point_jac.sparsity_out(1), k))
        jac = ca.vertcat(jac_local, d_w + ca.mtimes(d_r, jac_rates))
        mu = ca.reshape(ca.mtimes(d_r.T, lam_g[nc * k:]), nr, k)
        s_row = lam_f * weights_row
        hess_blocks = point_hess.map(k, *par)(w_mx, f_hand_dm, s_row, tracking_weight * s_row,
                                              ca.reshape(lam_g[: nc * k], nc, k), mu, p_row)
        hess = ca.sparsity_cast(hess_blocks, _block_diagonal(point_hess.sparsity_out(0), k))
        custom = {
            "grad_f": ca.Function("nlp_grad_f", [x, p_nlp], [f_expr, grad], ["x", "p"], ["f", "grad_f_x"]),
            "jac_g": ca.Function("nlp_jac_g", [x, p_nlp], [g_expr, jac], ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function("nlp_hess_l", [x, p_nlp, lam_f, lam_g], [hess],
                                    ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
        }

    # Bounds: controls and activations, the initial state, and hard tracking as fixed variables.
    lbw, ubw = np.full((nw, k), -np.inf), np.full((nw, k), np.inf)
    lbw[rows["u"]] = 0.0
    if act:
        ubw[rows["u"]] = 1.0
        lbw[rows["a"]], ubw[rows["a"]] = 0.0, 1.0
    fixed = nodes if settings.tracking == "hard" else nodes[:1]
    lbw[rows["q"], fixed] = ubw[rows["q"], fixed] = q_des[fixed].T
    lbw[rows["qd"], 0] = ubw[rows["qd"], 0] = qd_des[0]
    kept = np.ones(d_w.size1(), dtype=bool)
    if settings.tracking == "prescribed":
        for key, values in (("q", q_des), ("qd", qd_des), ("qdd", qdd_des)):
            lbw[rows[key]] = ubw[rows[key]] = values.T
        # the kinematic defects (rows that involve q or qd) are dropped: free constraints
        kin_cols = np.zeros(nw, dtype=bool)
        kin_cols[rows["q"]] = kin_cols[rows["qd"]] = True
        rows_nz, cols_nz = (np.asarray(v) for v in d_w.sparsity().get_triplet())  # sparse: no dense copy
        kinematic = np.zeros(d_w.size1(), dtype=bool)
        kinematic[rows_nz[kin_cols[cols_nz % nw]]] = True
        kept = ~kinematic
    lbg_local = np.zeros((nc, k))
    if not act:
        lbg_local[n:] = -np.inf  # u - ub <= 0
    lbg = np.concatenate([lbg_local.ravel(order="F"), np.where(kept, 0.0, -np.inf)])
    ubg = np.concatenate([np.zeros(nc * k), np.where(kept, 0.0, np.inf)])

    # Initial guess: the desired kinematics and the bounded QP at the desired states.
    fs = build_frames(model, t_pts, q_des, qd_des, qdd_des, f_hand)
    sig0, _, _, _ = dual_newton(fs.A, fs.b, fs.ub, p=2)
    act0 = np.clip(sig0 / np.maximum(fs.ub, 1e-9), 0, 1)
    w0 = np.vstack([q_des.T, qd_des.T, qdd_des.T] + ([act0.T, act0.T] if act else [sig0.T]))
    w0 = np.clip(w0, lbw, ubw)
    return Transcription(nlp, custom, lbw.ravel(order="F"), ubw.ravel(order="F"), lbg, ubg, w0.ravel(order="F"),
                         k, rows, t_pts, nodes, weights, q_des, f_hand, tracking_weight, point, float(settings.p),
                         d_w, d_r,
                         deriv_info, kept)


def solve_collocation(model: ArmModel, motion: Motion, settings: CollocationSettings | None = None
                      ) -> CollocationResult:
    """Solve the optimal control problem over the motion; failures come back as a result."""
    settings = settings or CollocationSettings()
    t_setup = time.perf_counter()
    tr = transcribe(model, motion, settings)
    n, nodes, rows, act = model.data.n_dof, tr.nodes, tr.rows, settings.activation_dynamics
    plugin_opts = {"print_time": False, "ipopt.sb": "yes", **tr.derivative_functions, **settings.casadi_options}
    ipopt_opts = {"print_level": settings.print_level, "tol": settings.tol, "max_iter": settings.max_iter,
                  "linear_solver": "mumps", "hessian_approximation": "exact", "mu_strategy": "adaptive",
                  **IPOPT_LINEAR_OPTIONS}
    solver = ca.nlpsol("collocation", "ipopt", tr.nlp,
                       {**{"ipopt." + key: val for key, val in ipopt_opts.items()}, **plugin_opts})
    setup_s = time.perf_counter() - t_setup
    t_solve = time.perf_counter()
    status_note = ""
    try:
        sol = solver(x0=tr.x0, lbx=tr.lbx, ubx=tr.ubx, lbg=tr.lbg, ubg=tr.ubg)
        x_opt = np.asarray(sol["x"]).ravel()
    except RuntimeError as exc:  # an evaluation error inside IPOPT's callbacks
        status_note = str(exc).strip().splitlines()[-1]
        x_opt = tr.x0
    solve_s = time.perf_counter() - t_solve
    stats = solver.stats()
    val = tr.evaluate(x_opt)
    w_opt = val["w"]
    kept = tr.kept_defects if tr.kept_defects is not None else np.ones(val["defects"].size, dtype=bool)
    g = np.abs(np.concatenate([val["defects"][kept], val["local"][:n].ravel()]))
    cost = float((val["effort"] + tr.tracking_weight * val["track"]).ravel() @ tr.weights)
    sig_v, ub_v = val["sigma_Ncm2"].T, val["ub_Ncm2"].T
    act_v = w_opt[rows["a"]].T if act else sig_v / np.maximum(ub_v, 1e-12)
    status = str(stats.get("return_status", "")) or status_note
    timings = {key[len("t_wall_"):]: float(sec) for key, sec in stats.items() if key.startswith("t_wall_")}
    return CollocationResult(
        success=bool(stats.get("success", False)) and not status_note, status=status,
        iterations=int(stats.get("iter_count", 0)), time_setup_s=setup_s, time_solve_s=solve_s,
        cost=cost, max_violation=float(g.max()) if g.size else 0.0,
        t_s=tr.t_s[nodes], q_rad=w_opt[rows["q"]].T[nodes], qd_rad_s=w_opt[rows["qd"]].T[nodes],
        qdd_rad_s2=w_opt[rows["qdd"]].T[nodes], sigma_Ncm2=sig_v[nodes], activation=act_v[nodes],
        excitation=w_opt[rows["u"]].T[nodes] if act else None,
        q_desired_rad=tr.q_desired_rad[nodes], settings=settings,
        info={"f_hand_N": tr.f_hand_N[nodes], "variables": int(tr.x0.size), "constraints": int(tr.lbg.size),
              "timings_s": timings, "note": status_note, **tr.info},
    )


def forward_replay(model: ArmModel, result: CollocationResult, dt_s: float = 0.0025) -> np.ndarray:
    """Simulate the optimal stresses open loop from the optimal initial state: stresses
    interpolated linearly between nodes (as the transcription assumes) and held over
    ``dt_s`` steps, RK4.  Returns the drift from the optimised trajectory at the nodes
    (N + 1, n), degrees; it measures how far the optimum is from a true simulation."""
    from solvers.trajectory.tracking import simulate

    t_fine = np.arange(result.t_s[0], result.t_s[-1] + 0.5 * dt_s, dt_s)
    mid = np.append(0.5 * (t_fine[:-1] + t_fine[1:]), t_fine[-1])
    sig = np.array([np.interp(mid, result.t_s, result.sigma_Ncm2[:, j])
                    for j in range(result.sigma_Ncm2.shape[1])]).T
    f_hand = result.info["f_hand_N"][np.clip(np.searchsorted(result.t_s, mid, side="right") - 1,
                                             0, result.t_s.size - 1)]
    x0 = np.concatenate([result.q_rad[0], result.qd_rad_s[0]])
    states = simulate(model, x0, sig, f_hand, t_fine)
    n = model.data.n_dof
    q_fine = np.array([np.interp(result.t_s, t_fine, states[:, j]) for j in range(n)]).T
    return np.degrees(q_fine - result.q_rad)


def nodes_frame_problems(model: ArmModel, result: CollocationResult):
    """The per-node static problems at the optimised states (for scoring and the Bellman check)."""
    return build_frames(model, result.t_s, result.q_rad, result.qd_rad_s, result.qdd_rad_s2,
                        result.info["f_hand_N"])


