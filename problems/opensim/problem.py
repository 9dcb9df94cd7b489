"""A benchmark problem from a user's OpenSim files: a model (``.osim``) and a coordinates
motion (``.mot``/``.sto`` from inverse kinematics, degrees or radians as its header says).

OpenSim builds the frames, in a child process (:mod:`problems.opensim.builder`, run through
:mod:`problems.opensim.tool`), along the recipe of its own Static Optimization; this module
turns those terms into the same :class:`~problems.frames.FrameSet` as the built-in problems:
``A = M^-1 R diag(pcsa)`` with ``pcsa = F_max / sigma_max`` (sigma_max = the built-in model's
31.39 N/cm^2), bounds ``[min_control, max_control] * sigma_max`` (muscle physiology off, as SO
with ``use_muscle_physiology`` false), and the model's CoordinateActuators as declared actuators.

The frames are cached by the content of both files and the settings (``cache_dir()/osim_frames``):
a hit skips OpenSim, so workers of a sweep build nothing twice.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import zipfile
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from problems.actuators import append_actuator_columns
from problems.cache import cache_dir
from problems.errors import UsageError
from problems.protocol import (
    ACTUATORS_IN_MODEL,
    FRAMES_AT,
    MODEL_CONTROL_BOUNDS,
    OPENSIM_FILES,
    OPENSIM_MODEL,
    PHYSIOLOGY_OFF,
    PHYSIOLOGY_ON,
)

#: Bump when the builder's output changes, so that cached frames are rebuilt.
BUILDER_VERSION = 11  # 4: ranges; 5: coupler constraints, notes; 6: frame_step; 9: rotational; 10: notes in one unit;
# 11: DeGrooteFregly2016 parameters, frames at given times
MOTION_SUFFIXES = (".mot", ".sto")


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass(frozen=True)
class OsimSource:
    """Where a file problem comes from; ``digest`` covers both files' bytes and the settings."""

    model: str  # absolute path of the .osim
    motion: str  # absolute path of the coordinates file
    lowpass_hz: float | None = None  # None: no filter (OpenSim's default)
    start_s: float | None = None
    end_s: float | None = None
    #: Every muscle's min_control replaced by this (None: the model's own), e.g. 0 for the
    #: pseudoinverse, which needs lb = 0; OpenSim SO then runs on a copy of the model edited so.
    min_control: float | None = None
    external_loads: str | None = None  # an OpenSim ExternalLoads .xml (ground reactions)
    external_loads_data: str | None = None  # its data file, resolved as OpenSim resolves it
    actuators: str | None = None  # an OpenSim ForceSet .xml of reserve/residual actuators
    #: Muscle physiology on: bounds from the muscles' own force-length-velocity curves (the
    #: active fibre force at full activation, rigid tendon), as SO with use_muscle_physiology.
    physiology: bool = False
    #: Frames at every k-th sample of the window (None: every sample), as SO's step_interval k
    frame_step: int | None = None
    digest: str = ""

    @classmethod
    def make(cls, model, motion, lowpass_hz=None, start_s=None, end_s=None, min_control=None,
             external_loads=None, actuators=None, physiology=False, frame_step=None) -> "OsimSource":
        """Check the arguments (files exist and have the right kind; numbers make sense)."""
        model, motion = Path(model).expanduser(), Path(motion).expanduser()
        files = [(model, (".osim",), "model"), (motion, MOTION_SUFFIXES, "motion")]
        if external_loads is not None:
            external_loads = Path(external_loads).expanduser()
            files.append((external_loads, (".xml",), "external loads"))
        if actuators is not None:
            actuators = Path(actuators).expanduser()
            files.append((actuators, (".xml",), "actuator (ForceSet)"))
        for path, suffixes, what in files:
            if not path.is_file():
                raise UsageError(f"{path}: no such {what} file")
            if path.suffix.lower() not in suffixes:
                raise UsageError(f"{path}: a {what} file should end in {' or '.join(suffixes)}")
        data = _external_loads_data(external_loads) if external_loads is not None else None
        t_motion = _check_motion_values(motion)
        if lowpass_hz is not None and not (np.isfinite(lowpass_hz) and lowpass_hz > 0):
            raise UsageError(f"--lowpass-hz must be a finite number > 0, got {lowpass_hz}")
        for name, v in (("--start", start_s), ("--end", end_s)):
            if v is not None and not np.isfinite(v):
                raise UsageError(f"{name} must be a finite time in s, got {v}")
        if min_control is not None and not (np.isfinite(min_control) and 0 <= min_control <= 1):
            raise UsageError(f"--min-control must be in [0, 1], got {min_control}")
        if frame_step is not None and (isinstance(frame_step, bool) or not isinstance(frame_step, int)
                                       or frame_step < 1):
            raise UsageError(f"--frame-step must be a whole number >= 1 (every k-th sample), got {frame_step!r}")
        if start_s is not None and end_s is not None and end_s <= start_s:
            raise UsageError(f"--end ({end_s:g} s) must come after --start ({start_s:g} s)")
        if data is not None:  # OpenSim extrapolates loads outside their data: refuse that instead
            lo = t_motion[0] if start_s is None else start_s
            hi = t_motion[-1] if end_s is None else end_s
            t_loads = _check_motion_values(data)
            if t_loads[0] > lo + 1e-6 or t_loads[-1] < hi - 1e-6:
                raise UsageError(f"{data}: the external loads cover {t_loads[0]:g}-{t_loads[-1]:g} s, not the "
                                 f"window {lo:g}-{hi:g} s of {motion.name} (OpenSim would extrapolate them); "
                                 "give --start/--end inside the loads' times")
        fields = {"model": str(model.resolve()), "motion": str(motion.resolve()),
                  "lowpass_hz": None if lowpass_hz is None else float(lowpass_hz),
                  "start_s": None if start_s is None else float(start_s),
                  "end_s": None if end_s is None else float(end_s),
                  "min_control": None if min_control is None else float(min_control),
                  "external_loads": None if external_loads is None else str(external_loads.resolve()),
                  "external_loads_data": None if data is None else str(data),
                  "actuators": None if actuators is None else str(actuators.resolve()),
                  "physiology": bool(physiology),
                  "frame_step": None if frame_step in (None, 1) else int(frame_step)}
        return cls(**fields, digest=cls.digest_of(fields))

    @staticmethod
    def digest_of(fields: dict, builder: int = BUILDER_VERSION) -> str:
        """The digest of a source's fields, its files' content as they are now, and the frame builder's
        version (``builder``: a stored run's may be older; the content is what says a file changed)."""
        contents = {k: _sha256(Path(v)) for k, v in fields.items()
                    if k in ("model", "motion", "external_loads", "external_loads_data", "actuators") and v}
        key = json.dumps({**fields, "sha256": contents, "builder": builder}, sort_keys=True)
        return hashlib.sha256(key.encode()).hexdigest()[:20]

    @classmethod
    def from_dict(cls, d: dict) -> "OsimSource":
        return cls(**d)

    def as_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        window = ""
        if self.start_s is not None or self.end_s is not None:
            window = f", {self.start_s if self.start_s is not None else 'start'}-{self.end_s or 'end'} s"
        filt = f", low-pass {self.lowpass_hz:g} Hz" if self.lowpass_hz else ", unfiltered"
        floor = "" if self.min_control is None else f", min_control {self.min_control:g}"
        more = "".join(f" + {Path(f).name}" for f in (self.external_loads, self.actuators) if f)
        more += ", physiology on" if self.physiology else ""
        more += f", frames at every {self.frame_step}-th sample" if self.frame_step else ""
        return f"OpenSim files {Path(self.model).name} + {Path(self.motion).name}{more}{filt}{window}{floor}"


def _external_loads_data(xml: Path) -> Path:
    """The data file an ExternalLoads file names, where OpenSim finds it (as given, else beside
    the .xml); a missing one is refused naming both."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(xml).getroot()
    except (ET.ParseError, LookupError, UnicodeError, ValueError, RecursionError) as exc:  # LookupError: an
        raise UsageError(f"{xml}: not an XML file ({exc})") from None  # unknown encoding in its declaration
    node = root.find(".//ExternalLoads/datafile")
    if node is None or not (node.text or "").strip():
        raise UsageError(f"{xml}: no ExternalLoads with a <datafile>")
    name = Path(node.text.strip())
    for candidate in (name, xml.parent / name):
        if candidate.is_file():
            _check_motion_values(candidate)
            return candidate.resolve()
    raise UsageError(f"{xml}: its data file '{name}' is neither at that path nor beside {xml.name}")


def _check_motion_values(path: Path) -> np.ndarray:
    """Refuse what OpenSim's Storage would read silently wrong: a value that is not a finite
    number (Storage stops reading there), times that do not increase, rows of unequal length, an
    ``inDegrees`` that OpenSim would read as radians although it says otherwise.  Returns the
    file's times."""
    from problems.opensim.io import in_degrees, read_storage

    try:
        header, labels, t, data = read_storage(path, increasing=True)
        in_degrees(header, path)
    except ValueError as exc:
        raise UsageError(f"{path}: not a readable motion ({str(exc).splitlines()[0][:200]})") from None
    bad = np.argwhere(~np.isfinite(data))
    if bad.size:
        raise UsageError(f"{path}: value not finite at time {t[bad[0][0]]:g} s, column '{labels[bad[0][1]]}'")
    if not np.isfinite(t).all() or np.any(np.diff(t) <= 0):
        k = int(np.argmax(~np.isfinite(t[1:]) | (np.diff(t) <= 0))) + 1
        raise UsageError(f"{path}: times do not increase at row {k + 1} (t = {t[k]:g} s)")
    return t


#: What a frame-cache entry must hold (``osim_builder.build``'s arrays).
TERM_KEYS = ("M", "bias", "R", "L", "Ldot", "actuator_gen_force", "active_force_N", "t", "q", "qd", "qdd",
             "qdd_of_q_spline", "dofs", "muscles", "range_min", "range_max", "max_isometric_force_N",
             "min_control", "max_control", "actuator_names", "actuator_units", "actuator_optimal_force",
             "actuator_min_control", "actuator_max_control", "dependent", "coupling", "notes",
             "build_s_per_frame")


def build_terms(source: OsimSource, use_cache: bool = True, times: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """OpenSim's frame terms along the motion (from the cache when the files are unchanged); at ``times``
    (inside the window) instead of the motion's samples where given, on the same curves."""
    from problems.opensim import tool as opensim_tool

    at = "" if times is None else "_at_" + hashlib.sha256(np.asarray(times, dtype=float).tobytes()).hexdigest()[:16]
    cached = cache_dir() / "osim_frames" / f"{source.digest}{at}.npz"
    if use_cache and cached.is_file():
        try:
            with np.load(cached) as d:
                terms = dict(d)
            missing = [k for k in TERM_KEYS if k not in terms]
            if missing:
                raise KeyError(f"missing {', '.join(missing)}")
            return terms
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:  # damaged: rebuild it
            print(f"warning: {cached}: damaged frame cache ({type(exc).__name__}); rebuilding it", file=sys.stderr)
            cached.unlink(missing_ok=True)
    if not opensim_tool.available():
        raise UsageError(f"{source.model}: OpenSim problems need OpenSim (pip install opensim)")
    cached.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=cached.parent)
    os.close(fd)
    args = ["frames", "--model", source.model, "--motion", source.motion, "--out", tmp]
    for flag, value in (("--lowpass-hz", source.lowpass_hz), ("--start", source.start_s),
                        ("--end", source.end_s), ("--frame-step", source.frame_step)):
        if value is not None:
            args.append(f"{flag}={value!r}")  # "=": a time may be negative
    for flag, path in (("--external-loads", source.external_loads), ("--actuators", source.actuators)):
        if path is not None:
            args += [flag, path]
    if times is not None:
        np.save(Path(tmp).with_suffix(".times.npy"), np.asarray(times, dtype=float))
        args += ["--times", str(Path(tmp).with_suffix(".times.npy"))]
    try:
        opensim_tool.run(*args)
        os.replace(tmp, cached)  # whole or not at all
    finally:
        Path(tmp).unlink(missing_ok=True)
        Path(tmp).with_suffix(".times.npy").unlink(missing_ok=True)
    with np.load(cached) as d:
        return dict(d)


def terms_at_states(model_path: Path, t_s, q, qd, qdd, workdir: Path) -> dict[str, np.ndarray]:
    """OpenSim's frame terms of a model at given states (no filter, no spline): the check that
    the builder is right, on our own exported arm."""
    from problems.opensim import tool as opensim_tool

    workdir.mkdir(parents=True, exist_ok=True)
    np.savez(workdir / "states.npz", t=t_s, q=q, qd=qd, qdd=qdd)
    opensim_tool.run("frames", "--model", str(model_path), "--states", str(workdir / "states.npz"),
                     "--out", str(workdir / "terms.npz"))
    with np.load(workdir / "terms.npz") as d:
        return dict(d)


def frames_from_terms(terms: dict, max_stress_Ncm2: float, min_control: float | None = None,
                      physiology: bool = False):
    """The FrameSet of OpenSim's terms, the non-path actuators appended; ``min_control`` replaces
    every muscle's own.  Physiology off: sigma in [min, max]_control * sigma_max.  On: times the
    muscle's active force at full activation over F_max (f_L f_V cos(alpha), kept in ``f_L``)."""
    from problems.frames import assemble, check_problem_arrays

    t = terms["t"]
    f, m = t.size, terms["muscles"].size
    pcsa = terms["max_isometric_force_N"] / max_stress_Ncm2
    floor = terms["min_control"] if min_control is None else np.full(m, min_control)
    ones = np.ones((f, m))
    capacity = terms["active_force_N"] / terms["max_isometric_force_N"] if physiology else ones
    lb = floor * max_stress_Ncm2 * capacity
    ub = terms["max_control"] * max_stress_Ncm2 * capacity
    frames = assemble(t, terms["q"], terms["qd"], terms["qdd"], np.zeros((f, 3)), terms["M"], terms["bias"],
                      terms["R"], terms["L"], terms["Ldot"], pcsa, lb, ub, (capacity, ones, ones),
                      [str(x) for x in terms["muscles"]], [str(x) for x in terms["dofs"]])
    names = [str(x) for x in terms["actuator_names"]]
    frames = append_actuator_columns(frames, names, terms["actuator_gen_force"], terms["actuator_min_control"],
                                     terms["actuator_max_control"], terms["actuator_optimal_force"],
                                     [str(u) for u in terms["actuator_units"]], max_stress_Ncm2)
    check_problem_arrays(frames.A, frames.b, frames.lb, frames.ub, where="OpenSim frames")
    return frames, tuple(names)


def static_frames(terms: dict, max_stress_Ncm2: float):
    """The frames of a model whose capacity is its muscles' own tendon force (``--capacity tendon_force``): (the
    frames with the whole tendon forces in b, the muscles' stress at activation 0 (F, m), the frames as the
    static methods face them: that stress moved into b, the variables the activation-driven stresses), and
    the actuators' names."""
    from dataclasses import replace

    raw, actuators = frames_from_terms(terms, max_stress_Ncm2, physiology=True)
    m = raw.n_muscles
    passive0 = terms["tendon_force_at_zero_N"] / raw.pcsa_cm2
    static = replace(raw, b=raw.b - np.einsum("fnm,fm->fn", raw.A[:, :, :m], passive0))
    return raw, passive0, static, actuators


def _leaves_range(values: np.ndarray, lo: float, hi: float) -> bool:
    """Whether a coordinate's values leave its range by more than a tenth of the range."""
    span = max(hi - lo, 1e-9)
    return bool(values.size) and (float(values.min()) < lo - 0.1 * span or float(values.max()) > hi + 0.1 * span)


def check_fits(motion: str, terms: dict) -> None:
    """Refuse (UsageError, one line) a motion whose moving angles leave the model's range by more than a tenth
    of it: more than a third of them, most of which would fit in degrees (the file holds degrees and is read
    as radians), or more than half (a motion of another model).  Every row made from such a motion would be
    meaningless: a degrees file without inDegrees=yes had run and reported ok with 16 coordinates out of range
    by up to 7x.  Translations and coordinates that do not move are no evidence either way."""
    lo, hi, q = terms["range_min"], terms["range_max"], terms["q"]
    dofs = list(terms["dofs"])
    angles = np.asarray(terms["rotational"], dtype=bool) if "rotational" in terms else np.ones(len(dofs), bool)
    moving = angles & (np.ptp(q, axis=0) > 0 if len(q) else angles)  # translations and locked ones: no evidence
    considered = [name for k, name in enumerate(dofs) if moving[k]]
    outside = [name for k, name in enumerate(dofs) if moving[k] and _leaves_range(q[:, k], lo[k], hi[k])]
    fit = [name for k, name in enumerate(dofs)  # would fit if the file's numbers were degrees
           if name in outside and not _leaves_range(np.radians(q[:, k]), lo[k], hi[k])]
    if len(outside) < 2 or len(outside) <= len(considered) / 3:
        return
    if len(fit) >= 0.8 * len(outside):
        raise UsageError(f"{motion}: {len(outside)} of {len(considered)} moving angles leave their range in the model "
                         f"({', '.join(outside[:4])}{', ...' if len(outside) > 4 else ''}) and {len(fit)} would fit "
                         "in degrees: the file holds degrees but is read as radians (add inDegrees=yes to its header)")
    if len(outside) <= len(considered) / 2:
        return
    raise UsageError(f"{motion}: {len(outside)} of {len(considered)} moving angles leave their range in the model "
                     f"({', '.join(outside[:4])}{', ...' if len(outside) > 4 else ''}): a motion of another model, or "
                     "other sign conventions (nothing is solved on it)")


def out_of_range(motion: str, terms: dict) -> list[str]:
    """One warning line naming the coordinates whose motion leaves the model's range by more
    than a tenth of the range (e.g. degrees read as radians; OpenSim reads them as the header says),
    or none."""
    lo, hi, q = terms["range_min"], terms["range_max"], terms["q"]
    outside = [f"{name} {q[:, k].min():.4g} to {q[:, k].max():.4g} (range {lo[k]:.4g} to {hi[k]:.4g})"
               for k, name in enumerate(terms["dofs"]) if _leaves_range(q[:, k], lo[k], hi[k])]
    if not outside:
        return []
    return [f"{motion}: {len(outside)} coordinate(s) leave their range in the model: {'; '.join(outside)} "
            "(read as OpenSim reads the file: in degrees only with inDegrees=yes)"]


#: The frames judged before any method runs: the motion's first ones, and as many spread over it.
JUDGED_FRAMES = 10
#: The share of judged frames beyond reach at which the motion is refused (below it: a warning).  A motion
#: that does not fit its model has nearly none within reach (gait2392's IK on the Rajagopal model: 0 of 211);
#: a fitting one with end effects of its filter a few at its first frames.
REFUSED_SHARE = 0.9


def reachable(frames) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and coordinate, the accelerations the box lb <= x <= ub can reach at most and at least
    (row by row: a coordinate whose b lies outside its interval proves the frame infeasible, whatever the
    others do).  Unbounded actuators reach everything their columns touch."""
    A, lb, ub = frames.A, frames.lb[:, None, :], frames.ub[:, None, :]
    with np.errstate(invalid="ignore"):
        at_lb, at_ub = np.where(A == 0, 0.0, A * lb), np.where(A == 0, 0.0, A * ub)
    return np.minimum(at_lb, at_ub).sum(axis=2), np.maximum(at_lb, at_ub).sum(axis=2)


def _fit_miss(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray | None:
    """A x - b at the smallest ||A x - b||_2 with lb <= x <= ub (scipy's lsq_linear on columns scaled to
    1, fixed variables moved into b), or None where the fit did not converge (no judgement then)."""
    from scipy.optimize import lsq_linear

    fixed = ub <= lb
    b = b - A[:, fixed] @ lb[fixed]
    A, lb, ub = A[:, ~fixed], lb[~fixed], ub[~fixed]
    if A.shape[1] == 0:
        return -b
    scale = np.maximum(np.abs(A).max(axis=0), 1e-300)  # columns scaled: actuators 1e4 apart
    bounded = np.isfinite(lb).all() and np.isfinite(ub).all()
    fit = lsq_linear(A / scale, b, bounds=(lb * scale, ub * scale), method="bvls" if bounded else "trf",
                     tol=1e-12, max_iter=2000)
    if fit.status <= 0:
        return None
    return (A / scale) @ fit.x - b


def judge_start(motion: str, frames, source, terms: dict) -> list[str]:
    """Judge the motion before any method solves all of it, on :data:`JUDGED_FRAMES` frames at its start and
    as many spread over the rest: the smallest ||A x - b|| within the bounds (bounded least squares).  When
    :data:`REFUSED_SHARE` of the judged frames are beyond reach, refuse in one line naming the coordinates, what
    they need and how far beyond reach, and the likely causes; when some are, one warning line.  Returns the
    warnings."""
    n = frames.n_frames
    if n == 0:
        return []
    picks = np.unique(np.concatenate([np.arange(min(JUDGED_FRAMES, n)),
                                      np.linspace(0, n - 1, min(JUDGED_FRAMES, n)).round().astype(int)]))
    head = frames.take(picks)
    lo, hi = reachable(head)
    tol = 1e-6 * np.maximum(1.0, np.abs(head.b).max(axis=1))
    miss = np.zeros_like(head.b)
    judged = np.zeros(len(picks), dtype=bool)
    for f in range(len(picks)):
        m = _fit_miss(head.A[f], head.b[f], head.lb[f], head.ub[f])
        if m is not None:
            miss[f], judged[f] = m, True
    bad = judged & (np.abs(miss).max(axis=1) > 100 * tol)  # well beyond what a certificate forgives
    if not bad.any():
        return []
    dofs = list(head.dofs)
    f = int(np.flatnonzero(bad)[0])
    worst = [int(j) for j in np.argsort(-np.abs(miss[f]))[:2] if abs(miss[f, j]) > 100 * tol[f]]
    needs = "; ".join(f"{dofs[j]} needs {head.b[f, j]:.4g}, {abs(miss[f, j]):.3g} beyond reach (one by one it could "
                      f"get {lo[f, j]:.4g} to {hi[f, j]:.4g}; rad/s² or m/s²)" for j in worst)
    needs = f"at t = {head.t_s[f]:.4g} s: {needs}"
    if bad.sum() < REFUSED_SHARE * len(picks):  # enough within reach (a motion's ends can be off): a warning
        return [f"{motion}: {int(bad.sum())} of {len(picks)} frames judged (its first and some spread over it) are "
                f"infeasible before any method runs ({needs})"]
    causes = []
    translations = [d for d, rot in zip(terms.get("dofs", []), terms.get("rotational", [])) if not rot]
    if source.external_loads is None and len(translations) >= 3:  # a floating base, e.g. a gait model's pelvis
        causes.append("no external loads were given (--external-loads: the ground reactions that hold the model up)")
    if out_of_range(motion, terms):
        causes.append("coordinates leave their range (see the warning above)")
    causes.append("a motion too fast for the model, of another model or with other sign conventions, or too few "
                  "actuators (--actuators: reserves, residuals)")
    raise UsageError(f"{motion}: {int(bad.sum())} of {len(picks)} frames judged (t = {head.t_s[0]:.4g} to "
                     f"{head.t_s[-1]:.4g} s, its "
                     f"first and some spread over it) are infeasible, before any method runs: no forces within the "
                     f"muscles' and actuators' bounds give the motion's accelerations ({needs}); likely: "
                     f"{'; or '.join(causes)}")


@dataclass(frozen=True, eq=False)
class OsimProblem:
    """A problem whose frames OpenSim built from the user's files.  It has no CasADi model of
    ours (``model`` is None): modes that simulate our model (tracking, trajectory) skip it."""

    name: str
    source: OsimSource
    params: tuple = ()
    model = None
    motion = None
    frame_only = False
    capabilities = frozenset({OPENSIM_MODEL, OPENSIM_FILES, FRAMES_AT, ACTUATORS_IN_MODEL})

    def offers(self, capability: str) -> bool | None:
        """What its source says (``problems.protocol.offers``): its physiology, and whether OpenSim's tools
        see the frames' control bounds in the model as it is (not where --min-control replaced them)."""
        if capability in (PHYSIOLOGY_ON, PHYSIOLOGY_OFF):
            return self.source.physiology == (capability == PHYSIOLOGY_ON)
        if capability == MODEL_CONTROL_BOUNDS:
            return self.source.min_control is None
        return None

    @property
    def description(self) -> str:
        return self.source.describe()

    @cached_property
    def _built(self):
        from problems.arm.model_data import load_model_data

        terms = build_terms(self.source)
        frames, actuators = frames_from_terms(terms, load_model_data().max_stress_Ncm2, self.source.min_control,
                                              self.source.physiology)
        check_fits(self.source.motion, terms)
        judged = judge_start(self.source.motion, frames, self.source, terms)  # before any method solves them all
        notes = tuple(str(x) for x in terms["notes"]) + tuple(out_of_range(self.source.motion, terms)) + tuple(judged)
        return frames, actuators, float(terms["build_s_per_frame"]), notes

    def frames(self):
        return self._built[0]

    def frames_at(self, times: np.ndarray):
        """The frames at ``times`` inside the window (a collocation mesh off the motion's samples), on the
        curves the frames at the samples are on (the spline of the filtered samples: at a sample's time they
        are its frame, 4e-16 measured on arm26)."""
        from problems.arm.model_data import load_model_data

        terms = build_terms(self.source, times=np.asarray(times, dtype=float))
        return frames_from_terms(terms, load_model_data().max_stress_Ncm2, self.source.min_control,
                                 self.source.physiology)[0]

    def warnings(self) -> tuple[str, ...]:
        """What is odd but allowed in the files (shown once, where the command line builds the problem)."""
        return self._built[3]

    @property
    def actuators(self) -> tuple[str, ...]:
        """Names of the non-path actuators (the model's and the actuator file's)."""
        return self._built[1]

    @property
    def build_s_per_frame(self) -> float:
        """OpenSim's time to evaluate one frame's terms, when they were built (not cached)."""
        return self._built[2]

    @property
    def has_lower_bounds(self) -> bool:
        return bool((self.frames().lb != 0).any())
