"""Named problems: a model, a desired motion and any declared actuators (``salute``,
``salute_loaded``, ...), and the one problem selector the command line shares
(``--problem NAME [NAME ...]``).

``bench all`` runs the problems marked ``default``; the others run when named."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from problems.actuators import Actuator, reserves
from problems.arm.equations import load_model
from problems.arm.motions import MOTIONS, Motion, salute_loaded
from problems.arm.problem import Problem
from problems.arm.variants import DEFAULTS, vary_motion
from problems.errors import UsageError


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
        from problems.sources import data_free, source_of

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
        from problems.sources import source_of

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
    from problems.sources import data_free, source_of

    try:
        source = source_of(entry)
        why = source.changed_since({**data_free(entry), "digest": entry.get("digest")})
    except (UsageError, TypeError, KeyError) as exc:
        return f"its files cannot be read as they were ({exc})"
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
    if problem is not None and problem.model is None:  # from OpenSim files: its frames say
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
