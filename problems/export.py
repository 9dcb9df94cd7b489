"""Export a problem's frame problems as ``.npz`` (see README for the keys and units)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from problems.protocol import Problem


def export_frames(problem: Problem, path: Path) -> None:
    """Write ``t, q, qd, qdd, M, R, L, A, b, ub, pcsa, muscles, dofs`` (and more: the muscles' f_L, f_V and
    cos(alpha) at each frame) to exactly ``path``.  A and lb/ub include the problem's declared actuators (named
    in ``actuators``, their columns after the muscles', ``actuator_force_per_unit`` into ``actuator_units``).
    Read back as a problem by a problem file with ``model = "<path>"`` (:mod:`problems.frame_file`)."""
    fs = problem.frames()
    # the built-in arm's frames leave their names empty (its own): written out here, so the file stands alone
    data = problem.model.data if problem.model is not None else None
    muscles = fs.muscles or (data.muscle_names if data is not None else ())
    dofs = fs.dofs or (data.coordinates if data is not None else ())
    extra = {}
    if fs.actuators:
        extra = {"actuators": np.array(fs.actuators), "actuator_force_per_unit": fs.actuator_force_per_unit,
                 "actuator_units": np.array(fs.actuator_units or ("Nm",) * len(fs.actuators))}
    with open(path, "wb") as fh:  # a file object: numpy adds no ".npz" to the name
        np.savez_compressed(
            fh, t=fs.t_s, q=fs.q_rad, qd=fs.qd_rad_s, qdd=fs.qdd_rad_s2, M=fs.M_kgm2, R=fs.R_m,
            L=fs.L_m, Ldot=fs.Ldot_m_s, A=fs.A, b=fs.b, lb=fs.lb, ub=fs.ub, qdd_ge=fs.qdd_ge_rad_s2,
            bias=fs.bias_Nm, f_hand=fs.f_hand_N, pcsa=fs.pcsa_cm2, f_L=fs.f_L, f_V=fs.f_V, cos_alpha=fs.cos_alpha,
            muscles=np.array(muscles), dofs=np.array(dofs), **extra,
        )
