"""The command line's problem options, shared by its subcommands: ``--problem NAME [NAME ...]`` and the
options that declare problems from files (``--problem-file``, ``--osim``/``--motion`` with their window,
filter, loads, actuators, EMG and joint data), and the problems they give (``problems.registry`` and
``problems.registry`` make them; this module only reads the command line)."""

from __future__ import annotations

from problems.errors import UsageError
from problems.registry import PROBLEMS


def file_problems(args) -> dict:
    """``{name: source}`` of the problems a command line gives from files: ``--osim M.osim
    --motion ik.mot [...]`` and/or ``--problem-file P.toml ...`` (:mod:`problems.files.problem_file`);
    empty without either.  The files are checked here, before anything runs."""
    from pathlib import Path

    from problems.files import problem_file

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
                   help="problems declared in TOML files (schema: problems/files/problem_file.py, README)")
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
