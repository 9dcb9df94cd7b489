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
uses CasADi's exact Hessian and MUMPS.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from problems.equations import ArmModel
from problems.frames import build_frames
from problems.motions import Motion
from solvers.dual_newton import dual_newton


class Trapezoidal:
    name = "trapezoidal"
    points_per_interval = 1

    def defects(self, x, f, h):
        """x, f: (rows, N + 1) at the nodes."""
        return x[:, 1:] - x[:, :-1] - h / 2 * (f[:, :-1] + f[:, 1:])

    def weights(self, intervals: int, h: float) -> np.ndarray:
        w = np.full(intervals + 1, h)
        w[[0, -1]] = h / 2
        return w

    def nodes(self, intervals: int) -> np.ndarray:
        return np.arange(intervals + 1)


class HermiteSimpson:
    """Separated Hermite-Simpson: midpoints are variables, interleaved with the nodes."""

    name = "hermite_simpson"
    points_per_interval = 2

    def defects(self, x, f, h):
        """x, f: (rows, 2N + 1), even columns nodes, odd columns midpoints."""
        xk, xm, xk1 = x[:, 0:-1:2], x[:, 1::2], x[:, 2::2]
        fk, fm, fk1 = f[:, 0:-1:2], f[:, 1::2], f[:, 2::2]
        simpson = xk1 - xk - h / 6 * (fk + 4 * fm + fk1)
        hermite = xm - (0.5 * (xk + xk1) + h / 8 * (fk - fk1))
        return ca.vertcat(simpson, hermite)

    def weights(self, intervals: int, h: float) -> np.ndarray:
        w = np.zeros(2 * intervals + 1)
        w[0:-1:2] += h / 6
        w[2::2] += h / 6
        w[1::2] = 4 * h / 6
        return w

    def nodes(self, intervals: int) -> np.ndarray:
        return np.arange(0, 2 * intervals + 1, 2)


SCHEMES = {"trapezoidal": Trapezoidal, "hermite_simpson": HermiteSimpson}


@dataclass(frozen=True)
class CollocationSettings:
    p: float = 2.0
    scheme: str = "trapezoidal"
    intervals: int = 100
    tracking: str = "weighted"  # or "hard"
    tracking_weight: float = 1e6  # per rad^2, in the cost units per second
    activation_dynamics: bool = False
    tau_activation_s: float = 0.015
    tau_deactivation_s: float = 0.060
    tol: float = 1e-8
    max_iter: int = 500
    print_level: int = 0
    jit: bool = False  # compile the NLP's functions with the system C compiler
    casadi_options: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"unknown scheme '{self.scheme}' (valid: {', '.join(SCHEMES)})")
        if self.tracking not in ("weighted", "hard"):
            raise ValueError(f"unknown tracking '{self.tracking}' (valid: weighted, hard)")
        if self.intervals < 1:
            raise ValueError(f"intervals must be >= 1, got {self.intervals}")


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


def _activation_rate(e, a, settings: CollocationSettings):
    f = 0.5 * ca.tanh(10.0 * (e - a))
    scale = 0.5 + 1.5 * a
    rate_act = 1.0 / (settings.tau_activation_s * scale)
    rate_deact = scale / settings.tau_deactivation_s
    return (rate_act * (f + 0.5) + rate_deact * (0.5 - f)) * (e - a)


def solve_collocation(model: ArmModel, motion: Motion, settings: CollocationSettings | None = None
                      ) -> CollocationResult:
    """Solve the optimal control problem over the motion; failures come back as a result."""
    settings = settings or CollocationSettings()
    motion.validate(model.data)
    t_setup = time.perf_counter()
    scheme = SCHEMES[settings.scheme]()
    n, m = model.data.n_dof, model.data.n_muscles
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

    opti = ca.Opti()
    Q, QD, QDD = opti.variable(n, k), opti.variable(n, k), opti.variable(n, k)
    U = opti.variable(m, k)  # stresses, or excitations with activation dynamics
    ub = model.deliverable_stress.map(k)(Q, QD)
    if settings.activation_dynamics:
        ACT = opti.variable(m, k)
        sigma = ACT * ub
        act_rate = _activation_rate(U, ACT, settings)
        x, f = ca.vertcat(Q, QD, ACT), ca.vertcat(QD, QDD, act_rate)
        opti.subject_to(opti.bounded(0, ca.vec(U), 1))
        opti.subject_to(opti.bounded(0, ca.vec(ACT), 1))
    else:
        ACT = None
        sigma = U
        x, f = ca.vertcat(Q, QD), ca.vertcat(QD, QDD)
        opti.subject_to(ca.vec(U) >= 0)
        opti.subject_to(ca.vec(U - ub) <= 0)
    defects = scheme.defects(x, f, h)
    residual = model.dynamics_residual.map(k)(Q, QD, QDD, sigma, ca.DM(f_hand.T))
    opti.subject_to(ca.vec(defects) == 0)
    opti.subject_to(ca.vec(residual) == 0)
    opti.subject_to(Q[:, 0] == q_des[0])
    opti.subject_to(QD[:, 0] == qd_des[0])
    nodes = scheme.nodes(big_n)
    if settings.tracking == "hard":
        opti.subject_to(ca.vec(Q[:, nodes[1:]]) == ca.vec(ca.DM(q_des[nodes[1:]].T)))
    weights = ca.DM(scheme.weights(big_n, h))
    integer_p = float(settings.p).is_integer()
    effort = ca.sum1(sigma ** settings.p) if integer_p else ca.sum1(ca.fmax(sigma, 0) ** settings.p)
    cost = effort @ weights
    if settings.tracking == "weighted":
        cost += settings.tracking_weight * (ca.sum1((Q - ca.DM(q_des.T)) ** 2) @ weights)
    opti.minimize(cost)

    # Initial guess: the desired kinematics and the bounded QP at the desired states.
    fs = build_frames(model, t_pts, q_des, qd_des, qdd_des, f_hand)
    sig0, _, _, _ = dual_newton(fs.A, fs.b, fs.ub, p=2)
    opti.set_initial(Q, q_des.T)
    opti.set_initial(QD, qd_des.T)
    opti.set_initial(QDD, qdd_des.T)
    act0 = np.clip(sig0 / np.maximum(fs.ub, 1e-9), 0, 1)
    if settings.activation_dynamics:
        opti.set_initial(U, act0.T)
        opti.set_initial(ACT, act0.T)
    else:
        opti.set_initial(U, sig0.T)
    plugin_opts = {"print_time": False, "ipopt.sb": "yes", **settings.casadi_options}
    if settings.jit:
        plugin_opts.update({"jit": True, "compiler": "shell",
                            "jit_options": {"flags": ["-O1"], "verbose": False}})
    opti.solver("ipopt", plugin_opts,
                {"print_level": settings.print_level, "tol": settings.tol,
                 "max_iter": settings.max_iter, "linear_solver": "mumps",
                 "hessian_approximation": "exact", "mu_strategy": "adaptive"})
    setup_s = time.perf_counter() - t_setup
    t_solve = time.perf_counter()
    try:
        sol = opti.solve()
        value = sol.value
    except RuntimeError:
        value = opti.debug.value
    solve_s = time.perf_counter() - t_solve
    stats = opti.stats()
    g = np.abs(np.asarray(value(ca.vertcat(ca.vec(defects), ca.vec(residual))))).ravel()
    sig_val = np.asarray(value(sigma)).reshape(m, k).T
    ub_val = np.asarray(value(ub)).reshape(m, k).T
    act_val = (np.asarray(value(ACT)).reshape(m, k).T if ACT is not None
               else sig_val / np.maximum(ub_val, 1e-12))
    pick = lambda var, rows: np.asarray(value(var)).reshape(rows, k).T[nodes]  # noqa: E731
    return CollocationResult(
        success=bool(stats.get("success", False)), status=str(stats.get("return_status", "")),
        iterations=int(stats.get("iter_count", 0)), time_setup_s=setup_s, time_solve_s=solve_s,
        cost=float(value(cost)), max_violation=float(g.max()) if g.size else 0.0,
        t_s=t_pts[nodes], q_rad=pick(Q, n), qd_rad_s=pick(QD, n), qdd_rad_s2=pick(QDD, n),
        sigma_Ncm2=sig_val[nodes], activation=act_val[nodes],
        excitation=pick(U, m) if settings.activation_dynamics else None,
        q_desired_rad=q_des[nodes], settings=settings,
        info={"f_hand_N": f_hand[nodes], "variables": int(opti.nx), "constraints": int(opti.ng)},
    )


def forward_replay(model: ArmModel, result: CollocationResult, dt_s: float = 0.0025) -> np.ndarray:
    """Simulate the optimal stresses open loop from the optimal initial state: stresses
    interpolated linearly between nodes (as the transcription assumes) and held over
    ``dt_s`` steps, RK4.  Returns the drift from the optimised trajectory at the nodes
    (N + 1, n), degrees; it measures how far the optimum is from a true simulation."""
    from solvers.tracking import simulate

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


