"""The harness's settings: one typed :class:`Settings`, one dataclass per section, each default
stated once, in the section's own class.  The harness's own sections are ``tracking``
(``solvers.trajectory.tracking.TrackingSettings``) and ``problem``
(``problems.arm.variants.ProblemSettings``), beside a few top-level values; every other section is
a method's: each registered method declares its own (``Method.sections``: ``pinv``, ``criterion``,
``collocation``, ``opensim``, ``joint_load``, and a plugin's), and :class:`Settings` holds one of each,
so that a plugin's section works with ``--set``, in sweeps and in case ids like the suite's.

A case may override any entry by a dotted key (``pinv.Z``, ``collocation.intervals``,
``reserve_weight``); :meth:`Settings.with_overrides` checks the key and the section checks the
value; the overrides are part of the case id (``bench.harness.cases``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from functools import lru_cache
from typing import Any, get_type_hints

from problems.arm.model_data import load_model_data
from problems.arm.variants import ProblemSettings
from problems.errors import UsageError
from problems.schema import range_of, within
from solvers.trajectory.tracking import TrackingSettings


def method_sections() -> dict[str, type]:
    """Every registered method's settings sections (name -> dataclass; ``solvers.registry``)."""
    from solvers.registry import settings_sections

    return settings_sections()


def _default_sections() -> dict:
    return {name: cls() for name, cls in method_sections().items()}


def set_by_method(section) -> tuple[str, ...]:
    """A section's entries that its method and backend set (``SET_BY_METHOD``; the collocation's p and
    scheme): not settings a case can override."""
    return tuple(getattr(type(section), "SET_BY_METHOD", ()))


@lru_cache(maxsize=1)
def _default_threshold() -> float:
    """1 % of the built-in model's maximum isometric stress (N/cm²), read from the model's data."""
    return 0.01 * load_model_data().max_stress_Ncm2


class SettingError(UsageError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


_KINDS = {float: "a finite number", int: "an integer", bool: "true or false", str: "a string", dict: "a table"}


def check_type(key: str, value, annotation):
    """``value`` as the type a setting declares (``float``, ``int``, ``bool``, ``str``, ``dict``, or
    one of them ``| None``): an int where a float is declared becomes a float; anything else that
    does not fit (a bool for a number, 1.5 for an int, NaN or inf, a string for a number) is a
    SettingError naming the key, the value and what was wanted."""
    options = [a for a in getattr(annotation, "__args__", (annotation,))]
    if value is None and type(None) in options:
        return None
    for kind in options:
        if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                if math.isfinite(value):
                    return float(value)
            except OverflowError:  # an integer beyond any float (10**400 parses as one in JSON and TOML)
                raise SettingError(f"setting '{key}' = {str(value)[:20]}...: beyond any finite number") from None
        elif kind is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        elif kind in (bool, str, dict) and isinstance(value, kind):
            return value
        elif kind not in _KINDS and kind is not type(None):
            return value  # a type this check does not know: the section's own check decides
    wanted = " or ".join(_KINDS.get(k, "none") if k is not type(None) else "none" for k in options)
    raise SettingError(f"setting '{key}' = {value!r}: expected {wanted}")


def _field(cls, name: str):
    return next(f for f in fields(cls) if f.name == name)


def check_range(key: str, value, f) -> None:
    """The range the field declares (problems.schema), as a SettingError naming the key."""
    rng = range_of(f)
    if rng is not None:
        try:
            rng.check(key, value)
        except ValueError as exc:
            raise SettingError(str(exc)) from None


def check_problem_files(value) -> None:
    """``problem_files``: problem name -> the table of its source (what --osim/--motion and problem files
    make; a manifest holds the same); anything else is a SettingError."""
    if not isinstance(value, Mapping):
        raise SettingError(f"setting 'problem_files' = {value!r}: expected a table of problem name -> its files "
                           "(set by --osim/--motion or --problem-file, not by --set)")
    for name, entry in value.items():
        if not isinstance(name, str) or not isinstance(entry, Mapping) or not all(isinstance(k, str) for k in entry):
            raise SettingError(f"setting 'problem_files': entry {name!r} = {entry!r}: expected a table of its "
                               "source's fields")
        from problems.registry import source_of

        try:
            source = source_of(entry)  # its kind names a registered source
        except UsageError as exc:
            raise SettingError(f"setting 'problem_files': problem {name!r}: {exc}") from None
        for k in getattr(source, "entry_paths", ("model", "motion")):
            if not isinstance(entry.get(k), str):
                raise SettingError(f"setting 'problem_files': problem {name!r} has no {k} path (got {entry.get(k)!r})")


@dataclass(frozen=True, eq=False)
class Settings:
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    #: the problem itself (problems.arm.variants): load, speed, noise, strength; part of every case id
    problem: ProblemSettings = field(default_factory=ProblemSettings)
    #: a muscle is active when its stress is this far above its lower bound (N/cm²)
    active_threshold_Ncm2: float = field(default_factory=_default_threshold, metadata=within(0.0, 1e4))
    #: acceleration reserves for the QP solvers (cost w r^2; relaxes the problem); None: none
    reserve_weight: float | None = field(default=None, metadata=within(0.0, 1e15, low_open=True))
    case_time_limit_s: float = field(default=300.0, metadata=within(
        0.0, 1e7, low_open=True, why="a case's timer; 1e7 s is 116 days"))
    #: problems from OpenSim (or our) files, by name (problems.opensim.problem.OsimSource as dicts):
    #: set by --osim/--motion and problem files; a case's fingerprint covers the files' content
    problem_files: Mapping[str, dict] = field(default_factory=dict)
    #: the methods' own sections by name (each registered method's ``sections``), read as attributes
    #: (``settings.pinv``); one missing here (a plugin registered after these were made) is its default
    method_sections: Mapping[str, Any] = field(default_factory=_default_sections)

    def __post_init__(self) -> None:
        for name, positive in (("active_threshold_Ncm2", False), ("case_time_limit_s", True)):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
                    or not (value > 0 if positive else value >= 0)):
                raise SettingError(f"{name} must be a finite number {'>' if positive else '>='} 0, got {value!r}")
        w = self.reserve_weight
        if w is not None and (isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w)
                              or not w > 0):
            raise SettingError(f"reserve_weight must be a finite number > 0 (or none), got {w!r}")

    def __eq__(self, other) -> bool:
        """Equal when every setting is (a method's section missing from one, registered after it was made, is
        its default there)."""
        return isinstance(other, Settings) and self.to_dict() == other.to_dict()

    __hash__ = None  # mutable mappings inside: no hash, as the dataclass's own eq gave

    def __getattr__(self, name: str):
        """A method's section (``settings.pinv``); only called where no field has the name."""
        own = self.__dict__.get("method_sections")
        if own is None or name.startswith("__"):
            raise AttributeError(name)
        if name in own:
            return own[name]
        cls = method_sections().get(name)
        if cls is None:
            raise AttributeError(f"no settings section '{name}' (sections: {', '.join(self.names())})")
        return cls()

    @staticmethod
    def _own_fields() -> list[str]:
        return [f.name for f in fields(Settings) if f.name != "method_sections"]

    def names(self) -> list[str]:
        """Every top-level name: the harness's own fields, then each method's section."""
        return self._own_fields() + [n for n in {**method_sections(), **self.method_sections} if n not in
                                     self._own_fields()]

    def section(self, name: str, without: tuple[str, ...] = ()):
        """A section as a plain dict (or a top-level value as it is), for case fingerprints."""
        value = getattr(self, name)
        if is_dataclass(value):
            return {k: v for k, v in asdict(value).items() if k not in without}
        return value

    def to_dict(self) -> dict:
        """Every setting as plain data (the manifest's ``settings``)."""
        return {name: self.section(name) for name in self.names()}

    def with_overrides(self, params: Mapping) -> "Settings":
        """These settings with dotted-key overrides applied; an unknown key is an error naming the
        valid ones at its level, a bad value the section's own error."""
        out = self
        for key, value in params.items():
            head, _, rest = key.partition(".")
            names = self.names()
            if head not in names:
                raise SettingError(f"unknown setting '{key}' (valid: {', '.join(names)})")
            current = getattr(out, head)
            if not rest:
                if is_dataclass(current):
                    raise SettingError(f"'{key}' is a section; set one of its entries ({head}.<name>)")
                if head == "problem_files":
                    check_problem_files(value)
                else:
                    value = check_type(key, value, get_type_hints(Settings)[head])
                    check_range(key, value, _field(Settings, head))
                out = replace(out, **{head: value})
                continue
            if not is_dataclass(current):
                sections = [n for n in names if is_dataclass(getattr(self, n))]
                raise SettingError(f"unknown setting '{key}' ('{head}' is not a section; sections: "
                                   f"{', '.join(sections)})")
            entries = [f.name for f in fields(current) if f.name not in set_by_method(current)]
            if rest not in entries:
                raise SettingError(f"unknown setting '{key}' (valid here: {', '.join(entries)})")
            value = check_type(key, value, get_type_hints(type(current))[rest])
            check_range(key, value, _field(type(current), rest))
            try:
                changed = replace(current, **{rest: value})
            except (TypeError, ValueError) as exc:
                if isinstance(exc, UsageError):
                    raise
                raise SettingError(f"setting '{key}' = {value!r}: {exc}") from None
            if head in self._own_fields():
                out = replace(out, **{head: changed})
            else:
                out = replace(out, method_sections={**out.method_sections, head: changed})
        return out

    @classmethod
    def from_dict(cls, data: Mapping) -> "Settings":
        """Settings from :meth:`to_dict`'s form (a run's manifest)."""
        flat = {}
        base = cls()
        for key, value in data.items():
            if isinstance(value, dict) and key != "problem_files":
                section = getattr(base, key, None) if key in base.names() else None
                fixed = set_by_method(section) if section is not None else ()
                flat.update({f"{key}.{k}": v for k, v in value.items() if k not in fixed})
            else:
                flat[key] = value
        return base.with_overrides(flat)


def default_settings() -> Settings:
    return Settings()
