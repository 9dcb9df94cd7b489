"""A problem on any model of the suite's own data format (a ``.json`` like
``problems/data/arm30.json``) and a coordinates motion file: our CasADi model builds the frames,
so every method runs on it, tracking and collocation included.  Declared in a problem file
(:mod:`problems.files.problem_file`) with ``model = "my_model.json"``.

The motion (``.mot``/``.sto``, degrees or radians as its header says) gives q; speeds and
accelerations are the derivatives of a quintic interpolating spline of q (scipy), after an
optional zero-lag 4th-order Butterworth low-pass (``lowpass_hz``), the same treatment as the
built-in motions' noise setting (``problems.arm.variants``).  No hand load.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from problems.errors import UsageError


@dataclass(frozen=True)
class NativeSource:
    model: str  # absolute path of the model .json
    motion: str
    lowpass_hz: float | None = None
    start_s: float | None = None
    end_s: float | None = None
    kind: str = "native"
    digest: str = ""

    @classmethod
    def make(cls, model, motion, lowpass_hz=None, start_s=None, end_s=None) -> "NativeSource":
        from problems.arm.model_data import ModelDataError, load_model_data
        from problems.opensim.problem import MOTION_SUFFIXES

        model, motion = Path(model), Path(motion)
        for path, what in ((model, "model"), (motion, "motion")):
            if not path.is_file():
                raise UsageError(f"{path}: no such {what} file")
        if motion.suffix.lower() not in MOTION_SUFFIXES:
            raise UsageError(f"{motion}: a motion file should end in {' or '.join(MOTION_SUFFIXES)}")
        try:
            load_model_data(model)
        except ModelDataError:  # names the file and the entry already
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise UsageError(f"{model}: not a model of this suite's format ({type(exc).__name__}: {exc})") from None
        if lowpass_hz is not None and not (np.isfinite(lowpass_hz) and lowpass_hz > 0):
            raise UsageError(f"{motion}: lowpass_hz must be a finite number > 0, got {lowpass_hz}")
        check_window(motion, start_s, end_s)
        fields = {"model": str(model.resolve()), "motion": str(motion.resolve()),
                  "lowpass_hz": None if lowpass_hz is None else float(lowpass_hz),
                  "start_s": None if start_s is None else float(start_s),
                  "end_s": None if end_s is None else float(end_s)}
        content = {k: hashlib.sha256(Path(fields[k]).read_bytes()).hexdigest() for k in ("model", "motion")}
        digest = hashlib.sha256(json.dumps({**fields, **content}, sort_keys=True).encode()).hexdigest()[:20]
        source = cls(**fields, digest=digest)
        source.motion_data()  # every mistake in the motion is found now
        return source

    def as_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        filt = f", low-pass {self.lowpass_hz:g} Hz" if self.lowpass_hz else ""
        return f"model {Path(self.model).name} + motion {Path(self.motion).name}{filt}"

    def motion_data(self):
        """The desired motion (problems.arm.motions.Motion) on the model's coordinates."""
        from scipy.interpolate import make_interp_spline
        from scipy.signal import butter, filtfilt

        from problems.arm.model_data import load_model_data
        from problems.arm.motions import Motion
        from problems.opensim.io import in_degrees, read_storage

        data = load_model_data(self.model)
        try:
            header, labels, t, values = read_storage(Path(self.motion), increasing=True)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        extra = [c for c in labels if c not in data.coordinates]
        missing = [c for c in data.coordinates if c not in labels]
        if extra or missing:
            raise UsageError(f"{self.motion}: " + "; ".join(
                ([f"column(s) {', '.join(extra)} name no coordinate of {Path(self.model).name}"] if extra else [])
                + ([f"no column for coordinate(s) {', '.join(missing)}"] if missing else [])))
        bad = np.argwhere(~np.isfinite(values))
        if bad.size:
            raise UsageError(f"{self.motion}: value not finite at time {t[bad[0][0]]:g} s, "
                             f"column '{labels[bad[0][1]]}'")
        if t.size < 6 or np.any(np.diff(t) <= 0):
            raise UsageError(f"{self.motion}: needs >= 6 rows at increasing times")
        q = values[:, [labels.index(c) for c in data.coordinates]]
        try:
            degrees = in_degrees(header, Path(self.motion))
        except ValueError as exc:
            raise UsageError(f"{self.motion}: {exc}") from None
        if degrees:
            q = np.radians(q)
        if self.lowpass_hz is not None:
            nyquist = 0.5 / float(np.median(np.diff(t)))
            if not self.lowpass_hz < nyquist:
                raise UsageError(f"{self.motion}: lowpass_hz {self.lowpass_hz} is not below the Nyquist "
                                 f"frequency {nyquist:g} Hz")
            b, a = butter(4, self.lowpass_hz / nyquist)
            q = filtfilt(b, a, q, axis=0)
        spline = make_interp_spline(t, q, k=5, axis=0)
        lo = t[0] if self.start_s is None else self.start_s
        hi = t[-1] if self.end_s is None else self.end_s
        if lo < t[0] - 1e-9 or hi > t[-1] + 1e-9 or hi <= lo:
            raise UsageError(f"{self.motion}: window [{lo:g}, {hi:g}] s is not inside the motion "
                             f"[{t[0]:g}, {t[-1]:g}] s")
        keep = (t >= lo - 1e-9) & (t <= hi + 1e-9)
        ts = t[keep]
        if ts.size < MIN_WINDOW_FRAMES:
            raise UsageError(f"{self.motion}: the window [{lo:g}, {hi:g}] s holds {ts.size} sample(s) of the motion; "
                             f"a problem needs at least {MIN_WINDOW_FRAMES}")
        motion = Motion(name=Path(self.motion).stem, description=self.describe(), t_s=ts, q_rad=q[keep],
                        qd_rad_s=spline.derivative(1)(ts), qdd_rad_s2=spline.derivative(2)(ts),
                        f_hand_N=np.zeros((ts.size, 3)), load_kg=np.zeros(ts.size))
        motion.validate(data)
        return motion


#: The fewest frames a problem's window may hold (a motion needs a start, a middle and an end).
MIN_WINDOW_FRAMES = 3


def check_window(where, start_s, end_s) -> None:
    """``start_s``/``end_s`` (either may be None) finite, and the end after the start; else a
    UsageError naming ``where``."""
    for name, v in (("start_s", start_s), ("end_s", end_s)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v)):
            raise UsageError(f"{where}: {name} must be a finite time in s, got {v!r}")
    if start_s is not None and end_s is not None and not end_s > start_s:
        raise UsageError(f"{where}: end_s ({end_s:g} s) must come after start_s ({start_s:g} s)")


def native_problem(name: str, source: NativeSource):
    """The registry's Problem on this model and motion (every method and mode can run on it)."""
    from problems.arm.equations import load_model
    from problems.arm.problem import Problem

    return Problem(name, load_model(source.model), source.motion_data(), (), source.describe())
