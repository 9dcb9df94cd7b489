"""Direct collocation's settings (:class:`CollocationSettings`, the harness's ``collocation`` section), its
transcriptions (:class:`Trapezoidal`, :class:`HermiteSimpson`) and the activation dynamics every transcription
shares (:func:`activation_rate`); the NLP itself is :mod:`solvers.trajectory.collocation`'s."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import casadi as ca
import numpy as np

from problems.schema import within
from solvers.trajectory.ipopt_options import check_casadi_options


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
DERIVATIVES = ("compiled", "vm", "casadi")
# MUMPS with METIS ordering: dc_p2 + activation dynamics on salute_load_step at 600 intervals
# took 110 s with MUMPS's default ordering and 33.6 s with METIS (first version of this code).
# Scaling off measured no worse (100 intervals: 1.15 s with it, 0.96 s without; within noise).
IPOPT_LINEAR_OPTIONS = {"mumps_pivot_order": 5, "mumps_permuting_scaling": 0, "mumps_scaling": 0}


TRACKING = ("weighted", "hard", "prescribed")
TENDONS = ("rigid", "compliant")
MESHES = ("frames", "even")
OBJECTIVES = ("stress", "excitation")
#: The most mesh intervals a case may ask for.  Peak memory of dc_p2 on the salute grew by 0.24 MB an
#: interval (163 MB at 100, 387 MB at 1000, 868 MB at 3000 intervals; IPOPT with MUMPS, 2026-12-22), so
#: that this many need ~10 GB, most of what a 2-core, 24 GB machine can give (10^7 had allocated until
#: std::bad_alloc).
MB_PER_INTERVAL = 0.24
MAX_INTERVALS = 40_000
INTERVALS_WHY = (f"~{MB_PER_INTERVAL:g} MB of memory an interval; {MAX_INTERVALS} need "
                 f"~{MAX_INTERVALS * MB_PER_INTERVAL / 1e3:.0f} GB")


@dataclass(frozen=True)
class CollocationSettings:
    #: entries the method and its backend set (dc_p2 / dc_p3, the scheme): not settings a case overrides
    SET_BY_METHOD: ClassVar[tuple[str, ...]] = ("p", "scheme")
    # the criterion's exponent, >= 1 (an input of the compiled point functions, so that every p
    # shares one compiled library: one C compile per model and dynamics, not one per criterion)
    p: float = field(default=2.0, metadata=within(2.0, 1e3, why="sum |sigma|^p twice differentiable from p = 2"))
    scheme: str = "trapezoidal"
    intervals: int = field(default=100, metadata=within(1, MAX_INTERVALS, why=INTERVALS_WHY))
    # "weighted": w |q - q_d|^2 in the cost; "hard": q = q_d at the nodes; "prescribed": q, qd
    # and qdd all equal the desired motion at every point and the kinematic defects are dropped
    # (as MocoInverse does): what is left is the muscles' (and activations') problem alone.
    tracking: str = "weighted"
    tracking_weight: float = field(default=1e6, metadata=within(0.0, 1e15, low_open=True))  # per rad^2, per s
    activation_dynamics: bool = True
    tau_activation_s: float = field(default=0.015, metadata=within(0.0, 10.0, low_open=True))
    tau_deactivation_s: float = field(default=0.060, metadata=within(0.0, 10.0, low_open=True))
    #: b of the smooth switch 0.5 tanh(b (e - a)) between activation and deactivation: 10 here (close to the
    #: time constants), 0.1 in OpenSim's DeGrooteFregly2016Muscle by default (its original publication's)
    activation_smoothing: float = field(default=10.0, metadata=within(0.0, 1e4, low_open=True))
    #: on problems from OpenSim files: "stress", the static criterion's integral sum |sigma|^p dt; or
    #: "excitation", MocoInverse's: integral (sum_muscles e^p + sum_actuators |control|^p) dt with the initial
    #: activation equal to the initial excitation (its MocoControlGoal and MocoInitialActivationGoal)
    objective: str = "stress"
    #: on problems from OpenSim files: the points of the transcription, "frames" (the problem's own: every frame,
    #: or ``intervals`` + 1 of them evenly spread; Hermite-Simpson where midpoints are frames), or "even" (a mesh
    #: of ``intervals`` equal intervals over the problem's time span, with midpoints for Hermite-Simpson, its
    #: frames built there by OpenSim on the motion's own curves)
    mesh: str = "frames"
    #: on problems from OpenSim files: "rigid" tendons, or "compliant" ones (DeGrooteFregly2016 muscles with a
    #: normalised tendon-force state in Moco's implicit form: solvers.trajectory.tendon_collocation)
    tendon: str = "rigid"
    #: w of Moco's term for the implicit form's derivatives, w int sum (dF~t/dt)^2 dt (MocoInverse: 0.01)
    tendon_force_rate_weight: float = field(default=0.01, metadata=within(0.0, 1e6))
    #: with compliant tendons: also solve the same muscles with rigid tendons on the same points, for the
    #: per-muscle comparison (the tendon_compliance metric and figure)
    compare_rigid_tendons: bool = True
    tol: float = field(default=1e-8, metadata=within(0.0, 1.0, low_open=True))
    max_iter: int = field(default=500, metadata=within(1, 1_000_000))
    print_level: int = field(default=0, metadata=within(0, 12, why="IPOPT's print levels"))
    # "compiled": per-point derivative blocks compiled to C once (cached) and assembled;
    # "vm": the same blocks in CasADi's virtual machine; "casadi": CasADi's generic AD of
    # the whole NLP graph (an independent path, for checks).
    derivatives: str = "compiled"
    casadi_options: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"unknown scheme '{self.scheme}' (valid: {', '.join(SCHEMES)})")
        if self.tracking not in TRACKING:
            raise ValueError(f"unknown tracking '{self.tracking}' (valid: {', '.join(TRACKING)})")
        if self.derivatives not in DERIVATIVES:
            raise ValueError(f"unknown derivatives '{self.derivatives}' (valid: {', '.join(DERIVATIVES)})")
        if self.intervals < 1:
            raise ValueError(f"intervals must be >= 1, got {self.intervals}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if not (np.isfinite(self.p) and self.p >= 2.0):
            raise ValueError(f"p must be finite and >= 2 (sum |sigma|^p is twice differentiable there, as IPOPT "
                             f"needs), got {self.p!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"unknown objective '{self.objective}' (valid: {', '.join(OBJECTIVES)})")
        if self.mesh not in MESHES:
            raise ValueError(f"unknown mesh '{self.mesh}' (valid: {', '.join(MESHES)})")
        if self.tendon not in TENDONS:
            raise ValueError(f"unknown tendon '{self.tendon}' (valid: {', '.join(TENDONS)})")
        for name in ("tol", "tracking_weight", "tau_activation_s", "tau_deactivation_s", "activation_smoothing"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        check_casadi_options(self.casadi_options)  # data against a schema: nothing is built or opened


def activation_rate(e, a, settings: CollocationSettings):
    """da/dt for excitation e and activation a (CasADi expressions): De Groote et al. (2016)'s smooth switch
    between the activation and deactivation time constants, each scaled by 0.5 + 1.5 a."""
    f = 0.5 * ca.tanh(settings.activation_smoothing * (e - a))
    scale = 0.5 + 1.5 * a
    rate_act = 1.0 / (settings.tau_activation_s * scale)
    rate_deact = scale / settings.tau_deactivation_s
    return (rate_act * (f + 0.5) + rate_deact * (0.5 - f)) * (e - a)
