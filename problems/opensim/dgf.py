"""OpenSim's DeGrooteFregly2016Muscle with a compliant tendon, in the implicit form Moco solves: the
muscle-tendon equilibrium at a normalised tendon force and its time derivative.

A muscle's state is its activation ``a`` and normalised tendon force ``F~t`` (tendon force / F_max);
``dF~t`` (its time derivative) is the implicit formulation's extra variable.  Given the muscle-tendon
length ``l_MT`` and lengthening speed ``v_MT`` along the prescribed motion (from OpenSim's path):

* tendon length ``l_T = l_Ts l~T`` with ``l~T = ln((F~t + c3) / c1) / kT + c2`` (the tendon curve's
  inverse, ``kT = ln((1 + c3) / c1) / strain``), its speed ``v_T = l_Ts dF~t / (c1 kT exp(kT (l~T - c2)))``;
* fibre along the tendon ``l_MT - l_T``, fibre length ``l_M = sqrt((l_MT - l_T)^2 + w^2)`` (constant
  thickness, ``w = l_opt sin(alpha_opt)``), ``cos(alpha) = (l_MT - l_T) / l_M``;
* fibre speed ``v_M = (v_MT - v_T) cos(alpha)``, normalised by ``v_max l_opt``;
* the equilibrium residual ``F~t - (a f_L(l~M) f_V(v~M) + f_PE(l~M) + beta v~M) cos(alpha)``: zero for a
  consistent state (OpenSim's ``calcEquilibriumResidual``; a test compares the two).

So the tendon force of a muscle in a consistent state is ``F_max (a gain + passive)`` with ``gain = f_L f_V
cos(alpha)`` and ``passive = (f_PE + beta v~M) cos(alpha)``: what it can add per unit of activation, and
what it exerts whatever its activation, *at that fibre state* (:func:`fibre_terms`).  The curves' constants
are the published model's (De Groote et al. 2016, as OpenSim 4.6 modified them so that f_L(1) = 1,
f_V(-1) = 0, f_V(0) = 1 and the tendon curve passes through 0 at zero strain).

This module is the one place the suite writes these equations.  :func:`read_parameters` (child process,
OpenSim imported there) reads each muscle's properties; CasADi is imported only where the equations
are formed (OpenSim and CasADi in one process crash)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import casadi as ca

#: The active force-length curve: three Gaussian-like terms (b1, b2, b3, b4) each.
ACTIVE_FL = ((0.8150671134243542, 1.055033428970575, 0.162384573599574, 0.063303448465465),
             (0.433004984392647, 0.716775413397760, -0.029947116970696, 0.200356847296188),
             (0.1, 1.0, 0.353553390593274, 0.0))
PASSIVE_K = 4.0  # kPE
MIN_NORM_FIBRE_LENGTH = 0.2
TENDON_C = (0.2, 1.0, 0.2)  # c1, c2, c3
FV_D = (-0.3211346127989808, -8.149, -0.374, 0.8825327733249912)  # d1 .. d4
#: The implicit form's bounds as Moco sets them: the tendon-force state's and its derivative's.
NORM_TENDON_FORCE_BOUNDS = (0.0, 5.0)
NORM_TENDON_FORCE_RATE_BOUNDS = (-1000.0, 1000.0)

#: Each muscle's properties, in this order (arrays of m in :func:`read_parameters`' dict).
PARAMETERS = ("max_isometric_force_N", "optimal_fiber_length_m", "tendon_slack_length_m",
              "pennation_angle_at_optimal_rad", "max_contraction_velocity_per_s", "tendon_strain_at_one_norm_force",
              "passive_fiber_strain_at_one_norm_force", "active_force_width_scale", "fiber_damping",
              "ignore_passive_fiber_force")


def _curves(lmt, vmt, ft, dft, par):
    """(gain, passive, normalised fibre length, normalised fibre velocity) of one muscle (CasADi symbols);
    ``par`` its PARAMETERS in order."""
    import casadi as ca

    _, l_opt, l_ts, alpha_opt, v_max, strain, e0, width, damping, no_passive = par
    c1, c2, c3 = TENDON_C
    k_t = float(np.log((1.0 + c3) / c1)) / strain
    norm_lt = ca.log((ft + c3) / c1) / k_t + c2
    norm_vt = dft / (c1 * k_t * ca.exp(k_t * (norm_lt - c2)))
    along = lmt - l_ts * norm_lt
    fibre_w = l_opt * ca.sin(alpha_opt)
    l_m = ca.sqrt(along ** 2 + fibre_w ** 2)
    cos_a = along / l_m
    norm_lm = l_m / l_opt
    norm_vm = (vmt - l_ts * norm_vt) * cos_a / (v_max * l_opt)
    x = (norm_lm - 1.0) / width + 1.0
    f_l = sum(b1 * ca.exp(-0.5 * (x - b2) ** 2 / (b3 + b4 * x) ** 2) for b1, b2, b3, b4 in ACTIVE_FL)
    d1, d2, d3, d4 = FV_D
    tv = d2 * norm_vm + d3
    f_v = d1 * ca.log(tv + ca.sqrt(tv ** 2 + 1.0)) + d4
    offset = ca.exp(PASSIVE_K * (MIN_NORM_FIBRE_LENGTH - 1.0) / e0)
    f_pe = (ca.exp(PASSIVE_K * (norm_lm - 1.0) / e0) - offset) / (float(np.exp(PASSIVE_K)) - offset)
    f_pe = ca.if_else(no_passive > 0.5, 0.0, f_pe)
    return f_l * f_v * cos_a, (f_pe + damping * norm_vm) * cos_a, norm_lm, norm_vm


def equilibrium_function() -> ca.Function:
    """One muscle's equilibrium residual ``r(l_MT, v_MT, a, F~t, dF~t, parameters)`` (normalised force), a
    scalar SX function for mapping over every muscle at every point."""
    import casadi as ca

    lmt, vmt, a, ft, dft = (ca.SX.sym(s) for s in ("lmt", "vmt", "a", "ft", "dft"))
    par = ca.SX.sym("par", len(PARAMETERS))
    gain, passive, _, _ = _curves(lmt, vmt, ft, dft, [par[i] for i in range(len(PARAMETERS))])
    return ca.Function("dgf_equilibrium", [lmt, vmt, a, ft, dft, par], [ft - (a * gain + passive)])


def terms_function() -> ca.Function:
    """One muscle's ``(gain, passive, l~M, v~M)`` at ``(l_MT, v_MT, F~t, dF~t, parameters)``."""
    import casadi as ca

    lmt, vmt, ft, dft = (ca.SX.sym(s) for s in ("lmt", "vmt", "ft", "dft"))
    par = ca.SX.sym("par", len(PARAMETERS))
    out = _curves(lmt, vmt, ft, dft, [par[i] for i in range(len(PARAMETERS))])
    return ca.Function("dgf_terms", [lmt, vmt, ft, dft, par], list(out))


def parameter_matrix(params: dict) -> np.ndarray:
    """(len(PARAMETERS), m): the muscles' properties as the functions above take them, a muscle a column."""
    return np.array([np.asarray(params[key], dtype=float) for key in PARAMETERS])


def fibre_terms(params: dict, lmt: np.ndarray, vmt: np.ndarray, ft: np.ndarray, dft: np.ndarray) -> dict:
    """Per frame and muscle (arrays (F, m)): ``gain_N`` (the tendon force a unit of activation adds at this
    fibre state), ``passive_N`` (the tendon force at activation 0 at this state), ``norm_fiber_length`` and
    ``norm_fiber_velocity``: :func:`_curves` at the given states, times F_max."""
    par = parameter_matrix(params)
    big_f, m = lmt.shape
    fn = terms_function().map(big_f * m)
    tiled = np.tile(par, (1, big_f))  # frame-major: muscle index fastest
    out = [np.asarray(v).reshape(big_f, m) for v in fn(lmt.ravel()[None, :], vmt.ravel()[None, :],
                                                         ft.ravel()[None, :], dft.ravel()[None, :], tiled)]
    f_max = par[0][None, :]
    return {"gain_N": out[0] * f_max, "passive_N": out[1] * f_max, "norm_fiber_length": out[2],
            "norm_fiber_velocity": out[3]}


def equilibrium_residual(params: dict, lmt, vmt, a, ft, dft) -> np.ndarray:
    """The equilibrium residual (F, m) at given states (numpy arrays (F, m))."""
    terms = fibre_terms(params, lmt, vmt, ft, dft)
    f_max = np.asarray(params["max_isometric_force_N"], dtype=float)[None, :]
    return ft - (a * terms["gain_N"] + terms["passive_N"]) / f_max


def read_parameters(muscles: list) -> dict | None:
    """Each muscle's PARAMETERS (arrays of m, in the order given) where every one of ``muscles`` (OpenSim
    objects) is a DeGrooteFregly2016Muscle, and ``compliant``: whether each keeps its tendon compliance;
    None where one is of another kind.  Child process only (imports OpenSim)."""
    import opensim as osim

    rows = {key: [] for key in PARAMETERS}
    compliant = []
    for muscle in muscles:
        mu = osim.DeGrooteFregly2016Muscle.safeDownCast(muscle)
        if mu is None:
            return None
        for key, value in zip(PARAMETERS, (
                mu.get_max_isometric_force(), mu.get_optimal_fiber_length(), mu.get_tendon_slack_length(),
                mu.get_pennation_angle_at_optimal(), mu.get_max_contraction_velocity(),
                mu.get_tendon_strain_at_one_norm_force(), mu.get_passive_fiber_strain_at_one_norm_force(),
                mu.get_active_force_width_scale(), mu.get_fiber_damping(),
                float(mu.get_ignore_passive_fiber_force()))):
            rows[key].append(float(value))
        compliant.append(not mu.get_ignore_tendon_compliance())
    return {**{key: np.array(v) for key, v in rows.items()}, "compliant": np.array(compliant, dtype=bool)}


def equilibrium_tendon_force(muscle, lmt: float, vmt: float, activation: float) -> float:
    """The normalised tendon force at fibre-tendon equilibrium with the tendon's length steady (``dF~t`` = 0,
    as OpenSim's ``computeInitialFiberEquilibrium``), by OpenSim's own ``calcEquilibriumResidual`` of a
    DeGrooteFregly2016Muscle; 0 where the residual is >= 0 already there (a slack tendon: OpenSim's bisection
    then throws "same sign at bounds"), the upper bound 5 where it is <= 0 there.  Child process only."""
    from scipy.optimize import brentq

    lo, hi = NORM_TENDON_FORCE_BOUNDS

    def residual(ft: float) -> float:
        return muscle.calcEquilibriumResidual(lmt, vmt, activation, ft, 0.0)

    r_lo, r_hi = residual(lo), residual(hi)
    if r_lo >= 0.0:
        return lo
    if r_hi <= 0.0:
        return hi
    return float(brentq(residual, lo, hi, xtol=1e-13, rtol=4 * np.finfo(float).eps, maxiter=200))


def opensim_residuals(model_path, lmt, vmt, a, ft, dft) -> dict:
    """OpenSim's own ``calcEquilibriumResidual`` and the model's parameters at given states (arrays (S, m)
    over the model's muscles): what a test compares :func:`equilibrium_residual` with.  Child process only."""
    import opensim as osim

    model = osim.Model(str(model_path))
    model.initSystem()
    muscles = [model.getMuscles().get(j) for j in range(model.getMuscles().getSize())]
    out = np.empty(lmt.shape)
    for j, muscle in enumerate(muscles):
        mu = osim.DeGrooteFregly2016Muscle.safeDownCast(muscle)
        for s in range(lmt.shape[0]):
            out[s, j] = mu.calcEquilibriumResidual(float(lmt[s, j]), float(vmt[s, j]), float(a[s, j]),
                                                   float(ft[s, j]), float(dft[s, j]))
    params = read_parameters(muscles)
    return {"residual": out, **{key: params[key] for key in PARAMETERS}}


class NotAllMuscles(ValueError):
    """A model with compliant tendons asked for has a path actuator that is no muscle (a one-line message)."""


def processed(model, compliant: bool, passive: bool, reserves_Nm: float = 0.0):
    """``model`` (an osim.Model) with its muscles DeGrooteFregly2016 as Moco wants them, processed: rigid
    tendons, or compliant ones in Moco's implicit form (the tendon force's derivative a variable) for every
    muscle, also those whose own file ignores its tendon's compliance (the replacement keeps that flag); the
    passive fibre force off unless ``passive``; reserves of ``reserves_Nm`` where > 0.  Child process only."""
    import opensim as osim

    proc = osim.ModelProcessor(model)
    proc.append(osim.ModOpReplaceMusclesWithDeGrooteFregly2016())
    if compliant:
        proc.append(osim.ModOpUseImplicitTendonComplianceDynamicsDGF())
    else:
        proc.append(osim.ModOpIgnoreTendonCompliance())
    if not passive:
        proc.append(osim.ModOpIgnorePassiveFiberForcesDGF())
    if reserves_Nm > 0:
        proc.append(osim.ModOpAddReserves(float(reserves_Nm)))
    out = proc.process()
    if compliant:
        out.initSystem()
        acts = [out.getActuators().get(i) for i in range(out.getActuators().getSize())]
        others = [a.getName() for a in acts if a.get_appliesForce() and osim.PathActuator.safeDownCast(a) is not None
                  and osim.DeGrooteFregly2016Muscle.safeDownCast(a) is None]
        if others:  # a path actuator that is no muscle has no tendon: the transcription's muscles are all DGF
            raise NotAllMuscles(f"compliant tendons need every path actuator to be a muscle; {', '.join(others[:4])}"
                             f"{' ...' if len(others) > 4 else ''} {'is' if len(others) == 1 else 'are'} not")
        muscles = out.updMuscles()
        for i in range(muscles.getSize()):
            mu = osim.DeGrooteFregly2016Muscle.safeDownCast(muscles.get(i))
            if mu is not None:  # Moco's operator sets the implicit form only where compliance was on already
                mu.set_ignore_tendon_compliance(False)
                mu.set_tendon_compliance_dynamics_mode("implicit")
    out.finalizeConnections()
    return out
