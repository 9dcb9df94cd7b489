"""The harness's settings: one typed :class:`Settings`, one dataclass per section, each default
stated once, in the section's own class (``solvers.trajectory.tracking.TrackingSettings``,
``solvers.kernels.pinv.PinvSettings``, ``solvers.trajectory.collocation.CollocationSettings``,
``solvers.opensim.common.OpenSimSettings``, ``solvers.static_methods.CriterionSettings``,
``solvers.joint_load.JointLoadSettings``,
``problems.arm.variants.ProblemSettings``).

A case may override any entry by a dotted key (``pinv.Z``, ``collocation.intervals``,
``reserve_weight``); :meth:`Settings.with_overrides` checks the key and the section checks the
value; the overrides are part of the case id (``bench.harness.cases``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from functools import lru_cache
from typing import get_type_hints

from problems.arm.model_data import load_model_data
from problems.arm.variants import ProblemSettings
from problems.errors import UsageError
from problems.schema import range_of, within
from solvers.joint_load import JointLoadSettings
from solvers.kernels.pinv import PinvSettings
from solvers.opensim.common import OpenSimSettings
from solvers.static_methods import CriterionSettings
from solvers.trajectory.collocation import CollocationSettings
from solvers.trajectory.tracking import TrackingSettings

#: Section entries the method and backend set (not settings a case can override).
FIXED = {"collocation": ("p", "scheme")}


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
        for k in ("model", "motion"):
            if not isinstance(entry.get(k), str):
                raise SettingError(f"setting 'problem_files': problem {name!r} has no {k} path (got {entry.get(k)!r})")


@dataclass(frozen=True)
class Settings:
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    pinv: PinvSettings = field(default_factory=PinvSettings)
    criterion: CriterionSettings = field(default_factory=CriterionSettings)  # nlp_p's exponent
    #: the problem itself (problems.arm.variants): load, speed, noise, strength; part of every case id
    problem: ProblemSettings = field(default_factory=ProblemSettings)
    collocation: CollocationSettings = field(default_factory=CollocationSettings)
    opensim: OpenSimSettings = field(default_factory=OpenSimSettings)
    joint_load: JointLoadSettings = field(default_factory=JointLoadSettings)  # qp_joint_load's term
    #: a muscle is active when its stress is this far above its lower bound (N/cm²)
    active_threshold_Ncm2: float = field(default_factory=_default_threshold, metadata=within(0.0, 1e4))
    #: acceleration reserves for the QP solvers (cost w r^2; relaxes the problem); None: none
    reserve_weight: float | None = field(default=None, metadata=within(0.0, 1e15, low_open=True))
    case_time_limit_s: float = field(default=300.0, metadata=within(
        0.0, 1e7, low_open=True, why="a case's timer; 1e7 s is 116 days"))
    #: problems from OpenSim (or our) files, by name (problems.opensim.problem.OsimSource as dicts):
    #: set by --osim/--motion and problem files; a case's fingerprint covers the files' content
    problem_files: Mapping[str, dict] = field(default_factory=dict)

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

    def section(self, name: str, without: tuple[str, ...] = ()):
        """A section as a plain dict (or a top-level value as it is), for case fingerprints."""
        value = getattr(self, name)
        if is_dataclass(value):
            return {k: v for k, v in asdict(value).items() if k not in without}
        return value

    def to_dict(self) -> dict:
        """Every setting as plain data (the manifest's ``settings``)."""
        return {f.name: self.section(f.name) for f in fields(self)}

    def with_overrides(self, params: Mapping) -> "Settings":
        """These settings with dotted-key overrides applied; an unknown key is an error naming the
        valid ones at its level, a bad value the section's own error."""
        out = self
        for key, value in params.items():
            head, _, rest = key.partition(".")
            names = [f.name for f in fields(self)]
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
                sections = [f.name for f in fields(self) if is_dataclass(getattr(self, f.name))]
                raise SettingError(f"unknown setting '{key}' ('{head}' is not a section; sections: "
                                   f"{', '.join(sections)})")
            entries = [f.name for f in fields(current) if f.name not in FIXED.get(head, ())]
            if rest not in entries:
                raise SettingError(f"unknown setting '{key}' (valid here: {', '.join(entries)})")
            value = check_type(key, value, get_type_hints(type(current))[rest])
            check_range(key, value, _field(type(current), rest))
            try:
                out = replace(out, **{head: replace(current, **{rest: value})})
            except (TypeError, ValueError) as exc:
                if isinstance(exc, UsageError):
                    raise
                raise SettingError(f"setting '{key}' = {value!r}: {exc}") from None
        return out

    @classmethod
    def from_dict(cls, data: Mapping) -> "Settings":
        """Settings from :meth:`to_dict`'s form (a run's manifest)."""
        flat = {}
        for key, value in data.items():
            if isinstance(value, dict) and key != "problem_files":
                flat.update({f"{key}.{k}": v for k, v in value.items() if k not in FIXED.get(key, ())})
            else:
                flat[key] = value
        return cls().with_overrides(flat)


def default_settings() -> Settings:
    return Settings()
