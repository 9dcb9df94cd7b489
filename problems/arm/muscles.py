"""Hill-type muscle curves (rigid tendon): the stress each muscle can deliver.

Written once as CasADi expressions (used symbolically by collocation, numerically through
:func:`problems.arm.equations.evaluate_batched`).

* Fibre length from the musculotendon length with a rigid tendon and constant-thickness
  pennation: ``l_f = sqrt((L - l_ts)^2 + (l_o sin a_o)^2)``, ``cos a = (L - l_ts) / l_f``.
* Active force-length: Gaussian ``exp(-(l_f/l_o - 1)^2 / 0.45)`` (Thelen 2003).
* Force-velocity: De Groote et al. (2016) smooth curve of the normalised fibre velocity
  ``v = (dL/dt cos a) / (10 l_o/s)``, 1 at rest, ~0 at maximal shortening, ~1.8 eccentric.
* Deliverable stress ``ub = 31.39 N/cm^2 * f_L * f_V * cos a`` (N/cm^2), floored at 0.
* Activation from stress (the note's SISO step): ``a = sigma / (31.39 f_L f_V cos a)``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from problems.arm.model_data import ModelData

FL_WIDTH = 0.45
MAX_CONTRACTION_VELOCITY_LO_S = 10.0
FV_D = (-0.318323436899127, -8.149156043475250, -0.374121508647863, 0.885644059915004)
_MIN_FIBRE_PROJECTION = 1e-3  # m, keeps cos(alpha) positive for very short paths


def capacity_function(data: ModelData) -> ca.Function:
    """``(L_m (m,), Ldot_m_s (m,)) -> (ub_Ncm2, f_L, f_V, cos_alpha)``, each (m,)."""
    m = data.n_muscles
    lengths = ca.SX.sym("L_m", m)
    ldot = ca.SX.sym("Ldot_m_s", m)
    l_opt = ca.DM([mu.optimal_fiber_length_m for mu in data.muscles])
    l_ts = ca.DM([mu.tendon_slack_length_m for mu in data.muscles])
    height = l_opt * ca.sin(ca.DM([mu.pennation_rad for mu in data.muscles]))
    projection = ca.fmax(lengths - l_ts, _MIN_FIBRE_PROJECTION)
    fibre = ca.sqrt(projection**2 + height**2)
    cos_alpha = projection / fibre
    f_l = ca.exp(-((fibre / l_opt - 1) ** 2) / FL_WIDTH)
    v_norm = ldot * cos_alpha / (MAX_CONTRACTION_VELOCITY_LO_S * l_opt)
    d1, d2, d3, d4 = FV_D
    f_v = ca.fmax(d1 * ca.asinh(d2 * v_norm + d3) + d4, 0.0)
    ub = data.max_stress_Ncm2 * f_l * f_v * cos_alpha
    return ca.Function("muscle_capacity", [lengths, ldot], [ub, f_l, f_v, cos_alpha],
                       ["L_m", "Ldot_m_s"], ["ub_Ncm2", "f_L", "f_V", "cos_alpha"])


def activation_from_stress(stress_Ncm2: np.ndarray, ub_Ncm2: np.ndarray) -> np.ndarray:
    """Activation (F, m) needed for a stress (F, m) given the deliverable stress (F, m).

    ``a = sigma / ub`` where ``ub = 31.39 f_L f_V cos a``; values above 1 mean the muscle
    cannot deliver that stress (flag them, do not clip); ``inf`` where ``ub == 0 < sigma``.
    """
    stress = np.asarray(stress_Ncm2, dtype=float)
    ub = np.asarray(ub_Ncm2, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        act = np.where(ub > 0, stress / np.where(ub > 0, ub, 1.0),
                       np.where(stress > 0, np.inf, 0.0))
    return act
