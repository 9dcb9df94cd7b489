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
from problems.arm.problem import Problem  # noqa: F401  (re-exported: it was defined here)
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
        from problems.opensim.problem import OsimProblem, OsimSource

        check_problem_settings(name, params, files, dt_s)
        from problems.opensim.contact import DATA_KEYS

        entry = {k: v for k, v in files[name].items() if k not in DATA_KEYS}  # scored against, not in the frames
        if entry.get("kind") == "native":
            from problems.native_problem import NativeSource, native_problem

            return native_problem(name, NativeSource(**entry))
        return OsimProblem(name, OsimSource.from_dict(entry))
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
    if entry is not None and entry.get("kind") != "native":
        from problems.opensim.loads import loads_of

        return loads_of(files, name)
    from problems.arm.loads import ArmJointLoads

    if entry is None and name not in PROBLEMS:
        return None
    problem = get_problem(name, params=params if entry is None else None, files=files)
    return ArmJointLoads(problem.model, problem.motion, problem.declared_actuators,
                         dict(problem.params).get("strength_scale", 1.0))


def changed_since(name: str, entry: dict) -> str | None:
    """Why the files of a problem from files are not the ones a stored run was made from (None: they
    are): its source made again from the files as they are now gives another content digest (a model
    whose muscles were reordered or signs flipped in place, at the same path), under this frame builder's
    version or any earlier one (a run stored before the builder changed is of the same files), or cannot
    be made."""
    from problems.opensim.contact import DATA_KEYS

    fields = {k: v for k, v in entry.items() if k not in (*DATA_KEYS, "kind", "digest", "external_loads_data")}
    try:
        if entry.get("kind") == "native":
            from problems.native_problem import NativeSource

            now = NativeSource.make(**fields)
        else:
            from problems.opensim.problem import OsimSource

            now = OsimSource.make(**fields)
    except (UsageError, TypeError) as exc:
        return f"its files cannot be read as they were ({exc})"
    same = now.digest == entry.get("digest")
    if not same and entry.get("kind") != "native":  # made by an earlier frame builder: same files, other version
        from problems.opensim.problem import BUILDER_VERSION

        fields_now = {k: v for k, v in now.__dict__.items() if k != "digest"}
        same = any(type(now).digest_of(fields_now, v) == entry.get("digest") for v in range(1, BUILDER_VERSION))
    if not same:
        files = ", ".join(str(v) for k, v in fields.items() if k in ("model", "motion", "external_loads", "actuators")
                          and v)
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


def file_problems(args) -> dict:
    """``{name: source}`` of the problems a command line gives from files: ``--osim M.osim
    --motion ik.mot [...]`` and/or ``--problem-file P.toml ...`` (:mod:`problems.problem_file`);
    empty without either.  The files are checked here, before anything runs."""
    from pathlib import Path

    from problems import problem_file

    out: dict = {}
    for path in getattr(args, "problem_file", None) or []:
        for name, source in problem_file.read(path, reserved=tuple(PROBLEMS)).items():
            if name in out:
                raise UsageError(f"{path}: problem name '{name}' is already taken")
            out[name] = source
    if not getattr(args, "osim", None):
        if getattr(args, "motion", None):
            raise UsageError("--motion needs --osim M.osim (the model it moves)")
        return out
    if not args.motion:
        raise UsageError("--osim needs --motion ik.mot (coordinates from inverse kinematics)")
    from problems.opensim.problem import OsimSource

    name = args.name or Path(args.osim).stem
    problem_file.check_name(name, f"--osim {args.osim} (--name)", tuple(PROBLEMS))
    if name in out:
        raise UsageError(f"--osim {args.osim}: problem name '{name}' is already taken (give --name)")
    source = OsimSource.make(args.osim, args.motion, args.lowpass_hz, args.start, args.end, args.min_control,
                             args.external_loads, args.actuators, args.physiology,
                             getattr(args, "frame_step", None))
    out[name] = source.as_dict()
    emg, emg_map = getattr(args, "emg", None), getattr(args, "emg_map", None)
    if (emg is None) != (emg_map is None):
        raise UsageError("--emg FILE.sto and --emg-map MAP.toml go together (the map says which muscles each "
                         "channel stands for)")
    if emg is not None:
        from problems.emg import EmgSource

        out[name]["emg"] = EmgSource.make(emg, emg_map, getattr(args, "emg_c3d_frame_at_t0", None)).as_dict()
    from problems.opensim.contact import add_joint_data

    joints = getattr(args, "joints", None)
    add_joint_data(out[name], f"--osim {args.osim}", joints.split(",") if joints else None,
                   getattr(args, "body_mass", None), getattr(args, "contact_force", None),
                   getattr(args, "contact_joint", None), getattr(args, "contact_column", None),
                   getattr(args, "contact_quantity", None) or "resultant", getattr(args, "contact_time", None) or "s",
                   None, getattr(args, "foot_off", None))
    return out


def add_selector(parser, required: bool = False, help_default: str = "every problem", with_files: bool = True) -> None:
    """``--problem NAME [NAME ...]`` (``--problems`` is the same option) on a subcommand."""
    parser.add_argument("--problem", "--problems", dest="problem", nargs="+", metavar="NAME",
                        required=required,
                        help=f"problem(s) by name (see `python -m bench list`; default: {help_default})")
    if not with_files:
        return
    g = parser.add_argument_group("problems from OpenSim files (need OpenSim)")
    g.add_argument("--problem-file", nargs="+", metavar="P.toml",
                   help="problems declared in TOML files (schema: problems/problem_file.py, README)")
    g.add_argument("--osim", metavar="M.osim", help="an OpenSim model (with --motion)")
    g.add_argument("--motion", metavar="IK.mot", help="its coordinates over time (.mot/.sto, e.g. from IK)")
    g.add_argument("--lowpass-hz", type=float, metavar="F",
                   help="low-pass the coordinates at F Hz as OpenSim's tools do (default: no filter)")
    g.add_argument("--start", type=float, metavar="S", help="first time of the window, s (default: the motion's)")
    g.add_argument("--end", type=float, metavar="E", help="last time of the window, s (default: the motion's)")
    g.add_argument("--external-loads", metavar="GRF.xml",
                   help="an OpenSim ExternalLoads file (e.g. ground reactions; its data file as OpenSim finds it)")
    g.add_argument("--actuators", metavar="RESERVES.xml",
                   help="an OpenSim ForceSet of Coordinate/Point/TorqueActuators (a pipeline's reserves)")
    g.add_argument("--physiology", action="store_true",
                   help="muscle physiology on: bounds from the muscles' force-length-velocity curves (rigid tendon)")
    g.add_argument("--min-control", type=float, metavar="A",
                   help="every muscle's minimum activation (default: the model's; 0 lets pinv run)")
    g.add_argument("--frame-step", type=int, metavar="K",
                   help="frames at every K-th sample of the window (SO's step_interval; default 1: every sample)")
    g.add_argument("--name", help="the problem's name in results (default: the model file's stem)")
    g.add_argument("--emg", metavar="EMG.sto",
                   help="measured muscle activity (envelopes, one column per channel): every method scored against "
                        "it (with --emg-map)")
    g.add_argument("--emg-map", metavar="MAP.toml", help="which muscles each EMG channel stands for "
                                                       "(channel = [\"muscle\", ...])")
    g.add_argument("--emg-c3d-frame-at-t0", type=int, metavar="FRAME",
                   help="raw EMG in a .c3d (--emg trial.c3d): the c3d frame at the motion's t = 0")
    g.add_argument("--joints", metavar="J1,J2", help="the joints whose reaction loads every row reports "
                                                     "(default: every joint of the model)")
    g.add_argument("--body-mass", type=float, metavar="KG", help="the body mass BW is of (default: the model's total)")
    g.add_argument("--contact-force", metavar="FORCE.csv",
                   help="a measured joint contact force (.csv with a header row, or .sto): every row scored "
                        "against it (with --contact-joint and --contact-column)")
    g.add_argument("--contact-joint", metavar="JOINT", help="the joint whose reaction on its child it is")
    g.add_argument("--contact-column", metavar="COLUMN", help="the file's column of that force (N)")
    g.add_argument("--contact-quantity", choices=("resultant", "fx", "fy", "fz"),
                   help="resultant (default) or one component in the child's frame")
    g.add_argument("--contact-time", choices=("s", "percent"),
                   help="the file's first column: s on the motion's clock (default) or percent of the motion's "
                        "time range")
    g.add_argument("--foot-off", type=float, metavar="S", help="the stance foot's foot-off time, s (figures)")
