"""The one registry of problem sources: where a problem from files comes from, mirroring
:mod:`solvers.registry` for methods.

A problem from files is an *entry* (a plain dict, what ``Settings.problem_files`` holds by problem
name and a run's manifest keeps): its source's fields, its ``kind`` and a content ``digest``.  A
:class:`ProblemSource` says everything about one kind:

- ``kind``, ``description``, the model-file ``suffixes`` a problem file's ``model`` routes to it, the
  problem-file ``keys`` it takes beside ``name`` and ``model`` (:mod:`problems.problem_file`), and the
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
:func:`register` or listed in a plugin module's ``SOURCES`` (``--plugin``: its case workers and Dask workers
load it too)."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

from problems.errors import UsageError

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
    """A model of the suite's own format (``.json``) and a motion (:mod:`problems.native_problem`)."""

    kind = "native"
    description = "a model of this suite's own format (.json) and its motion: our equations build the frames"
    suffixes = (".json",)
    keys = frozenset({"motion", "lowpass_hz", "start_s", "end_s", "emg", "emg_map", "emg_c3d_frame_at_t0",
                      "emg_bandpass_hz", "emg_lowpass_hz"})
    requires = frozenset({"motion"})
    needs_opensim = False
    entry_paths = ("model", "motion")

    def entry(self, table: dict, files: dict[str, Path], where: str) -> dict:
        from problems.native_problem import NativeSource

        return NativeSource.make(files["model"], files["motion"], table.get("lowpass_hz"), table.get("start_s"),
                                 table.get("end_s")).as_dict()

    def problem(self, name: str, entry: dict):
        from problems.native_problem import NativeSource, native_problem

        return native_problem(name, NativeSource(**entry))

    def changed_since(self, entry: dict) -> str | None:
        from problems.native_problem import NativeSource

        now = NativeSource.make(**{k: v for k, v in entry.items() if k not in ("kind", "digest")})
        return None if now.digest == entry.get("digest") else "changed"

    def joint_loads(self, files: dict, name: str):
        from problems.arm.loads import ArmJointLoads

        problem = self.problem(name, data_free(files[name]))
        return ArmJointLoads(problem.model, problem.motion, problem.declared_actuators, 1.0)


_SOURCES: dict[str, ProblemSource] = {}


def register(source: ProblemSource) -> ProblemSource:
    """Add a source (its ``kind`` new, or the same object again; no other source may read its suffixes)."""
    for attr in ("kind", "suffixes", "keys", "entry", "problem", "changed_since"):
        if not hasattr(source, attr):
            raise TypeError(f"{source!r} is not a ProblemSource: it has no '{attr}' (see problems.sources)")
    _ensure()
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


def _ensure() -> None:
    if not _SOURCES:
        from problems.frame_file import FrameFile

        for source in (OsimFiles(), NativeModel(), FrameFile()):
            _SOURCES[source.kind] = source


def sources() -> dict[str, ProblemSource]:
    _ensure()
    return dict(_SOURCES)


def source_of(entry: dict) -> ProblemSource:
    """The source of an entry (by its ``kind``); an unknown kind is a UsageError naming the registered ones."""
    kind = entry.get("kind") or DEFAULT_KIND
    _ensure()
    if kind not in _SOURCES:
        raise UsageError(f"a problem from files of kind '{kind}', which no registered source reads "
                         f"(registered: {', '.join(_SOURCES)}; a plugin's source needs its --plugin)")
    return _SOURCES[kind]


def source_for_model(model: Path, where: str) -> ProblemSource:
    """The source that reads a problem file's ``model``, by its suffix."""
    _ensure()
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
