"""Measured muscle activity (EMG) a problem may carry, and how a prediction is scored against it.

A problem from files may name an EMG file (``.sto``/``.mot``: time and one envelope column per
channel, as OpenSim writes them) and a channel map (``.toml``: ``channel = ["muscle", ...]``, each
channel's envelope standing for the mean activation of its muscles).  Both are checked when the
problem is built: a channel the file lacks, a muscle the model lacks, a value that is not finite,
times that do not increase or do not cover the problem's frames are refused in one line.

Scoring (:func:`agreement`): EMG is normalised per channel (to its own maximum), so the numbers
compare shape and timing, not magnitude.  Per channel, over the frames where the prediction is
certified: Pearson's r at zero lag, and the best r with EMG leading the prediction by 0-150 ms
(the electromechanical delay; EMG at t - lag against the prediction at t) with that lag; on/off
agreement at zero lag (on = above 20 % of the signal's own peak over the frames; the share of frames
where EMG and prediction agree); the time of each one's peak.  A prediction that never turns on
(its range over the frames below 0.01 of full activation) is *silent*: no r, flagged, and counted
as disagreeing on every frame where EMG is on.
"""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from problems.errors import UsageError

#: EMG may lead the prediction by up to this (s): the electromechanical delay searched.
MAX_LAG_S = 0.150
LAG_STEP_S = 0.001
#: "On": above this share of the signal's own peak over the frames.
ON_SHARE = 0.20
#: A prediction whose range over the frames is below this (activation) never turns on: silent.
SILENT_RANGE = 0.01


@dataclass(frozen=True)
class EmgSource:
    """Where a problem's EMG comes from (absolute paths); checked when made."""

    file: str
    map: str

    @classmethod
    def make(cls, file, map_file) -> "EmgSource":
        from problems.opensim.problem import MOTION_SUFFIXES

        file, map_file = Path(file).expanduser(), Path(map_file).expanduser()
        for path, suffixes, what in ((file, MOTION_SUFFIXES, "EMG"), (map_file, (".toml",), "EMG channel map")):
            if not path.is_file():
                raise UsageError(f"{path}: no such {what} file")
            if path.suffix.lower() not in suffixes:
                raise UsageError(f"{path}: an {what} file should end in {' or '.join(suffixes)}")
        source = cls(str(file.resolve()), str(map_file.resolve()))
        load(source.file, source.map)  # every mistake in the files is found now
        return source

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class Emg:
    """Envelopes by channel (T, C) at their own times, and the muscles each channel stands for."""

    file: str
    channels: tuple[str, ...]
    muscles: tuple[tuple[str, ...], ...]
    t_s: np.ndarray
    values: np.ndarray

    def check(self, muscles, t_s: np.ndarray, where: str) -> None:
        """Refuse, in one line, a mapped muscle the problem lacks or frames the EMG does not cover."""
        known = set(muscles)
        for channel, names in zip(self.channels, self.muscles):
            unknown = [m for m in names if m not in known]
            if unknown:
                raise UsageError(f"{where}: EMG channel '{channel}' maps to muscle(s) {', '.join(unknown)}, which "
                                 f"the problem does not have (its muscles: {', '.join(list(muscles)[:8])}, ...)")
        lo, hi = float(np.min(t_s)), float(np.max(t_s))
        if self.t_s[0] > lo + 1e-9 or self.t_s[-1] < hi - 1e-9:
            raise UsageError(f"{self.file}: EMG covers {self.t_s[0]:g}-{self.t_s[-1]:g} s, not the problem's "
                             f"frames at {lo:g}-{hi:g} s")

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """Envelopes at the given times (F, C), linear between samples; NaN outside the file."""
        return np.stack([self.channel_at(t_s, c) for c in range(len(self.channels))], axis=1)

    def channel_at(self, t_s: np.ndarray, channel: int) -> np.ndarray:
        """One channel's envelope at the given times (F,), as :meth:`at`."""
        return np.interp(np.asarray(t_s, dtype=float), self.t_s, self.values[:, channel], left=np.nan,
                         right=np.nan)


def read_map(path: Path) -> dict[str, tuple[str, ...]]:
    """``{channel: muscles}`` of a channel map (a TOML table of lists of muscle names)."""
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: not valid TOML ({exc})") from None
    if not doc:
        raise UsageError(f"{path}: no channel (a map holds lines like: soleus = [\"soleus_r\"])")
    out = {}
    for channel, muscles in doc.items():
        if (not isinstance(muscles, list) or not muscles
                or not all(isinstance(m, str) and m for m in muscles)):
            raise UsageError(f"{path}: channel '{channel}' must map to a non-empty list of muscle names, "
                             f"got {muscles!r}")
        if len(set(muscles)) < len(muscles):
            raise UsageError(f"{path}: channel '{channel}' names a muscle twice")
        out[channel] = tuple(muscles)
    return out


@functools.lru_cache(maxsize=8)
def load(file: str, map_file: str) -> Emg:
    """The EMG of a file and a channel map, every mistake refused in one line naming it."""
    from problems.opensim.io import read_storage

    mapping = read_map(Path(map_file))
    try:
        _, labels, t, data = read_storage(Path(file), increasing=True)
    except ValueError as exc:
        raise UsageError(f"{file}: not a readable EMG file ({str(exc).splitlines()[0][:200]})") from None
    missing = [c for c in mapping if c not in labels]
    if missing:
        raise UsageError(f"{map_file}: channel(s) {', '.join(missing)} not in {file} (its channels: "
                         f"{', '.join(labels)})")
    cols = [labels.index(c) for c in mapping]
    values = data[:, cols]
    bad = np.argwhere(~np.isfinite(values))
    if bad.size:
        r, c = bad[0]
        raise UsageError(f"{file}: value not finite at time {t[r]:g} s, channel '{list(mapping)[c]}'")
    if t.size < 2:
        raise UsageError(f"{file}: {t.size} row(s); EMG needs at least 2")
    return Emg(str(file), tuple(mapping), tuple(mapping.values()), t, values)


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return math.nan
    x, y = x[ok] - x[ok].mean(), y[ok] - y[ok].mean()
    den = math.sqrt(float(x @ x) * float(y @ y))
    return float(x @ y) / den if den > 0 else math.nan


def agreement(t_s: np.ndarray, prediction: np.ndarray, emg: Emg, channel: int) -> dict:
    """One channel's agreement (see the module's docstring): prediction (F,) at frame times
    ``t_s``, NaN where it is not certified."""
    t_s = np.asarray(t_s, dtype=float)
    pred = np.asarray(prediction, dtype=float)
    env = emg.channel_at(t_s, channel)
    use = np.isfinite(pred) & np.isfinite(env)
    out = {"channel": emg.channels[channel], "muscles": " ".join(emg.muscles[channel]), "frames": int(use.sum()),
           "r": math.nan, "r_best": math.nan, "lag_ms": math.nan, "onoff_agreement": math.nan,
           "emg_peak_t_s": math.nan, "pred_peak_t_s": math.nan, "silent": False}
    if use.sum() < 3:
        return out
    p, e, t = pred[use], env[use], t_s[use]
    out["emg_peak_t_s"] = float(t[int(np.argmax(e))])
    emg_on = e > ON_SHARE * e.max()
    if p.max() - p.min() < SILENT_RANGE:
        out["silent"] = True
        out["onoff_agreement"] = float(np.mean(~emg_on))  # never on: wrong wherever EMG is on
        return out
    out["pred_peak_t_s"] = float(t[int(np.argmax(p))])
    out["r"] = _pearson(p, e)
    pred_on = p > ON_SHARE * p.max()
    out["onoff_agreement"] = float(np.mean(pred_on == emg_on))
    best, best_lag = -math.inf, math.nan
    for lag in np.arange(0.0, MAX_LAG_S + LAG_STEP_S / 2, LAG_STEP_S):  # EMG leads: EMG at t - lag
        shifted = emg.channel_at(t - lag, channel)
        if not np.isfinite(shifted).all():
            break  # before the EMG file begins: no longer lags
        r = _pearson(p, shifted)
        if r > best + 1e-12:
            best, best_lag = r, float(lag)
    if math.isfinite(best):
        out["r_best"], out["lag_ms"] = best, round(best_lag * 1000.0, 6)
    return out


def channel_predictions(activation: np.ndarray, muscle_names, emg: Emg) -> np.ndarray:
    """(F, C): each channel's prediction, the mean activation of its muscles (NaN rows stay NaN)."""
    index = {m: k for k, m in enumerate(muscle_names)}
    return np.stack([np.mean(activation[:, [index[m] for m in names]], axis=1) for names in emg.muscles], axis=1)


def emg_of(files: dict | None, problem: str) -> Emg | None:
    """The EMG a problem from files carries (``Settings.problem_files``' entry), or None."""
    entry = (files or {}).get(problem, {}).get("emg")
    return None if entry is None else load(entry["file"], entry["map"])
