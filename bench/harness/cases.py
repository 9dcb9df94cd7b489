"""Benchmark cases: (problem, method, backend, mode, parameters), their ids, the case list
of ``bench all`` (as data), and running one case through the Method contract."""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from problems.errors import UsageError
from problems.protocol import ACTUATORS_IN_MODEL, CAPABILITIES, EQUATIONS, MODEL_FRAMES, lacking
from solvers.method import Run
from solvers.registry import check_case, get_method

#: Characters a value in a case id stands in for (the id's own separators, and the escape).
_ESCAPES = (("%", "%25"), ("&", "%26"), ("=", "%3D"))


def _fmt(value) -> str:
    text = json.dumps(value, sort_keys=True, default=str) if isinstance(value, (dict, list)) else str(value)
    for char, code in _ESCAPES:
        text = text.replace(char, code)
    return text


def _unfmt(text: str) -> str:
    for char, code in reversed(_ESCAPES):
        text = text.replace(code, char)
    return text


@dataclass(frozen=True)
class Case:
    problem: str
    solver: str  # the method's name
    backend: str
    mode: str
    params: tuple = field(default=())  # sorted (dotted setting key, value) overrides

    @classmethod
    def make(cls, problem: str, solver: str, backend: str, mode: str, params: dict | None = None) -> "Case":
        return cls(problem, solver, backend, mode, tuple(sorted((params or {}).items())))

    @property
    def id(self) -> str:
        """``problem/method[backend]/mode`` plus ``?key=value&...`` for every override."""
        base = f"{self.problem}/{self.solver}[{self.backend}]/{self.mode}"
        return base + ("?" + "&".join(f"{k}={_fmt(v)}" for k, v in self.params) if self.params else "")

    @classmethod
    def parse(cls, case_id: str) -> "Case":
        """The case of an id (``problem/method[backend]/mode?key=value&...``)."""
        m = re.fullmatch(r"([^/]+)/([^/\[]+)\[([^\]]+)\]/([^?]+)(?:\?(.*))?", case_id)
        if not m:
            raise UsageError(f"not a case id: '{case_id}'")
        problem, solver, backend, mode, query = m.groups()
        params = {}
        for item in query.split("&") if query else []:
            key, _, text = item.partition("=")
            text = _unfmt(text)
            try:
                params[key] = json.loads(text)
            except json.JSONDecodeError:
                params[key] = text
        return cls.make(problem, solver, backend, mode, params)

    @property
    def slug(self) -> str:
        """A file name for the case: readable head, hash of the whole id."""
        from bench.harness.store import slug_digest

        return f"{self.problem}__{self.solver}__{self.backend}__{self.mode}__{slug_digest(self.id)}"

    def settings(self, base):
        """The harness's settings (:class:`bench.harness.settings.Settings`) with this case's overrides."""
        return base.with_overrides(dict(self.params))

    def fingerprint(self, base) -> str:
        """Hash of every setting that changes this case's answer (the method says which), so
        that a stored result made under other settings is not taken for this case."""
        method = get_method(self.solver)
        settings = self.settings(base)
        used = method.parameters(self.backend, self.mode, settings)
        used = {**used, "problem": settings.section("problem")}  # the problem's own settings, for every method
        source = settings.problem_files.get(self.problem)
        if source is not None:  # a problem from OpenSim files: its files' content and settings
            used["problem_file"] = source
        return hashlib.sha1(json.dumps(used, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Entry:
    """One line of the case list: a method's backend in some modes (``quick_modes`` in the CI
    subset), on every problem or only on ``problems``."""

    method: str
    backend: str
    modes: tuple[str, ...]
    quick_modes: tuple[str, ...] = ()
    problems: tuple[str, ...] | None = None


def all_cases(problems: list[str], quick: bool, table: list[Entry]) -> list[Case]:
    """Expand a case list (``bench all``'s: ``bench.studies.sweep.bench_all_table``; ``quick``: the CI
    subset); an entry whose backend is not installed here is kept: its rows say what to install."""
    cases = []
    for prob in problems:
        for e in table:
            if e.problems is not None and prob not in e.problems:
                continue
            if e.backend not in get_method(e.method).backends:
                continue
            for mode in (e.quick_modes if quick else e.modes):
                cases.append(Case(prob, e.method, e.backend, mode))
    return cases


#: Settings of the harness itself (how a case runs or is scored), valid with any method.
HARNESS_KEYS = ("case_time_limit_s", "active_threshold_Ncm2", "problem")


def validate_case(case: Case, base) -> None:
    """Every mistake in a case that can be found without running it (unknown method, backend,
    mode or setting; a setting the method refuses), as a :class:`UsageError` naming the case."""
    method = check_case(case.solver, case.backend, case.mode)
    from problems.registry import check_problem_settings

    try:
        settings = case.settings(base)  # each section checks its own values
        check_problem_settings(case.problem, settings.section("problem"), settings.problem_files)
    except UsageError as exc:
        raise UsageError(f"{case.id}: {exc}") from None
    used = method.parameters(case.backend, case.mode, base)
    for key, _ in case.params:
        section = key.split(".")[0]
        if section not in HARNESS_KEYS and section not in used:
            raise UsageError(f"{case.id}: setting '{key}' does not change what {case.solver} "
                             f"({case.mode}) computes; it reads: {', '.join(used) or 'no settings'}")
    check = getattr(method, "check", None)
    if check is None or getattr(method, "unavailable", lambda _backend: None)(case.backend):
        return  # (a backend not installed here: its row says so, skipped)
    try:
        check(case.backend, case.mode, settings)
    except UsageError as exc:
        raise UsageError(f"{case.id}: {exc}") from None
    except (ValueError, TypeError) as exc:  # a constructor's own check of a setting
        raise UsageError(f"{case.id}: {exc}") from None


def case_problem(case: Case, settings, problems: dict):
    """The case's Problem under its own settings (``case.settings(base)``), built once per
    problem and settings (or files) and kept in ``problems``."""
    from problems.registry import get_problem

    params, files = settings.section("problem"), settings.problem_files
    key = (case.problem, json.dumps(files[case.problem], sort_keys=True) if case.problem in files
           else json.dumps(params, sort_keys=True, default=str))
    if key not in problems:
        problems[key] = get_problem(case.problem, params=params, files=files)
    return problems[key]


def skip_reason(method, problem, case: Case) -> str | None:
    """Why ``case`` does not run on ``problem``, or None: the one rule of every skip, one kind of row.

    In this order: the problem lacks what the mode and backend require (``method.requires``, and what the
    mode's kind adds: our equations outside the method's ``file_modes``, the model's own frames with its
    declared actuators in it outside its ``frame_modes``), which no installation changes; the backend cannot run
    on this machine (``method.unavailable``: what to install); the method's own check of the problem's data
    (``method.skip``)."""
    # (a registered object need not subclass solvers.method.BaseMethod: its defaults where it says nothing)
    frame_modes = getattr(method, "frame_modes", ())
    file_modes = getattr(method, "file_modes", frame_modes)
    needs = set(getattr(method, "requires", lambda _mode, _backend: frozenset())(case.mode, case.backend))
    if case.mode not in file_modes:
        needs.add(EQUATIONS)
    if case.mode not in frame_modes:
        needs |= {MODEL_FRAMES, ACTUATORS_IN_MODEL}
    missing = lacking(problem, needs)
    if missing:
        reason = (f"{case.solver}[{case.backend}] in mode {case.mode} needs "
                  f"{'; and '.join(CAPABILITIES.get(c, c) for c in missing)}, which problem {case.problem} "
                  f"({problem.description}) does not offer")
        if EQUATIONS in missing:
            reason += f" (modes of {case.solver} without our equations: {', '.join(file_modes) or 'none'})"
        elif not set(missing) - {MODEL_FRAMES, ACTUATORS_IN_MODEL}:
            reason += f" (modes of {case.solver} on the frames alone: {', '.join(frame_modes) or 'none'})"
        return reason
    why = getattr(method, "unavailable", lambda _backend: None)(case.backend)
    if why:
        return f"{case.solver}[{case.backend}]: {why}"
    return getattr(method, "skip", lambda *_: None)(problem, case.backend, case.mode)


def why_not(problem, solver: str, backend: str, mode: str = "open_loop") -> str | None:
    """:func:`skip_reason` for a method called outside a case (the speed checks' own calls of OpenSim SO)."""
    return skip_reason(check_case(solver, backend, mode), problem, Case(problem.name, solver, backend, mode))


def run_case(case: Case, settings, problems: dict, workdir: Path) -> tuple[Run | None, str | None]:
    """Run one case: (Run, None), or (None, reason) when it is skipped (:func:`skip_reason`).  ``problems``
    caches Problem objects (and so their desired frames) between cases."""
    method = check_case(case.solver, case.backend, case.mode)
    settings = case.settings(settings)
    problem = case_problem(case, settings, problems)
    reason = skip_reason(method, problem, case)
    if reason:
        return None, reason
    from dataclasses import replace

    from bench.harness.runs import plan

    run = method.run(problem, case.backend, case.mode, settings, workdir)
    return replace(run, rebuildable=plan(run, problem)), None  # what the stored run can leave out


def make_solver(name: str, backend: str | None = None, settings=None, **overrides):
    """A fresh per-frame solver object, as a case of method ``name`` builds it (for benchmarks
    and tests that call solvers directly): the harness's settings (default: each section's own
    defaults), with ``overrides`` by their names in the method's own sections (pinv's ``Z``,
    ``xi_Ncm2``) or at the top (``reserve_weight``)."""
    from dataclasses import fields, is_dataclass

    from bench.harness.settings import Settings
    from solvers.method import PerFrameMethod
    from solvers.registry import UnknownSolverError, check_case, get_method

    method = get_method(name)
    if not isinstance(method, PerFrameMethod):
        raise UnknownSolverError(f"{name} is not a per-frame solver (modes: {', '.join(method.modes)})")
    backend = backend or next(iter(method.backends))
    check_case(name, backend, method.modes[0])
    settings = Settings() if settings is None else settings
    if overrides:
        owner = {}
        for section in method.settings_sections:
            value = getattr(settings, section, None)
            if is_dataclass(value):
                owner.update({f.name: section for f in fields(value)})
        settings = settings.with_overrides({(f"{owner[k]}.{k}" if k in owner else k): v for k, v in overrides.items()})
    return method.make(backend, settings)
