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


#: Raw EMG from a C3D file becomes an envelope the standard way: a zero-lag band-pass (Butterworth, this order,
#: run forward and back), full-wave rectification, a zero-lag low-pass.  Defaults (problem-file keys
#: ``emg_bandpass_hz``, ``emg_lowpass_hz``):
C3D_BANDPASS_HZ = (20.0, 400.0)
C3D_LOWPASS_HZ = 6.0
C3D_FILTER_ORDER = 4
#: A C3D channel whose band-passed RMS is below this share of the median mapped channel's is dead (flat: a
#: detached electrode): left out of the scores, named in a warning.
C3D_DEAD_SHARE = 0.10
C3D_SUFFIX = ".c3d"


@dataclass(frozen=True)
class EmgSource:
    """Where a problem's EMG comes from (absolute paths); checked when made.  A ``.c3d`` file holds raw analog
    EMG: ``c3d_frame_at_t0`` is the c3d frame at the motion's t = 0 (without it the file's first frame is taken,
    with a warning), the filters as :data:`C3D_BANDPASS_HZ` and :data:`C3D_LOWPASS_HZ` unless given."""

    file: str
    map: str
    c3d_frame_at_t0: int | None = None
    bandpass_hz: tuple[float, float] | None = None
    lowpass_hz: float | None = None

    @classmethod
    def make(cls, file, map_file, c3d_frame_at_t0=None, bandpass_hz=None, lowpass_hz=None) -> "EmgSource":
        import sys

        from problems.opensim.problem import MOTION_SUFFIXES

        file, map_file = Path(file).expanduser(), Path(map_file).expanduser()
        for path, suffixes, what in ((file, (*MOTION_SUFFIXES, C3D_SUFFIX), "EMG"),
                                     (map_file, (".toml",), "EMG channel map")):
            if not path.is_file():
                raise UsageError(f"{path}: no such {what} file")
            if path.suffix.lower() not in suffixes:
                raise UsageError(f"{path}: an {what} file should end in {' or '.join(suffixes)}")
        c3d = file.suffix.lower() == C3D_SUFFIX
        given = {"emg_c3d_frame_at_t0": c3d_frame_at_t0, "emg_bandpass_hz": bandpass_hz, "emg_lowpass_hz": lowpass_hz}
        if not c3d and any(v is not None for v in given.values()):
            raise UsageError(f"{file}: {', '.join(k for k, v in given.items() if v is not None)} apply to raw EMG in "
                             "a .c3d file only (this file holds envelopes)")
        if c3d_frame_at_t0 is not None and (isinstance(c3d_frame_at_t0, bool) or not isinstance(c3d_frame_at_t0, int)):
            raise UsageError(f"emg_c3d_frame_at_t0 must be a whole c3d frame number, got {c3d_frame_at_t0!r}")
        if bandpass_hz is not None:
            ok = (isinstance(bandpass_hz, (list, tuple)) and len(bandpass_hz) == 2
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                          for v in bandpass_hz)
                  and 0 < bandpass_hz[0] < bandpass_hz[1])
            if not ok:
                raise UsageError(f"emg_bandpass_hz must be [low, high] with 0 < low < high (Hz), got {bandpass_hz!r}")
            bandpass_hz = (float(bandpass_hz[0]), float(bandpass_hz[1]))
        if lowpass_hz is not None and (isinstance(lowpass_hz, bool) or not isinstance(lowpass_hz, (int, float))
                                       or not math.isfinite(lowpass_hz) or lowpass_hz <= 0):
            raise UsageError(f"emg_lowpass_hz must be a positive frequency (Hz), got {lowpass_hz!r}")
        source = cls(str(file.resolve()), str(map_file.resolve()), c3d_frame_at_t0, bandpass_hz,
                     None if lowpass_hz is None else float(lowpass_hz))
        emg = source.load()  # every mistake in the files is found now
        if c3d and c3d_frame_at_t0 is None:
            print(f"warning: {file}: no emg_c3d_frame_at_t0 (the c3d frame at the motion's t = 0): the EMG is aligned "
                  "on the file's first frame; a motion that starts at a later frame is off by the difference",
                  file=sys.stderr)
        if emg.dead:
            print(f"warning: {file}: EMG channel(s) {', '.join(emg.dead)} look dead (band-passed RMS below "
                  f"{C3D_DEAD_SHARE:.0%} of the median channel's): left out of the scores", file=sys.stderr)
        return source

    def as_dict(self) -> dict:
        return asdict(self)

    def load(self) -> "Emg":
        if Path(self.file).suffix.lower() == C3D_SUFFIX:
            return load_c3d(self.file, self.map, self.c3d_frame_at_t0, self.bandpass_hz or C3D_BANDPASS_HZ,
                            self.lowpass_hz or C3D_LOWPASS_HZ)
        return load(self.file, self.map)



@dataclass(frozen=True, eq=False)
class Emg:
    """Envelopes by channel (T, C) at their own times, and the muscles each channel stands for."""

    file: str
    channels: tuple[str, ...]
    muscles: tuple[tuple[str, ...], ...]
    t_s: np.ndarray
    values: np.ndarray
    #: mapped channels left out as dead (flat), from a raw c3d file
    dead: tuple[str, ...] = ()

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


def read_c3d(path: Path) -> tuple[list[str], np.ndarray, float, float, int]:
    """(analog labels, analog samples (channels, N) as the file scales them, analog rate (Hz), point rate (Hz),
    first frame number) of a C3D file (read by the ``c3d`` package: data only)."""
    import warnings

    import c3d

    try:
        with open(path, "rb") as fh, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the reader warns about parameters it does not know
            reader = c3d.Reader(fh)
            labels = [str(x).strip() for x in reader.analog_labels]
            blocks = [a for _, _, a in reader.read_frames()]
            rate, point_rate, first = float(reader.analog_rate), float(reader.point_rate), int(reader.first_frame)
    except Exception as exc:  # any mistake in a binary file: one line
        raise UsageError(f"{path}: not a readable C3D file ({type(exc).__name__}: {str(exc)[:160]})") from None
    if not labels or not blocks:
        raise UsageError(f"{path}: no analog channels (raw EMG is stored as analog data)")
    analog = np.concatenate([np.atleast_2d(np.asarray(b, dtype=float)) for b in blocks], axis=1)
    if analog.shape[0] != len(labels) or not (rate > 0 and point_rate > 0):
        raise UsageError(f"{path}: {analog.shape[0]} analog rows for {len(labels)} labels, or rates {rate:g} / "
                         f"{point_rate:g} Hz")
    return labels, analog, rate, point_rate, first


def envelope(raw: np.ndarray, rate_hz: float, bandpass_hz=C3D_BANDPASS_HZ, lowpass_hz=C3D_LOWPASS_HZ,
             order: int = C3D_FILTER_ORDER) -> tuple[np.ndarray, np.ndarray]:
    """(envelope, band-passed signal) of raw EMG (channels, N) sampled at ``rate_hz``: zero-lag Butterworth
    band-pass (its upper edge held below Nyquist), full-wave rectification, zero-lag low-pass."""
    from scipy.signal import butter, sosfiltfilt

    nyquist = rate_hz / 2.0
    hi = min(bandpass_hz[1], 0.95 * nyquist)
    if not bandpass_hz[0] < hi or not lowpass_hz < nyquist:
        raise UsageError(f"EMG filters {bandpass_hz} Hz band-pass, {lowpass_hz:g} Hz low-pass do not fit a "
                         f"{rate_hz:g} Hz signal")
    band = sosfiltfilt(butter(order, [bandpass_hz[0], hi], btype="bandpass", fs=rate_hz, output="sos"),
                       raw - raw.mean(axis=1, keepdims=True), axis=1)
    env = sosfiltfilt(butter(order, lowpass_hz, fs=rate_hz, output="sos"), np.abs(band), axis=1)
    return np.maximum(env, 0.0), band


@functools.lru_cache(maxsize=8)
def load_c3d(file: str, map_file: str, frame_at_t0: int | None, bandpass_hz: tuple[float, float],
             lowpass_hz: float) -> Emg:
    """The EMG envelopes of a C3D file's analog channels named by a channel map, on the motion's clock
    (analog sample k at (first_frame - frame_at_t0) / point_rate + k / analog_rate; without ``frame_at_t0`` the
    first frame is t = 0); dead channels (:data:`C3D_DEAD_SHARE`) left out and named."""
    mapping = read_map(Path(map_file))
    labels, analog, rate, point_rate, first = read_c3d(Path(file))
    missing = [c for c in mapping if c not in labels]
    if missing:
        raise UsageError(f"{map_file}: channel(s) {', '.join(missing)} not in {file} (its analog channels: "
                         f"{', '.join(labels)})")
    raw = analog[[labels.index(c) for c in mapping]]
    bad = np.argwhere(~np.isfinite(raw))
    if bad.size:
        raise UsageError(f"{file}: analog value not finite in channel '{list(mapping)[bad[0][0]]}' at sample "
                         f"{int(bad[0][1])}")
    if raw.shape[1] < 4 * C3D_FILTER_ORDER * 3:
        raise UsageError(f"{file}: {raw.shape[1]} analog samples; too few to filter")
    env, band = envelope(raw, rate, bandpass_hz, lowpass_hz)
    rms = np.sqrt(np.mean(band ** 2, axis=1))
    # flat against the others, or flat outright (a constant: nothing left once band-passed)
    dead_mask = (rms < C3D_DEAD_SHARE * float(np.median(rms))) | (rms <= 1e-9 * np.max(np.abs(raw), axis=1))
    channels = [c for c, d in zip(mapping, dead_mask) if not d]
    if not channels:
        raise UsageError(f"{file}: every mapped EMG channel looks dead (flat)")
    t0 = (first - (first if frame_at_t0 is None else frame_at_t0)) / point_rate
    t = t0 + np.arange(raw.shape[1]) / rate
    keep = ~dead_mask
    return Emg(str(file), tuple(channels), tuple(mapping[c] for c in channels), t, env[keep].T,
               dead=tuple(c for c, d in zip(mapping, dead_mask) if d))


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
    if entry is None:
        return None
    fields = dict(entry)
    if fields.get("bandpass_hz") is not None:
        fields["bandpass_hz"] = tuple(fields["bandpass_hz"])
    return EmgSource(**fields).load()
