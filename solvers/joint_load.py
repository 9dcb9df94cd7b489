"""A criterion with a joint-load term: min sum sigma^2 + w |F_joint / BW|^2, A sigma = b, lb <= sigma <= ub.

``F_joint`` is the reaction force of one joint on its child (the problem's contact joint unless
``joint_load.joint`` names another), affine in the row's forces at the frame's state: the problem's reaction map
(:mod:`problems.joint_loads`, built by OpenSim: F = C' sigma + d, C' the map's force rows times each column's force
per unit of sigma), in body weights.  At p = 2 it is a QP with a dense Hessian 2 (I + w/BW² C'^T C'): solved per frame
through qpsolvers (DAQP, Clarabel) at tight tolerances, certified by the harness like every row, its KKT
residual reported (``kkt_joint_load_max``).  With w = 0 it is ``qp_bounded``.  How much knee load the muscles
can shed, and at what cost in stress, is the ``knee_contact`` study's sweep over w.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from problems.errors import UsageError
from problems.protocol import OPENSIM_FILES
from problems.schema import within
from solvers.base import Status, kkt_residual
from solvers.method import Answer, BaseMethod, Run


@dataclass(frozen=True)
class JointLoadSettings:
    """The ``joint_load`` section: the weight of the joint-load term and its joint."""

    weight: float = field(default=0.0, metadata=within(0.0, 1e12, why="w |F/BW|^2 beside sum sigma^2"))
    #: the joint whose reaction force on its child is penalised ("": the problem's contact joint)
    joint: str = ""

    def __post_init__(self) -> None:
        w = self.weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w) or w < 0:
            raise UsageError(f"joint_load.weight must be a finite number >= 0, got {w!r}")


class JointLoadQP(BaseMethod):
    name = "qp_joint_load"
    description = "exact min sum s^2 + w |F_joint/BW|^2, A s = b, lb <= s <= ub (w = joint_load.weight)"
    backends = {"daqp": "DAQP through qpsolvers (dense, tight tolerances)",
                "clarabel": "Clarabel through qpsolvers (interior point, tight tolerances)"}
    modes = ("open_loop",)
    frame_modes = ("open_loop",)
    settings_sections = ("joint_load",)
    sections = {"joint_load": JointLoadSettings}
    extra_columns = {"joint_load_joint": "the joint whose reaction force the qp_joint_load criterion penalises",
                     "joint_load_weight": "its weight w in sum sigma^2 + w |F/BW|^2",
                     "kkt_joint_load_max": "largest stationarity residual of that QP at the row's answer over the "
                                           "frames (relative to max(1, |grad|); 0 at its optimum)"}

    def requires(self, mode: str, backend: str) -> frozenset[str]:
        # the joint to penalise and its reaction map come from the user's OpenSim files
        return frozenset({OPENSIM_FILES})

    def unavailable(self, backend: str) -> str | None:
        from problems.opensim import tool as opensim_tool

        return None if opensim_tool.available() else "needs OpenSim to build the reaction map (pip install opensim)"

    def run(self, problem, backend: str, mode: str, settings, workdir) -> Run:
        import qpsolvers

        from problems.arm.model_data import load_model_data
        from problems.opensim.contact import GRAVITY_M_S2
        from problems.registry import joint_loads_of
        from solvers.kernels.qp import QPSOLVERS_OPTIONS

        t0 = time.perf_counter()
        frames = problem.frames()
        loads = joint_loads_of(problem.name, settings.section("problem"), settings.problem_files)
        joint = settings.joint_load.joint or (loads.contact.joint if loads is not None and loads.contact else "")
        if loads is None or not joint:
            raise UsageError(f"{self.name}: give joint_load.joint (problem {problem.name} names no contact joint)")
        rmap = loads.at(frames, frames.dofs)
        if joint not in rmap.joints:
            raise UsageError(f"{self.name}: joint '{joint}' is not among the problem's joints "
                             f"({', '.join(rmap.joints)})")
        m = frames.n_muscles
        names = list(frames.muscles) + list(frames.actuators)
        missing = [n for n in names if n not in rmap.actuators]
        if missing:
            raise UsageError(f"{self.name}: the frames' actuators {', '.join(missing[:4])} are not the model's")
        order = [rmap.actuators.index(n) for n in names]
        scale = np.concatenate([rmap.force_per_unit_control[order[:m]] / load_model_data().max_stress_Ncm2,
                                np.asarray(frames.actuator_force_per_unit if frames.actuators else [], dtype=float)])
        i = rmap.joints.index(joint)
        C = rmap.C[:, i, :3][:, :, order] * scale  # (F, 3, m + k): N per unit of sigma
        d = rmap.d[:, i, :3]
        bw = float(loads.body_mass_kg or rmap.mass_kg) * GRAVITY_M_S2
        w = float(settings.joint_load.weight) / bw ** 2
        setup_s = time.perf_counter() - t0
        F, n_var = frames.n_frames, C.shape[2]
        sigma = np.full((F, n_var), np.nan)
        status, iters, per = [], np.zeros(F), np.zeros(F)
        grads = np.full((F, n_var), np.nan)
        t1 = time.perf_counter()
        for f in range(F):
            start = time.perf_counter()
            P = 2.0 * (np.eye(n_var) + w * C[f].T @ C[f])
            q = 2.0 * w * C[f].T @ d[f]
            lb, ub = frames.lb[f], frames.ub[f]
            qp = qpsolvers.Problem(P, q, None, None, frames.A[f], frames.b[f], lb if np.isfinite(lb).any() else None,
                                   ub if np.isfinite(ub).any() else None)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qpsolvers.solve_problem(qp, solver=backend, **QPSOLVERS_OPTIONS[backend])
            per[f] = time.perf_counter() - start
            if sol.found and sol.x is not None and np.isfinite(sol.x).all():
                sigma[f] = sol.x
                grads[f] = P @ sol.x + q
                status.append(Status.SOLVED)
            else:
                status.append(Status.FAILED)
        solve_s = time.perf_counter() - t1
        ok = np.isfinite(sigma).all(axis=1)
        kkt = np.full(F, np.nan)
        if ok.any():
            kkt[ok] = kkt_residual(frames.A[ok], sigma[ok], frames.lb[ok], frames.ub[ok], grads[ok])
        from problems.arm.muscles import activation_from_stress

        answer = Answer(sigma_Ncm2=sigma, activation=activation_from_stress(sigma, frames.ub), method_status=status,
                        iterations=iters, time_frame_s=per, time_setup_s=setup_s, time_solve_s=solve_s,
                        extras={"joint_load_joint": joint, "joint_load_weight": float(settings.joint_load.weight),
                                "kkt_joint_load_max": float(np.nanmax(kkt)) if ok.any() else np.nan})
        return Run(faced=frames.problems(), answer=answer)


METHODS = [JointLoadQP()]
