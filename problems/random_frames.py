"""Random feasible frame problems of controlled size, built the way our frames are.

``A = M^-1 R diag(PCSA)``: a chain of ``n`` joints with a symmetric positive definite mass
matrix whose inertias fall along the chain (0.1 down to 0.005 kg m^2, coupled to neighbours),
``m >= n`` muscles each crossing one to three neighbouring joints (uni- and multi-articular, as
in the arm) with moment arms of 0.5-5 cm and a random sign per joint, every joint crossed by a
flexor (and by an extensor when m >= 2n); PCSA 1-30 cm^2; deliverable stress 31.39 N/cm^2 times 0.5-1.  The
frames of one problem follow a smooth "motion": the mass matrix and moment arms vary by a few
per cent over time and the target accelerations are produced by stresses of up to 30 % of
the deliverable ones, so every frame is feasible by construction.

:func:`gait_frames` shapes them like a gait model with reserves (gait10dof18musc: 10
coordinates, 18 muscles, 10 actuators): the first joints (a pelvis) are crossed by no muscle, every
joint has an unbounded torque actuator whose column is 1e-4-1e-1 of a median muscle's (optimal torques
spread log-uniformly), so the columns' scales spread over about 1e4, and the muscles' lower bound is
1 % of the upper (lb != 0, as with physiology on).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_STRESS_NCM2 = 31.39


@dataclass(frozen=True)
class RandomFrames:
    A: np.ndarray  # (F, n, m) rad/s^2 per N/cm^2
    b: np.ndarray  # (F, n) rad/s^2
    lb: np.ndarray  # (F, m) N/cm^2
    ub: np.ndarray  # (F, m) N/cm^2
    sigma_feasible_Ncm2: np.ndarray  # (F, m): one feasible answer (not the optimum)


def _structure(n: int, m: int, rng: np.random.Generator):
    if m < n:
        raise ValueError(f"need at least as many muscles as joints (n={n}, m={m})")
    inertia = np.geomspace(0.1, 0.005, n)
    mass = np.diag(inertia)
    for i in range(n - 1):  # coupling to the next joint (a chain)
        c = 0.3 * np.sqrt(inertia[i] * inertia[i + 1]) * rng.uniform(-1, 1)
        mass[i, i + 1] = mass[i + 1, i] = c
    arms = np.zeros((n, m))
    for j in range(m):
        if j < 2 * n:  # the first muscles: a flexor and an extensor of every joint (as many as m allows)
            first, span = j % n, 1
            signs = np.array([1.0 if j < n else -1.0])
        else:
            span = int(rng.integers(1, 4))
            first = int(rng.integers(0, max(1, n - span + 1)))
            span = min(span, n - first)
            signs = rng.choice([-1.0, 1.0], size=span)
        arms[first:first + span, j] = signs * rng.uniform(0.005, 0.05, size=span)
    pcsa = rng.uniform(1.0, 30.0, size=m)
    capacity = MAX_STRESS_NCM2 * rng.uniform(0.5, 1.0, size=m)
    return mass, arms, pcsa, capacity


def random_frames(n: int, m: int, frames: int, seed: int = 0, start: int = 0) -> RandomFrames:
    """``frames`` frames (``start`` offsets the time, for generating a long motion in chunks
    with the same structure: same ``seed``)."""
    rng = np.random.default_rng(seed)
    mass, arms, pcsa, capacity = _structure(n, m, rng)
    w_arm = rng.uniform(0.5, 2.0, size=(n, m))
    phase_arm = rng.uniform(0, 2 * np.pi, size=(n, m))
    w_act = rng.uniform(0.5, 3.0, size=m)
    phase_act = rng.uniform(0, 2 * np.pi, size=m)
    used = rng.random(m) < 0.6
    t = (start + np.arange(frames)) * 0.005
    R = arms[None] * (1.0 + 0.05 * np.sin(w_arm[None] * t[:, None, None] + phase_arm[None]))
    M = mass[None] * (1.0 + 0.03 * np.sin(t)[:, None, None])
    A = np.linalg.solve(M, R * pcsa[None, None, :])
    ub = np.tile(capacity, (frames, 1))
    level = 0.15 * (1.0 + np.sin(w_act[None] * t[:, None] + phase_act[None]))  # 0 .. 0.3
    sigma = ub * level * used[None]
    b = np.einsum("fnm,fm->fn", A, sigma)
    return RandomFrames(A=np.ascontiguousarray(A), b=b, lb=np.zeros_like(ub), ub=ub, sigma_feasible_Ncm2=sigma)


def _body_chain(n: int, muscles: int, frames: int, seed: int, start: int, pelvis: int, rng):
    """What the gait-like shapes share: the inner problem on the joints after the pelvis, the times, a mass
    matrix heavy at the pelvis and light at the joints (F, n, n), the muscles' generalised forces on the whole
    chain (F, n, muscles) and a median muscle column's norm in A."""
    inner = random_frames(n - pelvis, muscles, frames, seed=seed, start=start)
    mass = np.diag(np.geomspace(10.0, 0.005, n) * rng.uniform(0.5, 2.0, size=n))  # pelvis heavy, joints light
    for i in range(n - 1):
        c = 0.2 * np.sqrt(mass[i, i] * mass[i + 1, i + 1]) * rng.uniform(-1, 1)
        mass[i, i + 1] = mass[i + 1, i] = c
    t = (start + np.arange(frames)) * 0.005
    M = mass[None] * (1.0 + 0.03 * np.sin(t)[:, None, None])
    # muscles act on the joints after the pelvis: the inner problem's torques (M_inner A_inner), re-posed
    inner_mass = np.diag(np.geomspace(0.1, 0.005, n - pelvis))
    torque = np.zeros((frames, n, muscles))
    torque[:, pelvis:, :] = np.einsum("ij,fjm->fim", inner_mass, inner.A)
    muscle_norm = float(np.median(np.linalg.norm(np.linalg.solve(M, torque)[0], axis=0)))
    return inner, t, M, torque, muscle_norm


def gait_frames(n: int, m: int, frames: int, seed: int = 0, start: int = 0, pelvis: int = 3) -> RandomFrames:
    """``frames`` frames of ``n`` joints and ``m`` variables: ``m - n`` muscles on joints ``pelvis..n-1``
    and one unbounded actuator per joint (the last ``n`` columns), shaped like gait10dof18musc."""
    muscles = m - n
    pelvis = min(pelvis, n - 1)
    if muscles < n - pelvis:
        raise ValueError(f"need at least {n - pelvis} muscles for {n} joints ({pelvis} without muscles), got m={m}")
    rng = np.random.default_rng(seed)
    inner, t, M, torque, muscle_norm = _body_chain(n, muscles, frames, seed, start, pelvis, rng)
    actuator = np.zeros((frames, n, n))
    optimal = np.exp(rng.uniform(np.log(1e-4), np.log(1e-1), size=n))  # column / a median muscle's
    for i in range(n):
        actuator[:, i, i] = 1.0
    unit = np.linalg.norm(np.linalg.solve(M[0], np.eye(n)), axis=0)
    actuator = actuator * (optimal * muscle_norm / unit)[None, None, :]
    A = np.linalg.solve(M, np.concatenate([torque, actuator], axis=2))
    ub_m = inner.ub
    lb_m = 0.01 * ub_m
    sigma_m = np.maximum(inner.sigma_feasible_Ncm2, lb_m)
    phase = rng.uniform(0, 2 * np.pi, size=n)
    sigma_a = rng.uniform(0.5, 2.0, size=n)[None] * np.sin(2 * t[:, None] + phase[None])
    sigma = np.concatenate([sigma_m, sigma_a], axis=1)
    lb = np.concatenate([lb_m, np.full((frames, n), -np.inf)], axis=1)
    ub = np.concatenate([ub_m, np.full((frames, n), np.inf)], axis=1)
    b = np.einsum("fnm,fm->fn", A, sigma)
    return RandomFrames(A=np.ascontiguousarray(A), b=b, lb=lb, ub=ub, sigma_feasible_Ncm2=sigma)


def actuator_frames(n: int, m: int, frames: int, seed: int = 0, start: int = 0, pelvis: int = 6) -> RandomFrames:
    """Frames shaped like a running model with residuals and reserves (the 3-D running model: 23 coordinates,
    92 muscles, 29 actuators): ``m - n - pelvis`` muscles on joints ``pelvis..n-1``, an unbounded residual on
    each of the first ``pelvis`` joints (a column 1e-2-1 of a median muscle's) and an unbounded reserve on every
    joint (1e-4-1e-2 of it: columns 1e2-1e4 apart), muscles driven near their capacity (40-95 % of it where
    used) so that the optimum needs its reserves, which cross zero over the motion."""
    pelvis = min(pelvis, n - 1)
    muscles = m - n - pelvis
    if muscles < n - pelvis:
        raise ValueError(f"need at least {n - pelvis} muscles for {n} joints and {pelvis} residuals, got m={m}")
    rng = np.random.default_rng(seed)
    inner, t, M, torque, muscle_norm = _body_chain(n, muscles, frames, seed, start, pelvis, rng)
    unit = np.linalg.norm(np.linalg.solve(M[0], np.eye(n)), axis=0)
    residual = np.zeros((frames, n, pelvis))
    for i in range(pelvis):
        residual[:, i, i] = np.exp(rng.uniform(np.log(1e-2), 0.0)) * muscle_norm / unit[i]
    reserve = np.zeros((frames, n, n))
    for i in range(n):
        reserve[:, i, i] = np.exp(rng.uniform(np.log(1e-4), np.log(1e-2))) * muscle_norm / unit[i]
    A = np.linalg.solve(M, np.concatenate([torque, residual, reserve], axis=2))
    ub_m = inner.ub
    lb_m = 0.01 * ub_m
    used = rng.random(muscles) < 0.7
    level = rng.uniform(0.4, 0.95, size=muscles) * (1.0 + 0.05 * np.sin(3 * t[:, None]))
    sigma_m = np.clip(np.where(used[None], level * ub_m, lb_m), lb_m, ub_m)
    k = pelvis + n
    phase = rng.uniform(0, 2 * np.pi, size=k)
    sigma_a = rng.uniform(0.5, 3.0, size=k)[None] * np.sin(8 * t[:, None] + phase[None])  # a stride a 0.8 s
    sigma = np.concatenate([sigma_m, sigma_a], axis=1)
    lb = np.concatenate([lb_m, np.full((frames, k), -np.inf)], axis=1)
    ub = np.concatenate([ub_m, np.full((frames, k), np.inf)], axis=1)
    b = np.einsum("fnm,fm->fn", A, sigma)
    return RandomFrames(A=np.ascontiguousarray(A), b=b, lb=lb, ub=ub, sigma_feasible_Ncm2=sigma)
