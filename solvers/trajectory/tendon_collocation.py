"""Direct collocation on a problem's own frames with compliant tendons: OpenSim's DeGrooteFregly2016Muscle
in Moco's implicit form (:mod:`problems.opensim.dgf`), the motion prescribed.

Per point and muscle the variables are the activation ``a``, the excitation ``e`` (with activation
dynamics), the normalised tendon force ``F~t`` and its time derivative ``dF~t``; per actuator its value.
At every point:

* the dynamics ``A_j sigma_j = b_j``, a muscle's stress its whole tendon force ``F_max F~t / pcsa``;
* fibre-tendon equilibrium, ``F~t = (a f_L f_V + f_PE + beta v~M) cos(alpha)`` at the fibre state that
  ``F~t``, ``dF~t`` and the muscle-tendon length and speed (from OpenSim's path along the motion) give;
* ``d F~t / dt = dF~t`` and ``da/dt = f(e, a)`` as trapezoidal or Hermite-Simpson defects (as
  :mod:`solvers.trajectory.frames_collocation`; Moco's transcription where the points are its mesh
  points and midpoints).

The cost adds Moco's term for the implicit form's derivatives, ``w int sum dF~t^2`` (MocoInverse: w = 0.01,
``collocation.tendon_force_rate_weight``), to the objective of ``collocation.objective``; with ``"stress"``
that objective's stresses are the activation-driven part of the tendon forces (what the row reports and is
scored on: the tendon force less what the muscle exerts at activation 0 at its fibre state, fibre damping).

A row of this method is certified on the frames it faced: at each point's own fibre state, the muscle's
capacity is ``gain`` (the tendon force a unit of activation adds there) and what it exerts at activation 0
(``passive``) leaves the frame's ``b``; its stress is the activation-driven part of its tendon force.  The
static methods' capacity on the same model is OpenSim's equilibrium at full activation with the tendon's
length steady (``dF~t = 0``: the whole lengthening speed in the fibre), so the two differ where the tendon
stretches or recoils fast (the ankle plantarflexors in stance)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.frames import Frames
from problems.opensim import dgf
from solvers.trajectory.collocation_settings import CollocationSettings
from solvers.trajectory.frames_collocation import (
    FramesCollocationResult,
    _block_rows,
    _defects,
    _max_stress_Ncm2,
    _rate_function,
    check_frames,
    node_weights,
    solve_nlp,
)


@dataclass(frozen=True)
class MuscleTendon:
    """What the tendon-compliant muscles need beside the frames (F frames, m muscles)."""

    params: dict  # problems.opensim.dgf.PARAMETERS, arrays of m
    lmt_m: np.ndarray  # (F, m) muscle-tendon length
    vmt_m_s: np.ndarray  # (F, m) its lengthening speed
    min_control: np.ndarray  # (m,) the activation's floor
    max_control: np.ndarray  # (m,)

    @classmethod
    def from_terms(cls, terms: dict) -> "MuscleTendon":
        """From a processed model's frame terms (problems.opensim.builder: its DeGrooteFregly2016 curves, the
        muscle-tendon lengths and speeds, the activation bounds); RuntimeError where the terms have none."""
        if "dgf_compliant" not in terms or not np.asarray(terms["dgf_compliant"]).all():
            raise RuntimeError("the model's muscles are not all DeGrooteFregly2016 with compliant tendons")
        return cls({key: terms[f"dgf_{key}"] for key in dgf.PARAMETERS}, terms["L"], terms["Ldot"],
                   terms["min_control"], terms["max_control"])

    def take(self, idx) -> "MuscleTendon":
        """At the frames ``idx`` only."""
        return MuscleTendon(self.params, self.lmt_m[idx], self.vmt_m_s[idx], self.min_control, self.max_control)


def faced_frames(fs_raw: Frames, mt: MuscleTendon, pcsa_cm2: np.ndarray, ft: np.ndarray, dft: np.ndarray):
    """The frames a row at tendon-force states ``ft``, ``dft`` (F, m) faced, and its stresses' passive part:
    ``(frames, passive_Ncm2)``.  ``fs_raw``'s ``b`` holds the whole tendon forces (nothing moved into it);
    the faced frames' muscle bounds are ``[min, max]_control x gain / pcsa`` at each point's fibre state and
    their ``b`` is less what the muscles exert at activation 0 there (see the module docstring)."""
    from dataclasses import replace

    terms = dgf.fibre_terms(mt.params, mt.lmt_m, mt.vmt_m_s, ft, dft)
    m = mt.lmt_m.shape[1]
    passive = terms["passive_N"] / pcsa_cm2[None, :]
    gain = terms["gain_N"] / pcsa_cm2[None, :]
    lb, ub = fs_raw.lb.copy(), fs_raw.ub.copy()
    lb[:, :m] = mt.min_control[None, :] * gain
    ub[:, :m] = mt.max_control[None, :] * gain
    b = fs_raw.b - np.einsum("fnm,fm->fn", fs_raw.A[:, :, :m], passive)
    return replace(fs_raw, b=b, lb=lb, ub=ub), passive


def solve_compliant(fs_static: Frames, passive0_Ncm2: np.ndarray, mt: MuscleTendon, pcsa_cm2: np.ndarray,
                    settings: CollocationSettings | None = None, start: dict | None = None) -> FramesCollocationResult:
    """Solve the prescribed-motion problem with compliant tendons (module docstring) on the frames as the
    static methods face them (``fs_static``: bounds the capacity at equilibrium with the tendon steady, ``b``
    less ``A passive0``, ``passive0_Ncm2`` (F, m) the muscles' stress at activation 0 there).  The start is
    the static optimum on those frames, or ``start`` (arrays (F, m) ``a``, ``e``, ``ft``, ``dft``; (F, k) ``s``,
    the actuators' variables) where given.  The result's stresses and activations are those of the frames it
    faced (:func:`faced_frames`, in ``info["faced"]``)."""
    from dataclasses import replace

    settings = settings or CollocationSettings()
    why = check_frames(fs_static, True)
    if why is not None:
        raise ValueError(why)
    t_setup = time.perf_counter()
    act = settings.activation_dynamics
    excitation = settings.objective == "excitation"
    hs = settings.scheme == "hermite_simpson"
    big_f, n = fs_static.b.shape
    m, width = fs_static.n_muscles, fs_static.A.shape[2]
    k = width - m
    if hs and (big_f % 2 == 0 or big_f < 3):
        raise ValueError(f"hermite_simpson needs an odd number of points (mesh points and midpoints), got {big_f}")
    f_max = np.asarray(mt.params["max_isometric_force_N"], dtype=float)
    b_raw = fs_static.b + np.einsum("fnm,fm->fn", fs_static.A[:, :, :m], passive0_Ncm2)
    fs_raw = replace(fs_static, b=b_raw)
    p = float(settings.p)
    weights = node_weights(fs_static.t_s, settings.scheme)

    # a point's variables: [a, e, F~t, dF~t, s] (no e without activation dynamics)
    ne = m if act else 0
    i_ft, i_dft, i_s = m + ne, 2 * m + ne, 3 * m + ne
    nv = i_s + k
    unit = np.ones((big_f, width))
    unit[:, :m] = (f_max / pcsa_cm2)[None, :]  # sigma = F~t F_max / pcsa: the whole tendon force
    if excitation:
        unit[:, m:] = _max_stress_Ncm2()
    cols = np.concatenate([i_ft + np.arange(m), i_s + np.arange(k)])
    x = ca.MX.sym("x", nv * big_f)
    w_mx = ca.reshape(x, nv, big_f)
    a_mx, ft_mx, dft_mx, s_mx = w_mx[:m, :], w_mx[i_ft:i_dft, :], w_mx[i_dft:i_s, :], w_mx[i_s:, :]
    local = ca.mtimes(_block_rows(fs_raw, unit, cols, nv), x) - ca.DM(b_raw.ravel())
    par = np.tile(dgf.parameter_matrix(mt.params), (1, big_f))  # muscle index fastest, as the vectors below
    flat = [ca.reshape(v, 1, -1) for v in (a_mx, ft_mx, dft_mx)]
    equilibrium = dgf.equilibrium_function().map(m * big_f)(
        ca.DM(mt.lmt_m.ravel()[None, :]), ca.DM(mt.vmt_m_s.ravel()[None, :]), *flat, ca.DM(par))
    parts = [local, equilibrium.T, ca.vec(_defects(ft_mx, dft_mx, fs_static.t_s, hs, m))]
    if act:
        e_mx = w_mx[m:2 * m, :]
        rates = ca.reshape(_rate_function(settings).map(m * big_f)(ca.reshape(e_mx, 1, -1), flat[0]), m, big_f)
        parts.append(ca.vec(_defects(a_mx, rates, fs_static.t_s, hs, m)))
        if excitation:  # Moco's initial activation goal
            parts.append(a_mx[:, 0] - e_mx[:, 0])
    g_expr = ca.vertcat(*parts)
    if excitation:
        terms = ca.vertcat(e_mx if act else a_mx, s_mx)
    else:  # the static criterion's stresses: the activation-driven part of the tendon forces (as the row's)
        passive = ca.reshape(dgf.terms_function().map(m * big_f)(
            ca.DM(mt.lmt_m.ravel()[None, :]), ca.DM(mt.vmt_m_s.ravel()[None, :]), flat[1], flat[2], ca.DM(par))[1],
            m, big_f) * ca.DM(np.repeat(f_max[:, None], big_f, axis=1))
        terms = ca.vertcat((ft_mx * ca.DM(np.repeat(f_max[:, None], big_f, axis=1)) - passive)
                           / ca.DM(np.repeat(pcsa_cm2[:, None], big_f, axis=1)), s_mx * ca.DM(unit[:, m:].T))
    per = ca.DM(np.repeat(weights[None, :], width, axis=0))
    effort = terms ** 2 if p == 2 else ca.fabs(terms) ** p
    w_rate = float(settings.tendon_force_rate_weight)
    rate_term = ca.sum1(ca.sum2(ca.DM(np.repeat(weights[None, :], m, axis=0)) * dft_mx ** 2))
    f_expr = ca.sum1(ca.sum2(per * effort)) + w_rate * rate_term
    outputs = ca.Function("tendon_collocation_values", [x], [local, g_expr[local.size1():], f_expr, rate_term])

    # bounds
    lbw, ubw = np.empty((nv, big_f)), np.empty((nv, big_f))
    lbw[:m], ubw[:m] = mt.min_control[:, None], mt.max_control[:, None]
    if act:
        lbw[m:2 * m], ubw[m:2 * m] = mt.min_control[:, None], mt.max_control[:, None]
    lbw[i_ft:i_dft], ubw[i_ft:i_dft] = dgf.NORM_TENDON_FORCE_BOUNDS
    lbw[i_dft:i_s], ubw[i_dft:i_s] = dgf.NORM_TENDON_FORCE_RATE_BOUNDS
    with np.errstate(divide="ignore", invalid="ignore"):
        u_act = unit[:, m:]
        lbw[i_s:] = np.where(u_act > 0, fs_static.lb[:, m:] / u_act, 0.0).T
        ubw[i_s:] = np.where(u_act > 0, fs_static.ub[:, m:] / u_act, 0.0).T

    # the start: the static optimum on the static frames, its tendon forces and their rates
    from solvers.kernels.dual_newton import solve_dual

    sigma0, _, _, _ = solve_dual(fs_static.A, fs_static.b, fs_static.ub, p=2.0, lb=fs_static.lb, compiled=False)
    sigma0 = np.clip(np.where(np.isfinite(sigma0), sigma0, 0.0), fs_static.lb, fs_static.ub)
    ft0 = np.clip((sigma0[:, :m] + passive0_Ncm2) * pcsa_cm2[None, :] / f_max[None, :], *dgf.NORM_TENDON_FORCE_BOUNDS)
    dft0 = np.gradient(ft0, fs_static.t_s, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        a0 = np.where(fs_static.ub[:, :m] > 0, sigma0[:, :m] / np.where(fs_static.ub[:, :m] > 0,
                                                                         fs_static.ub[:, :m], 1.0), 0.0)
    w0 = np.zeros((nv, big_f))
    w0[:m], w0[i_ft:i_dft], w0[i_dft:i_s] = a0.T, ft0.T, dft0.T
    if act:
        w0[m:2 * m] = a0.T
    with np.errstate(divide="ignore", invalid="ignore"):
        w0[i_s:] = np.where(unit[:, m:] > 0, sigma0[:, m:] / unit[:, m:], 0.0).T
    if start is not None:
        for rows, key in ((slice(0, m), "a"), (slice(m, 2 * m), "e"), (slice(i_ft, i_dft), "ft"),
                          (slice(i_dft, i_s), "dft"), (slice(i_s, nv), "s")):
            if key in start and (key != "e" or act):
                w0[rows] = np.asarray(start[key], dtype=float).T
    w0 = np.clip(w0, lbw, ubw)

    x_opt, stats, note, _, solve_s = solve_nlp(x, f_expr, g_expr, w0, lbw, ubw, settings)
    setup_s = time.perf_counter() - t_setup - solve_s

    w_opt = x_opt.reshape(big_f, nv).T
    local_v, others_v, objective_v, rate_v = (np.asarray(v) for v in outputs(x_opt))
    ft, dft = w_opt[i_ft:i_dft].T, w_opt[i_dft:i_s].T
    faced, passive = faced_frames(fs_raw, mt, pcsa_cm2, ft, dft)
    sigma = np.concatenate([ft * (f_max / pcsa_cm2)[None, :] - passive, (w_opt[i_s:] * unit[:, m:].T).T], axis=1)
    residual = np.einsum("fnm,fm->fn", faced.A, sigma) - faced.b
    violation = max(float(np.abs(residual).max()), float(np.abs(others_v).max()) if others_v.size else 0.0)
    from problems.arm.muscles import activation_from_stress

    activation = activation_from_stress(sigma, faced.ub)
    activation[:, :m] = w_opt[:m].T
    status = str(stats.get("return_status", "")) or note
    timings = {key[len("t_wall_"):]: float(sec) for key, sec in stats.items() if key.startswith("t_wall_")}
    cost = float(weights @ (sigma ** 2 if p == 2 else np.abs(sigma) ** p).sum(axis=1))
    return FramesCollocationResult(
        success=bool(stats.get("success", False)) and not note, status=status,
        iterations=int(stats.get("iter_count", 0)), time_setup_s=setup_s, time_solve_s=solve_s,
        cost=cost, max_violation=violation, sigma_Ncm2=sigma, activation=activation,
        excitation=w_opt[m:2 * m].T.copy() if act else None,
        info={"variables": int(x.numel()), "constraints": int(g_expr.size1()), "timings_s": timings, "note": note,
              "nodes": int(big_f), "objective": float(objective_v.item()), "objective_kind": settings.objective,
              "faced": faced, "passive_Ncm2": passive, "norm_tendon_force": ft, "norm_tendon_force_rate": dft,
              "tendon_force_rate_term": float(w_rate * rate_v.item())})
