"""Per-frame problems of the static methods: ``A sigma = b``, ``lb <= sigma <= ub``.

``A = M^-1 R diag(pcsa)`` (eqs. 6-8; rad/s^2 per N/cm^2) and ``b = qdd - qdd_ge`` with
``qdd_ge = M^-1 (V + G + E)`` (eqs. 5, 9).  Everything is batched over frames.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from problems.arm.equations import ArmModel, evaluate_batched
from problems.arm.motions import Motion
from problems.errors import UsageError


class FrameError(UsageError):
    """Bad input to a frame problem; the message names the array and the frame."""


def check_problem_arrays(A, b, lb, ub, where: str = "frames", finite: bool = True) -> None:
    """Validate stacked frame arrays (F, n, m), (F, n), (F, m), (F, m); raise FrameError.
    ``finite=False`` leaves non-finite A and b to the solver (a per-frame status)."""
    if A.ndim != 3:
        raise FrameError(f"{where}: A must be (frames, n, m), got shape {A.shape}")
    frames, n, m = A.shape
    for name, arr, shape in (("b", b, (frames, n)), ("lb", lb, (frames, m)), ("ub", ub, (frames, m))):
        if arr.shape != shape:
            raise FrameError(f"{where}: {name} has shape {arr.shape}, expected {shape} "
                             f"to match A {A.shape}")
    # Each check is one pass over the array; the offending entry is located only on failure.
    for name, arr in (("A", A), ("b", b)) if finite else ():
        if not np.isfinite(arr).all():
            bad = np.argwhere(~np.isfinite(arr))
            raise FrameError(f"{where}: {name} is not finite at frame {int(bad[0][0])} "
                             f"(index {tuple(int(v) for v in bad[0][1:])})")
    if not (lb < np.inf).all():  # -inf is an unbounded actuator (OpenSim's reserves); NaN or +inf is wrong
        bad = np.argwhere(~(lb < np.inf))
        raise FrameError(f"{where}: lb is NaN or +inf at frame {int(bad[0][0])} "
                         f"(index {tuple(int(v) for v in bad[0][1:])})")
    if not (ub >= lb).all():  # also false where ub is NaN
        if np.isnan(ub).any():
            f = int(np.argwhere(np.isnan(ub))[0][0])
            raise FrameError(f"{where}: ub is NaN at frame {f}")
        f, j = (int(v) for v in np.argwhere(ub < lb)[0])
        raise FrameError(f"{where}: ub < lb at frame {f}, muscle {j} ({ub[f, j]} < {lb[f, j]})")


@dataclass(frozen=True, kw_only=True)
class Frames:
    """Stacked frame problems and the states they were built at (F frames, n DOF, m muscles,
    k declared actuators): what a method faces and is certified against."""

    t_s: np.ndarray  # (F,)
    q_rad: np.ndarray  # (F, n)
    qd_rad_s: np.ndarray  # (F, n)
    qdd_rad_s2: np.ndarray  # (F, n) desired accelerations
    f_hand_N: np.ndarray  # (F, 3)
    A: np.ndarray  # (F, n, m + k) rad/s^2 per N/cm^2
    b: np.ndarray  # (F, n) rad/s^2
    lb: np.ndarray  # (F, m + k) N/cm^2
    ub: np.ndarray  # (F, m + k) N/cm^2
    #: Names of the model's coordinates (n) and muscles (m); empty: the built-in arm's.
    muscles: tuple[str, ...] = ()
    dofs: tuple[str, ...] = ()
    #: Declared actuators (:mod:`problems.actuators`): their columns follow the muscles'
    #: in A, lb and ub; ``actuator_force_per_unit`` (k,) turns their variable into their force
    #: in ``actuator_units`` ("Nm" for torques, "N" for forces).
    actuators: tuple[str, ...] = ()
    actuator_force_per_unit: np.ndarray | None = None
    actuator_units: tuple[str, ...] = ()

    #: The per-frame arrays, first axis F, in order.
    ARRAYS = ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "f_hand_N", "A", "b", "lb", "ub")

    @property
    def n_frames(self) -> int:
        return self.t_s.shape[0]

    @property
    def n_muscles(self) -> int:
        return int(self.A.shape[2]) - len(self.actuators)

    def problems(self) -> "Frames":
        """The frame problems alone (the model terms of a :class:`FrameSet` left behind)."""
        return Frames(**{f.name: getattr(self, f.name) for f in fields(Frames)})

    def take(self, idx) -> "Frames":
        """The frame problems at the frame indices ``idx``."""
        kw = {f.name: getattr(self, f.name) for f in fields(Frames)}
        kw.update({k: kw[k][idx] for k in self.ARRAYS})
        return Frames(**kw)


@dataclass(frozen=True, kw_only=True)
class FrameSet(Frames):
    """Frame problems with the model terms behind them (F frames, n DOF, m muscles)."""

    M_kgm2: np.ndarray  # (F, n, n)
    bias_Nm: np.ndarray  # (F, n)  V + G + E
    R_m: np.ndarray  # (F, n, m)
    L_m: np.ndarray  # (F, m)
    Ldot_m_s: np.ndarray  # (F, m)
    qdd_ge_rad_s2: np.ndarray  # (F, n)
    f_L: np.ndarray  # (F, m)
    f_V: np.ndarray  # (F, m)
    cos_alpha: np.ndarray  # (F, m)
    pcsa_cm2: np.ndarray  # (m,)


def build_frames(model: ArmModel, t_s, q_rad, qd_rad_s, qdd_rad_s2, f_hand_N) -> FrameSet:
    """Frame problems at the given states (each (F, n); ``f_hand_N`` (F, 3))."""
    data = model.data
    q, qd, qdd = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (q_rad, qd_rad_s, qdd_rad_s2))
    f_hand = np.atleast_2d(np.asarray(f_hand_N, dtype=float))
    for name, arr, width in (("q", q, data.n_dof), ("qd", qd, data.n_dof),
                             ("qdd", qdd, data.n_dof), ("f_hand", f_hand, 3)):
        if arr.shape != (q.shape[0], width):
            raise FrameError(f"build_frames: {name} has shape {arr.shape}, expected "
                             f"({q.shape[0]}, {width})")
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            raise FrameError(f"build_frames: {name} is not finite at frame {int(bad[0][0])}, "
                             f"column {int(bad[0][1])}")
    mass, bias, moment_arms, lengths, ldot = evaluate_batched(model.frame_terms, q, qd, f_hand)
    ub, f_l, f_v, cos_alpha = evaluate_batched(model.capacity, lengths, ldot)
    return assemble(t_s, q, qd, qdd, f_hand, mass, bias, moment_arms, lengths, ldot, data.pcsa_cm2,
                    np.zeros_like(ub), ub, (f_l, f_v, cos_alpha), data.muscle_names, data.coordinates)


#: A mass matrix whose smallest eigenvalue is below this share of its largest is singular here.
SINGULAR_RCOND = 1e-12


def check_mass(t_s, mass: np.ndarray, dofs) -> None:
    """Refuse, in one line, frames whose mass matrix is singular (A = M^-1 R is not defined there),
    naming the first one's time and the coordinates that move without inertia."""
    from problems.errors import UsageError

    finite = np.isfinite(mass).all(axis=(1, 2))
    if not finite.all():
        f = int(np.argmin(finite))
        raise UsageError(f"the mass matrix is not finite at t = {float(np.ravel(t_s)[f]):g} s (frame {f}; "
                         f"{int((~finite).sum())} of {len(finite)} frames): the states it was built at are not")
    w = np.linalg.eigvalsh(mass)
    ratio = w[:, 0] / np.maximum(np.abs(w[:, -1]), np.finfo(float).tiny)
    bad = np.flatnonzero(~(ratio > SINGULAR_RCOND))
    if not bad.size:
        return
    f = int(bad[0])
    vec = np.linalg.eigh(mass[f])[1][:, 0]
    names = [str(d) for d, v in zip(dofs, vec) if abs(v) > 0.3] or [str(dofs[int(np.argmax(np.abs(vec)))])]
    raise UsageError(f"the mass matrix is singular at t = {float(np.ravel(t_s)[f]):g} s (frame {f}; {bad.size} of "
                     f"{len(w)} frames; smallest/largest eigenvalue {ratio[f]:.2g}): {', '.join(names)} move without "
                     "inertia there (e.g. a joint's Euler angles at gimbal lock, or massless bodies), so the frame "
                     "problem A = M^-1 R is not defined; move the motion away from it or lock those coordinates")


def assemble(t_s, q, qd, qdd, f_hand, mass, bias, moment_arms, lengths, ldot, pcsa, lb, ub, capacity,
             muscles, dofs) -> FrameSet:
    """The frame problems from the model terms at each frame (eqs. 5-9), whoever computed the
    terms (our CasADi model, or OpenSim: :mod:`problems.opensim.problem`).  ``capacity`` is
    (f_L, f_V, cos_alpha), each (F, m)."""
    check_mass(t_s, mass, dofs)
    # One batched LU of M per frame for both right-hand sides.
    rhs = np.concatenate([moment_arms * pcsa, bias[:, :, None]], axis=2)
    solved = np.linalg.solve(mass, rhs)
    # C-contiguous, as every kernel reads them (a strided view would be copied on every solve, into fresh
    # memory on a case's first call)
    a_mat, qdd_ge = np.ascontiguousarray(solved[:, :, :-1]), np.ascontiguousarray(solved[:, :, -1])
    f_l, f_v, cos_alpha = capacity
    return FrameSet(
        t_s=np.asarray(t_s, dtype=float).reshape(-1), q_rad=q, qd_rad_s=qd, qdd_rad_s2=qdd,
        f_hand_N=f_hand, M_kgm2=mass, bias_Nm=bias, R_m=moment_arms, L_m=lengths,
        Ldot_m_s=ldot, A=a_mat, qdd_ge_rad_s2=qdd_ge, b=qdd - qdd_ge,
        lb=lb, ub=ub, f_L=f_l, f_V=f_v, cos_alpha=cos_alpha, pcsa_cm2=pcsa,
        muscles=tuple(muscles), dofs=tuple(dofs),
    )


def motion_frames(model: ArmModel, motion: Motion) -> FrameSet:
    """Frame problems on a motion's desired states (open loop)."""
    motion.validate(model.data)
    return build_frames(model, motion.t_s, motion.q_rad, motion.qd_rad_s, motion.qdd_rad_s2,
                        motion.f_hand_N)
