"""The problems by name: the built-in ones (a model, a desired motion and any declared actuators:
``salute``, ``salute_loaded``, ...; ``bench all`` runs the problems marked ``default``, the others run when
named), and the one registry of problem *sources*, where problems from files come from, mirroring
:mod:`solvers.registry` for methods.

A problem from files is an *entry* (a plain dict, what ``Settings.problem_files`` holds by problem
name and a run's manifest keeps): its source's fields, its ``kind`` and a content ``digest``.  A
:class:`ProblemSource` says everything about one kind:

- ``kind``, ``description``, the model-file ``suffixes`` a problem file's ``model`` routes to it, the
  problem-file ``keys`` it takes beside ``name`` and ``model`` (:mod:`problems.files.problem_file`), and the
  ones it ``requires``;
- ``entry(table, files, where)``: the entry from a problem file's table (files checked, paths absolute);
- ``problem(name, entry)``: the :class:`problems.protocol.Problem`;
- ``changed_since(entry)``: why the files are not those the entry was made from, or None;
- ``joint_loads(files, name)``: the joint loads its rows are scored with, or None;
- ``needs_opensim``: whether making its problems needs OpenSim; ``entry_paths``: the entry's fields that are
  paths to its files.

The suite's own: ``osim`` (OpenSim model and motion files; an entry without ``kind`` is one),
``native`` (a model of the suite's own format, ``.json``) and ``frames`` (frame problems in a ``.npz``, as
``bench export --frames`` writes them).  A new source is one module: a class like these, registered by
:func:`register_source` or listed in a plugin module's ``SOURCES`` (``--plugin``: its case workers and Dask workers
load it too)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from problems.actuators import Actuator, reserves
from problems.arm.equations import load_model
from problems.arm.motions import MOTIONS, Motion, salute_loaded
from problems.arm.problem import Problem
from problems.arm.variants import DEFAULTS, vary_motion
from problems.errors import UsageError
from problems.protocol import EQUATIONS, capabilities


class UnknownProblemError(UsageError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


@dataclass(frozen=True)
class ProblemSpec:
    """A registered problem: its motion (``motion(dt_s=...)``), actuators and description."""

    motion: Callable[..., Motion]
    actuators: Callable[[tuple[str, ...]], tuple[Actuator, ...]] | None = None
    description: str = ""
    default: bool = True  # part of `bench all` without naming it


HEAVY_LOAD_KG = 10.0
PROBLEMS: dict[str, ProblemSpec] = {name: ProblemSpec(factory) for name, factory in MOTIONS.items()}
PROBLEMS["salute_heavy_reserves"] = ProblemSpec(
    partial(salute_loaded, load_kg=HEAVY_LOAD_KG),
    actuators=reserves,
    description=(f"salute holding {HEAVY_LOAD_KG:g} kg, more than the muscles can hold on some frames, "
                 "with a reserve actuator on every coordinate (1 N m optimal force, |control| <= 100)"),
    default=False)


def problem_names(default_only: bool = False) -> tuple[str, ...]:
    return tuple(n for n, spec in PROBLEMS.items() if spec.default or not default_only)


def _check(name: str) -> ProblemSpec:
    if name not in PROBLEMS:
        raise UnknownProblemError(f"unknown problem '{name}' (valid: {', '.join(PROBLEMS)})")
    return PROBLEMS[name]


def check_problem_settings(name: str, params: dict | None, files: dict | None, dt_s: float | None = None) -> None:
    """A problem from files takes no problem settings (they vary the built-in motions): any that
    is not its default is a UsageError naming it."""
    if files and name in files:
        used = {k: v for k, v in (params or {}).items() if DEFAULTS.get(k, object()) != v}
        if used or dt_s is not None:
            raise UsageError(f"problem {name} comes from files: the problem settings "
                             f"{', '.join(used) or 'dt_s'} apply to the built-in motions only")


def get_problem(name: str, dt_s: float | None = None, params: dict | None = None, files: dict | None = None):
    """The named problem on the built-in arm model, with problem settings applied
    (:mod:`problems.arm.variants`: load, speed, noise, strength); unknown names list the valid ones.
    ``files`` maps the names of problems from OpenSim files to their source
    (:class:`problems.opensim.problem.OsimSource` as a dict; ``Settings.problem_files``)."""
    if files and name in files:

        check_problem_settings(name, params, files, dt_s)
        return source_of(files[name]).problem(name, data_free(files[name]))  # scored against, not in the frames
    spec = _check(name)
    motion = spec.motion() if dt_s is None else spec.motion(dt_s=dt_s)
    model = load_model()
    actuators = spec.actuators(model.data.coordinates) if spec.actuators else ()
    used = {k: v for k, v in (params or {}).items() if DEFAULTS.get(k, object()) != v}
    description = spec.description
    if used:
        motion = vary_motion(motion, used)
        description = motion.description if not description else f"{description}; {used}"
    return Problem(name, model, motion, actuators, description, tuple(sorted(used.items())))


def joint_loads_of(name: str, params: dict | None = None, files: dict | None = None):
    """The joint loads a problem gives its rows' metric: for a problem from OpenSim files OpenSim's reaction map
    (:class:`problems.opensim.loads.JointLoads`), for one on a model of our format our own equations'
    (:class:`problems.arm.loads.ArmJointLoads`, with the problem's declared actuators and strength); None for a
    name that is no problem."""
    entry = (files or {}).get(name)
    if entry is not None:

        return source_of(entry).joint_loads(files, name)
    from problems.arm.loads import ArmJointLoads

    if name not in PROBLEMS:
        return None
    problem = get_problem(name, params=params)
    return ArmJointLoads(problem.model, problem.motion, problem.declared_actuators,
                         dict(problem.params).get("strength_scale", 1.0))


def changed_since(name: str, entry: dict) -> str | None:
    """Why the files of a problem from files are not the ones a stored run was made from (None: they
    are): its source made again from the files as they are now gives another content digest (a model
    whose muscles were reordered or signs flipped in place, at the same path), under this frame builder's
    version or any earlier one (a run stored before the builder changed is of the same files), or cannot
    be made."""

    try:
        source = source_of(entry)
        why = source.changed_since({**data_free(entry), "digest": entry.get("digest")})
    except Exception as exc:  # a file that cannot be read as it was (gone, damaged): the reason, never a crash
        return f"its files cannot be read as they were ({type(exc).__name__}: {exc})"
    if why:
        fields = data_free(entry)
        files = ", ".join(str(v) for k, v in fields.items() if k in ("model", "motion", "path", "external_loads",
                                                                      "actuators") and v)
        return f"its files changed since the run ({files})"
    return None


def build_file_problems(files: dict) -> list[str]:
    """Build (or read from the cache) every problem from files, so that a mistake in them is found
    before anything runs; returns the warnings of what is odd but allowed in them."""
    from problems.emg import emg_of

    lines = []
    for name in files:
        problem = get_problem(name, files=files)
        fs = problem.frames()
        emg = emg_of(files, name)
        if emg is not None:
            emg.check(fs.muscles, fs.t_s, f"problem '{name}'")
        lines += list(getattr(problem, "warnings", tuple)())
    return lines


def select(names: list[str] | None, default: list[str] | None = None, files: dict | None = None) -> list[str]:
    """The problem selector: names checked against the registry (unknown ones named with the
    valid choices); ``None`` means ``default`` (or every default problem).  With ``files``
    (problems from OpenSim files, by name) and no names, those problems alone; named, they join."""
    files = files or {}
    if names:
        chosen = list(names) + [n for n in files if n not in names]
    else:
        chosen = list(files) or list(default or problem_names(default_only=True))
    for name in chosen:
        if name not in files:
            _check(name)
    return chosen


def model_names(name: str, files: dict | None = None) -> dict:
    """The coordinates, muscles, PCSA (cm^2) and sigma_max (N/cm^2) of a problem's model, by problem name (a name
    that is no problem gets the built-in arm's, so that its error row still has columns)."""
    try:
        problem = get_problem(name, files=files)
    except UsageError:
        problem = None
    if problem is not None and EQUATIONS not in capabilities(problem):  # no model of ours: its frames say
        fs = problem.frames()
        dofs, muscles, pcsa = fs.dofs, fs.muscles, fs.pcsa_cm2
        max_stress = load_model().data.max_stress_Ncm2  # PCSA = F_max / the built-in model's sigma_max
    else:
        data = (problem.model if problem is not None else load_model()).data
        dofs, muscles, pcsa = data.coordinates, data.muscle_names, data.pcsa_cm2
        max_stress = data.max_stress_Ncm2
    return {"dofs": list(dofs), "muscles": list(muscles),
            "pcsa_cm2": dict(zip(muscles, np.asarray(pcsa, dtype=float).tolist())),  # in full: force files use it
            "max_stress_Ncm2": float(max_stress)}


# --- problem sources --------------------------------------------------------------------------------




#: The kind of an entry that names none (entries made before kinds existed are OpenSim ones).
DEFAULT_KIND = "osim"


@runtime_checkable
class ProblemSource(Protocol):
    kind: str
    description: str
    suffixes: tuple[str, ...]
    keys: frozenset[str]
    requires: frozenset[str]
    needs_opensim: bool
    #: the entry's fields that are paths to its files (a manifest's entries are checked to have them)
    entry_paths: tuple[str, ...]

    def entry(self, table: dict, files: dict[str, Path], where: str) -> dict:
        """The entry of a problem file's table (``files``: its path keys, absolute)."""

    def problem(self, name: str, entry: dict):
        """The problem an entry stands for."""

    def changed_since(self, entry: dict) -> str | None:
        """Why the entry's files are not the ones it was made from (None: they are)."""

    def joint_loads(self, files: dict, name: str):
        """The joint loads of the problem ``name`` (``files``: every problem's entry), or None."""


class OsimFiles:
    """OpenSim model and motion files (:mod:`problems.opensim.problem`)."""

    kind = "osim"
    description = "an OpenSim model (.osim) and its motion: frames built by OpenSim in a child process"
    suffixes = (".osim",)
    keys = frozenset({"motion", "lowpass_hz", "start_s", "end_s", "external_loads", "actuators", "min_control",
                      "physiology", "frame_step", "emg", "emg_map", "emg_c3d_frame_at_t0", "emg_bandpass_hz",
                      "emg_lowpass_hz", "joints", "body_mass_kg", "contact_force", "contact_joint",
                      "contact_column", "contact_quantity", "contact_time", "contact_time_column", "foot_off_s"})
    requires = frozenset({"motion"})
    needs_opensim = True
    entry_paths = ("model", "motion")

    def entry(self, table: dict, files: dict[str, Path], where: str) -> dict:
        from problems.opensim.contact import add_joint_data
        from problems.opensim.problem import OsimSource

        out = OsimSource.make(files["model"], files["motion"], table.get("lowpass_hz"), table.get("start_s"),
                              table.get("end_s"), table.get("min_control"), files.get("external_loads"),
                              files.get("actuators"), table.get("physiology", False), table.get("frame_step")).as_dict()
        add_joint_data(out, where, table.get("joints"), table.get("body_mass_kg"), files.get("contact_force"),
                       table.get("contact_joint"), table.get("contact_column"),
                       table.get("contact_quantity", "resultant"), table.get("contact_time", "s"),
                       table.get("contact_time_column"), table.get("foot_off_s"))
        return out

    def problem(self, name: str, entry: dict):
        from problems.opensim.problem import OsimProblem, OsimSource

        return OsimProblem(name, OsimSource.from_dict(entry))

    def changed_since(self, entry: dict) -> str | None:
        from problems.opensim.problem import BUILDER_VERSION, OsimSource

        fields = {k: v for k, v in entry.items() if k not in ("digest", "external_loads_data")}
        now = OsimSource.make(**fields)
        if now.digest == entry.get("digest"):
            return None
        fields_now = {k: v for k, v in now.__dict__.items() if k != "digest"}  # an earlier builder: same files
        if any(type(now).digest_of(fields_now, v) == entry.get("digest") for v in range(1, BUILDER_VERSION)):
            return None
        return "changed"

    def joint_loads(self, files: dict, name: str):
        from problems.opensim.loads import loads_of

        return loads_of(files, name)


class NativeModel:
    """A model of the suite's own format (``.json``) and a motion (:mod:`problems.files.native_problem`)."""

    kind = "native"
    description = "a model of this suite's own format (.json) and its motion: our equations build the frames"
    suffixes = (".json",)
    keys = frozenset({"motion", "lowpass_hz", "start_s", "end_s", "emg", "emg_map", "emg_c3d_frame_at_t0",
                      "emg_bandpass_hz", "emg_lowpass_hz"})
    requires = frozenset({"motion"})
    needs_opensim = False
    entry_paths = ("model", "motion")

    def entry(self, table: dict, files: dict[str, Path], where: str) -> dict:
        from problems.files.native_problem import NativeSource

        return NativeSource.make(files["model"], files["motion"], table.get("lowpass_hz"), table.get("start_s"),
                                 table.get("end_s")).as_dict()

    def problem(self, name: str, entry: dict):
        from problems.files.native_problem import NativeSource, native_problem

        return native_problem(name, NativeSource(**entry))

    def changed_since(self, entry: dict) -> str | None:
        from problems.files.native_problem import NativeSource

        now = NativeSource.make(**{k: v for k, v in entry.items() if k not in ("kind", "digest")})
        return None if now.digest == entry.get("digest") else "changed"

    def joint_loads(self, files: dict, name: str):
        from problems.arm.loads import ArmJointLoads

        problem = self.problem(name, data_free(files[name]))
        return ArmJointLoads(problem.model, problem.motion, problem.declared_actuators, 1.0)


_SOURCES: dict[str, ProblemSource] = {}


def register_source(source: ProblemSource) -> ProblemSource:
    """Add a source (its ``kind`` new, or the same object again; no other source may read its suffixes)."""
    for attr in ("kind", "description", "suffixes", "keys", "requires", "needs_opensim", "entry_paths", "entry",
                 "problem", "changed_since", "joint_loads"):
        if not hasattr(source, attr):
            raise TypeError(f"{source!r} is not a ProblemSource: it has no '{attr}' (see problems.registry)")
    _ensure_sources()
    old = _SOURCES.get(source.kind)
    if old is not None and old is not source:
        if type(old) is type(source):  # the same class again (a worker importing the plugin anew)
            return old
        raise ValueError(f"a problem source of kind '{source.kind}' is already registered")
    for other in _SOURCES.values():
        taken = {s.lower() for s in other.suffixes} & {s.lower() for s in source.suffixes}
        if other is not source and taken:
            raise ValueError(f"problem source '{source.kind}': the model suffix(es) {', '.join(sorted(taken))} "
                             f"are source '{other.kind}''s")
    _SOURCES[source.kind] = source
    return source


def _ensure_sources() -> None:
    if not _SOURCES:
        from problems.files.frame_file import FrameFile

        for source in (OsimFiles(), NativeModel(), FrameFile()):
            _SOURCES[source.kind] = source


def sources() -> dict[str, ProblemSource]:
    _ensure_sources()
    return dict(_SOURCES)


def source_of(entry: dict) -> ProblemSource:
    """The source of an entry (by its ``kind``); an unknown kind is a UsageError naming the registered ones."""
    kind = entry.get("kind") or DEFAULT_KIND
    _ensure_sources()
    if kind not in _SOURCES:
        raise UsageError(f"a problem from files of kind '{kind}', which no registered source reads "
                         f"(registered: {', '.join(_SOURCES)}; a plugin's source needs its --plugin)")
    return _SOURCES[kind]


def source_for_model(model: Path, where: str) -> ProblemSource:
    """The source that reads a problem file's ``model``, by its suffix."""
    _ensure_sources()
    suffix = Path(model).suffix.lower()
    for source in _SOURCES.values():
        if suffix in {s.lower() for s in source.suffixes}:
            return source
    known = ", ".join(f"{s} ({src.kind})" for src in _SOURCES.values() for s in src.suffixes)
    raise UsageError(f"{where}: model {Path(model).name}: no problem source reads '{suffix or 'no suffix'}' files "
                     f"(known: {known})")


def data_free(entry: dict) -> dict:
    """An entry without what its rows are scored against (EMG, joints, a measured contact force: not part of
    what its source makes) and without its kind."""
    from problems.opensim.contact import DATA_KEYS

    return {k: v for k, v in entry.items() if k not in (*DATA_KEYS, "kind")}
