"""Desired motions: the note's 3 s saluting motion and its loaded variants.

The salute goes from the arm at rest at the side to a salute (hand at the brow), holds,
and returns.  Each DOF follows minimum-jerk blends between the poses (analytic position,
velocity and acceleration), sampled every 5 ms (601 frames for 3 s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from problems.arm.model_data import ModelData
from problems.errors import UsageError

GRAVITY_M_S2 = 9.80665
DT_S = 0.005
DURATION_S = 3.0
#: Arm hanging at the side, slightly abducted (shoulder_elv > 0 keeps the Y-X-Y shoulder
#: away from its gimbal singularity at zero elevation).
REST_POSE_RAD = np.array([0.35, 0.26, 0.0, 0.26, 0.0])
#: Salute pose: chosen by forward kinematics so that the fingertips (FINGERTIP_IN_RADIUS_M)
#: reach the right brow (BROW_TARGET_M) while the muscles can still hold the pose with a
#: 3 kg load (higher elevations put the fingertips closer but exceed the fixed-scapula
#: model's strength); tests/test_motions.py checks both.
SALUTE_POSE_RAD = np.array([1.10, 1.25, -0.93, 2.20, 0.60])
#: Right brow, thorax frame (x anterior, y up, z right; origin at the thorax origin), m.
BROW_TARGET_M = np.array([0.10, 0.22, 0.07])
#: Fingertip with the wrist straight: 10 cm beyond the hand's centre of mass along the line
#: from the radius origin through it (radius frame), m.
FINGERTIP_BEYOND_HAND_COM_M = 0.10
#: Segments (start_s, end_s, from_pose, to_pose): raise, hold, lower.
_SEGMENTS = ((0.0, 1.2, "rest", "salute"), (1.2, 1.8, "salute", "salute"),
             (1.8, 3.0, "salute", "rest"))


class MotionError(UsageError):
    """A motion is malformed; the message names the motion and the offending entry."""


@dataclass(frozen=True)
class Motion:
    """Desired kinematics and external load, one row per frame.

    ``t_s`` (F,); ``q_rad``, ``qd_rad_s``, ``qdd_rad_s2`` (F, n); ``f_hand_N`` (F, 3) force
    on the hand (thorax frame); ``load_kg`` (F,) the held mass behind that force.
    """

    name: str
    description: str
    t_s: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    qdd_rad_s2: np.ndarray
    f_hand_N: np.ndarray
    load_kg: np.ndarray

    @property
    def n_frames(self) -> int:
        return self.t_s.shape[0]

    def validate(self, data: ModelData) -> None:
        """Raise :class:`MotionError` naming the array, frame and DOF of any bad value."""
        n = data.n_dof
        frames = self.t_s.shape[0]
        for key, width in (("q_rad", n), ("qd_rad_s", n), ("qdd_rad_s2", n), ("f_hand_N", 3)):
            arr = getattr(self, key)
            if arr.shape != (frames, width):
                raise MotionError(f"motion '{self.name}': {key} has shape {arr.shape}, "
                                  f"expected ({frames}, {width})")
        for key in ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "f_hand_N"):
            arr = np.asarray(getattr(self, key))
            bad = np.argwhere(~np.isfinite(arr))
            if bad.size:
                frame = int(bad[0][0])
                col = f", column {int(bad[0][1])}" if arr.ndim > 1 else ""
                raise MotionError(f"motion '{self.name}': {key} is not finite at frame {frame}"
                                  f"{col} (t = {self.t_s[frame]} s)")
        lo, hi = data.ranges_rad[:, 0], data.ranges_rad[:, 1]
        out = np.argwhere((self.q_rad < lo - 1e-9) | (self.q_rad > hi + 1e-9))
        if out.size:
            f, j = (int(v) for v in out[0])
            raise MotionError(f"motion '{self.name}': {data.coordinates[j]} = "
                              f"{self.q_rad[f, j]:.4f} rad at frame {f} is outside its range "
                              f"[{lo[j]:.4f}, {hi[j]:.4f}]")


def _min_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimum-jerk blend s(tau) and its first two derivatives w.r.t. tau, tau in [0, 1]."""
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = 30 * tau**2 - 60 * tau**3 + 30 * tau**4
    dds = 60 * tau - 180 * tau**2 + 120 * tau**3
    return s, ds, dds


def salute_kinematics(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Desired ``q``, ``qd``, ``qdd`` (F, 5) of the salute at times ``t_s`` (F,)."""
    t = np.asarray(t_s, dtype=float)
    poses = {"rest": REST_POSE_RAD, "salute": SALUTE_POSE_RAD}
    q = np.tile(REST_POSE_RAD, (t.size, 1))
    qd = np.zeros_like(q)
    qdd = np.zeros_like(q)
    for start, end, a, b in _SEGMENTS:
        inside = (t >= start) & (t <= end)
        span = end - start
        s, ds, dds = _min_jerk((t[inside] - start) / span)
        delta = poses[b] - poses[a]
        q[inside] = poses[a] + s[:, None] * delta
        qd[inside] = ds[:, None] * delta / span
        qdd[inside] = dds[:, None] * delta / span**2
    return q, qd, qdd


def _salute(name: str, description: str, load_kg: np.ndarray, t: np.ndarray) -> Motion:
    q, qd, qdd = salute_kinematics(t)
    f_hand = np.zeros((t.size, 3))
    f_hand[:, 1] = -GRAVITY_M_S2 * load_kg
    return Motion(name, description, t, q, qd, qdd, f_hand, load_kg)


def _times(dt_s: float) -> np.ndarray:
    frames = int(round(DURATION_S / dt_s)) + 1
    return np.linspace(0.0, DURATION_S, frames)


def salute(dt_s: float = DT_S) -> Motion:
    """The note's 3 s salute, unloaded."""
    t = _times(dt_s)
    return _salute("salute", "3 s salute: rest -> hand at brow -> hold -> rest", np.zeros(t.size), t)


def salute_loaded(dt_s: float = DT_S, load_kg: float = 2.0) -> Motion:
    """The salute holding a mass in the hand (its weight as a force at the hand)."""
    t = _times(dt_s)
    return _salute("salute_loaded", f"salute holding {load_kg} kg in the hand",
                   np.full(t.size, load_kg), t)


def salute_load_step(dt_s: float = DT_S, load_kg: float = 3.0, step_s: float = 1.0) -> Motion:
    """The salute with a load that appears suddenly at ``step_s`` (the note's weak point)."""
    t = _times(dt_s)
    load = np.where(t >= step_s - 1e-12, load_kg, 0.0)
    return _salute("salute_load_step", f"salute; {load_kg} kg appears in the hand at {step_s} s",
                   load, t)


MOTIONS = {"salute": salute, "salute_loaded": salute_loaded, "salute_load_step": salute_load_step}
