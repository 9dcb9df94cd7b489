"""Forward-dynamic tracking: any per-frame solver drives the arm through a desired motion.

At each interval ``[t_k, t_k + h]`` (h = the motion's 5 ms): build the frame problem at the
**simulated** state, solve it, hold the stresses over the interval and integrate eq. (2)
with classical RK4 (``substeps`` steps per interval), then go on.

Desired accelerations (on-line correction on, the CMC-style law):
``qdd* = qdd_d + K_v (qd_d - qd) + K_p (q_d - q)`` with ``K_p = omega^2``,
``K_v = 2 omega`` (critically damped; default omega = 20 rad/s, so K_p = 400 1/s^2 and
K_v = 40 1/s).  Without correction ``qdd* = qdd_d``.

How ``A`` and ``qdd_ge`` are obtained:

* ``instantaneous``: eqs. (4)-(5) at the current state.
* ``interval`` (the note's implementation): integrate over the interval from the current
  state with zero stress and with a unit stress (1 N/cm^2) in each muscle in turn (m + 1
  trajectories, batched), then ``A_j = (v_j(h) - v_0(h)) / h`` and
  ``qdd_ge = (v_0(h) - qd) / h``.  The target is the interval's mean desired acceleration,
  ``(qd_d(t_k + h) - qd_d(t_k)) / h`` plus the same correction terms.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from problems.arm.equations import ArmModel, evaluate_batched
from problems.arm.motions import Motion
from problems.arm.muscles import activation_from_stress
from problems.frames import build_frames
from problems.schema import within
from solvers.base import Status

MODES = ("instantaneous", "interval")


@dataclass(frozen=True)
class TrackingSettings:
    correction: bool = True
    omega_rad_s: float = field(default=20.0, metadata=within(  # K_p = omega^2, K_v = 2 omega
        0.0, 1e4, why="K_p = omega^2 beyond 1e8 s^-2 makes the corrected accelerations meaningless"))
    accelerations: str = "instantaneous"
    substeps: int = field(default=1, metadata=within(1, 1000))

    def __post_init__(self) -> None:
        if self.accelerations not in MODES:
            raise ValueError(f"unknown acceleration mode '{self.accelerations}' "
                             f"(valid: {', '.join(MODES)})")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if not self.omega_rad_s >= 0:
            raise ValueError(f"omega_rad_s must be >= 0, got {self.omega_rad_s}")

    @property
    def kp_1_s2(self) -> float:
        return self.omega_rad_s**2 if self.correction else 0.0

    @property
    def kv_1_s(self) -> float:
        return 2.0 * self.omega_rad_s if self.correction else 0.0


@dataclass
class TrackingResult:
    """Per frame k (F frames): the simulated state at t_k and the stresses held after it."""

    t_s: np.ndarray
    q_rad: np.ndarray  # (F, n) simulated
    qd_rad_s: np.ndarray  # (F, n)
    sigma_Ncm2: np.ndarray  # (F, m)
    activation: np.ndarray  # (F, m)
    A: np.ndarray  # (F, n, m) the problems the solver faced
    b: np.ndarray  # (F, n)
    lb: np.ndarray  # (F, m)
    ub: np.ndarray  # (F, m)
    qdd_target_rad_s2: np.ndarray  # (F, n) the accelerations asked for (desired + correction)
    status: list[Status]
    iterations: np.ndarray  # (F,)
    time_frame_s: np.ndarray  # (F,) solver time per frame
    messages: list[str]
    info: list[dict]
    frames_done: int
    time_total_s: float
    settings: TrackingSettings = field(default_factory=TrackingSettings)

    def error_deg(self, motion: Motion) -> np.ndarray:
        """Simulated minus desired angle (F, n), degrees (NaN after a stop)."""
        return np.degrees(self.q_rad - motion.q_rad)


def _rk4(model: ArmModel, x: np.ndarray, sigma: np.ndarray, f_hand: np.ndarray, h: float,
         substeps: int) -> np.ndarray:
    """Integrate stacked states x (B, 2n) with stresses (B, m) held, over h seconds."""
    fn = model.state_derivative
    dt = h / substeps
    for _ in range(substeps):
        k1 = evaluate_batched(fn, x, sigma, f_hand)[0]
        k2 = evaluate_batched(fn, x + 0.5 * dt * k1, sigma, f_hand)[0]
        k3 = evaluate_batched(fn, x + 0.5 * dt * k2, sigma, f_hand)[0]
        k4 = evaluate_batched(fn, x + dt * k3, sigma, f_hand)[0]
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def simulate(model: ArmModel, x0: np.ndarray, sigma: np.ndarray, f_hand: np.ndarray,
             t_s: np.ndarray, substeps: int = 1) -> np.ndarray:
    """Replay stresses (F, m) held over each interval from state x0 (2n,); states (F, 2n)."""
    states = np.empty((t_s.size, x0.size))
    states[0] = x0
    for k in range(t_s.size - 1):
        states[k + 1] = _rk4(model, states[k][None], sigma[k][None], f_hand[k][None],
                             t_s[k + 1] - t_s[k], substeps)[0]
    return states


def _interval_terms(model: ArmModel, x: np.ndarray, f_hand: np.ndarray, h: float, substeps: int,
                    a_now: np.ndarray | None = None, qdd_ge_now: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The note's interval accelerations: A (n, m) and qdd_ge (n,) from m + 1 integrations.

    All m + 1 trajectories start at the same state, where the dynamics are affine in the
    stresses: the first RK4 stage of trajectory j is the zero-stress one plus column j of the
    instantaneous A.  Given ``a_now`` and ``qdd_ge_now`` (the frame's instantaneous terms) that
    stage is formed exactly without evaluating the model 31 times.
    """
    n, m = model.data.n_dof, model.data.n_muscles
    stresses = np.vstack([np.zeros(m), np.eye(m)])  # row 0: zero stress; row j: unit in j-1
    states = np.tile(x, (m + 1, 1))
    forces = np.tile(f_hand, (m + 1, 1))
    if a_now is None or substeps != 1:
        ends = _rk4(model, states, stresses, forces, h, substeps)
    else:
        fn = model.state_derivative
        k1 = np.tile(np.concatenate([x[n:], qdd_ge_now]), (m + 1, 1))
        k1[1:, n:] += a_now.T
        k2 = evaluate_batched(fn, states + 0.5 * h * k1, stresses, forces)[0]
        k3 = evaluate_batched(fn, states + 0.5 * h * k2, stresses, forces)[0]
        k4 = evaluate_batched(fn, states + h * k3, stresses, forces)[0]
        ends = states + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    v0 = ends[0, n:]
    return ((ends[1:, n:] - v0) / h).T, (v0 - x[n:]) / h


def track(model: ArmModel, motion: Motion, solver, settings: TrackingSettings | None = None,
          progress=None) -> TrackingResult:
    """Run the tracking loop; stops cleanly (keeping what it has) at a frame it cannot solve."""
    settings = settings or TrackingSettings()
    motion.validate(model.data)
    n, m = model.data.n_dof, model.data.n_muscles
    frames = motion.n_frames
    t = motion.t_s
    q = np.full((frames, n), np.nan)
    qd = np.full((frames, n), np.nan)
    sigma = np.full((frames, m), np.nan)
    act = np.full((frames, m), np.nan)
    a_faced = np.full((frames, n, m), np.nan)
    b_faced = np.full((frames, n), np.nan)
    ub_faced = np.full((frames, m), np.nan)
    lb_faced = np.full((frames, m), np.nan)
    target_faced = np.full((frames, n), np.nan)
    status: list[Status] = [Status.FAILED] * frames
    iterations = np.zeros(frames, dtype=int)
    times = np.full(frames, np.nan)
    messages = ["not reached"] * frames
    info: list[dict] = [{} for _ in range(frames)]
    x = np.concatenate([motion.q_rad[0], motion.qd_rad_s[0]])
    solver.setup(n, m)
    start = time.perf_counter()
    done = 0
    for k in range(frames):
        q[k], qd[k] = x[:n], x[n:]
        h = t[min(k + 1, frames - 1)] - t[k] if k + 1 < frames else t[k] - t[k - 1]
        correction = (settings.kv_1_s * (motion.qd_rad_s[k] - x[n:])
                      + settings.kp_1_s2 * (motion.q_rad[k] - x[:n]))
        fs = build_frames(model, t[k:k + 1], x[None, :n], x[None, n:], motion.qdd_rad_s2[k:k + 1],
                          motion.f_hand_N[k:k + 1])
        if settings.accelerations == "interval" and k + 1 < frames:
            a_mat, qdd_ge = _interval_terms(model, x, motion.f_hand_N[k], h, settings.substeps,
                                            fs.A[0], fs.qdd_ge_rad_s2[0])
            target = (motion.qd_rad_s[k + 1] - motion.qd_rad_s[k]) / h + correction
        else:
            a_mat, qdd_ge = fs.A[0], fs.qdd_ge_rad_s2[0]
            target = motion.qdd_rad_s2[k] + correction
        b = target - qdd_ge
        a_faced[k], b_faced[k], ub_faced[k], lb_faced[k] = a_mat, b, fs.ub[0], fs.lb[0]
        target_faced[k] = target
        if not (np.isfinite(a_mat).all() and np.isfinite(b).all()):
            status[k], messages[k] = Status.INVALID_INPUT, f"frame {k}: non-finite state"
            break
        sol = solver.solve_frame(a_mat, b, fs.lb[0], fs.ub[0])
        status[k], iterations[k], times[k] = sol.status, sol.iterations, sol.solve_time_s
        messages[k], info[k] = sol.message, sol.info
        if not np.isfinite(sol.sigma_Ncm2).all():
            messages[k] = f"frame {k} (t = {t[k]:.3f} s): {sol.status.value}; tracking stopped"
            done = k
            break
        sigma[k] = sol.sigma_Ncm2
        act[k] = activation_from_stress(sol.sigma_Ncm2[None], fs.ub)[0]
        done = k + 1
        if progress is not None:
            progress(k)
        if k + 1 < frames:
            x = _rk4(model, x[None], sigma[k][None], motion.f_hand_N[k][None], h,
                     settings.substeps)[0]
    return TrackingResult(t, q, qd, sigma, act, a_faced, b_faced, lb_faced, ub_faced, target_faced, status,
                          iterations, times, messages, info, done, time.perf_counter() - start, settings)
