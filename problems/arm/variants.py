"""Problem parameters a sweep varies: the load in the hand, the speed of the motion, noise on
the measured angles, the model's strength.  Each is a setting under ``problem.`` (so it is
part of the case id, like any other); the defaults leave a problem as it is.

* ``load_kg``: the mass held in the hand (its weight at the hand point).  A constant load
  becomes this mass; a load that steps (``salute_load_step``) steps to this mass.
* ``duration_s``: the motion played faster or slower over this duration (same poses, same
  number of frames: velocities scale by 1/k, accelerations by 1/k^2, k = duration / original).
* ``noise_deg`` (with ``noise_seed``): Gaussian noise of this standard deviation on every
  angle, then a zero-lag 4th-order Butterworth low-pass at ``lowpass_hz`` and velocities and
  accelerations from a quintic spline of the filtered angles, as OpenSim's tools treat
  measured kinematics (unfiltered, the differentiated noise makes every frame infeasible).
* ``strength_scale``: every PCSA times this factor (A's columns scale by it; the deliverable
  stress is a property of muscle tissue and stays).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from problems.arm.motions import GRAVITY_M_S2, Motion
from problems.errors import UsageError
from problems.schema import within


@dataclass(frozen=True)
class ProblemSettings:
    """The harness's ``problem`` section (each a setting ``problem.<name>``)."""

    load_kg: float | None = field(default=None, metadata=within(0.0, 1000.0))
    duration_s: float | None = field(default=None, metadata=within(0.0, 3600.0, low_open=True))
    noise_deg: float = field(default=0.0, metadata=within(0.0, 90.0))
    noise_seed: int = field(default=0, metadata=within(0, 2**32 - 1, why="numpy's seeds"))
    lowpass_hz: float = field(default=6.0, metadata=within(0.0, 1e4, low_open=True))
    strength_scale: float = field(default=1.0, metadata=within(0.0, 1e3, low_open=True))

    def __post_init__(self) -> None:
        check(asdict(self))


#: The defaults as a dict (what leaves a problem as it is).
DEFAULTS = {f.name: f.default for f in fields(ProblemSettings)}


def check(params: dict) -> None:
    unknown = set(params) - set(DEFAULTS)
    if unknown:
        raise UsageError(f"unknown problem setting(s) {', '.join(sorted(unknown))} (valid: {', '.join(DEFAULTS)})")

    def number(key, lo=None, strict=False):
        v = params.get(key)
        if v is None:
            return
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise UsageError(f"problem.{key} must be a finite number, got {v!r}")
        if lo is not None and (v <= lo if strict else v < lo):
            raise UsageError(f"problem.{key} must be {'>' if strict else '>='} {lo}, got {v}")

    number("load_kg", 0.0)
    number("duration_s", 0.0, strict=True)
    number("noise_deg", 0.0)
    number("lowpass_hz", 0.0, strict=True)
    number("strength_scale", 0.0, strict=True)
    if not isinstance(params.get("noise_seed", 0), int) or isinstance(params.get("noise_seed", 0), bool):
        raise UsageError(f"problem.noise_seed must be an integer, got {params.get('noise_seed')!r}")


def vary_motion(motion: Motion, params: dict) -> Motion:
    """The motion with the load, speed and noise parameters applied."""
    check(params)
    out = motion
    load = params.get("load_kg")
    if load is not None:
        peak = float(np.max(out.load_kg))
        new = out.load_kg / peak * load if peak > 0 else np.full_like(out.load_kg, load)
        f_hand = np.zeros_like(out.f_hand_N)
        f_hand[:, 1] = -GRAVITY_M_S2 * new
        out = replace(out, load_kg=new, f_hand_N=f_hand, description=f"{out.description}; load {load:g} kg")
    duration = params.get("duration_s")
    if duration is not None:
        k = duration / float(out.t_s[-1] - out.t_s[0])
        out = replace(out, t_s=out.t_s[0] + (out.t_s - out.t_s[0]) * k, qd_rad_s=out.qd_rad_s / k,
                      qdd_rad_s2=out.qdd_rad_s2 / k**2, description=f"{out.description}; over {duration:g} s")
    noise = params.get("noise_deg", 0.0) or 0.0
    if noise > 0:
        out = _noisy(out, noise, int(params.get("noise_seed", 0)), float(params.get("lowpass_hz", 6.0)))
    return out


def _noisy(motion: Motion, noise_deg: float, seed: int, lowpass_hz: float) -> Motion:
    from scipy.interpolate import make_interp_spline
    from scipy.signal import butter, filtfilt

    rng = np.random.default_rng(seed)
    t = motion.t_s
    dt = float(np.median(np.diff(t)))
    nyquist = 0.5 / dt
    if not lowpass_hz < nyquist:
        raise UsageError(f"problem.lowpass_hz = {lowpass_hz} must be below the Nyquist frequency {nyquist:g} Hz")
    q = motion.q_rad + np.radians(noise_deg) * rng.standard_normal(motion.q_rad.shape)
    b, a = butter(4, lowpass_hz / nyquist)
    q = filtfilt(b, a, q, axis=0)
    spline = make_interp_spline(t, q, k=5, axis=0)
    return replace(motion, q_rad=q, qd_rad_s=spline.derivative(1)(t), qdd_rad_s2=spline.derivative(2)(t),
                   description=f"{motion.description}; noise {noise_deg:g} deg (seed {seed}), {lowpass_hz:g} Hz")


def vary_frames(frames, params: dict):
    """The frames with the strength parameter applied (A's muscle columns times the scale)."""
    scale = params.get("strength_scale", 1.0)
    if scale == 1.0:
        return frames
    A = frames.A.copy()
    A[:, :, : frames.n_muscles] *= scale
    return replace(frames, A=A, pcsa_cm2=frames.pcsa_cm2 * scale)
