"""Problems declared in a TOML file (``--problem-file P.toml``; a sweep spec's
``[sweep] problem_files``): OpenSim models and motions with their loads, actuators, window and
filter, in one schema::

    [[problem]]                          # one table per problem
    name = "gait"                        # default: the model file's stem
    model = "subject01.osim"             # paths are relative to this file
    motion = "subject01_walk_IK.mot"     # coordinates (.mot/.sto), degrees or radians; a path may start
                                         # with ${REDUNDANCY_BENCH_SHARED} (problems/files/shared_data.py)
    lowpass_hz = 6.0                     # default: no filter (OpenSim's default)
    start_s = 0.6                        # default: the motion's own window
    end_s = 1.8
    external_loads = "subject01_walk_grf.xml"        # an OpenSim ExternalLoads file
    actuators = "gait10dof_Reserve_Actuators.xml"    # an OpenSim ForceSet of reserves
    min_control = 0.0                    # default: each muscle's own
    physiology = false                   # default false: bounds from min/max control only
    frame_step = 10                      # frames at every 10th sample (SO's step_interval); default 1
    emg = "emg.sto"                      # measured activity, one envelope column per channel, and
    emg_map = "emg_map.toml"             # the muscles each channel stands for (both or neither)
    emg_c3d_frame_at_t0 = 618            # raw EMG in a .c3d (emg = "trial.c3d"): the c3d frame at the motion's
    emg_bandpass_hz = [20.0, 400.0]      # t = 0, and the envelope's filters (band-pass, rectification, low-pass;
    emg_lowpass_hz = 6.0                 # these are the defaults; problems/emg.py)
    joints = ["walker_knee_l"]           # the joints every row reports loads at (default: every joint)
    body_mass_kg = 75.0                  # BW = this x 9.81 N (default: the model's total mass)
    contact_force = "eTibia.csv"         # a measured joint contact force (.csv with a header row, or .sto)
    contact_joint = "walker_knee_l"      # the joint whose reaction (on its child) it is compared with
    contact_column = "F_total_N"         # the file's column of it (N)
    contact_quantity = "resultant"       # or fx, fy, fz: one component in the child's frame
    contact_time = "percent"             # the time column: s on the motion's clock (default) or percent of
    contact_time_column = "pct"          # the motion's time range; default column: the file's first
    foot_off_s = 0.716                   # the stance foot's foot-off (figures: stance | swing); default: where
                                         # the measured side's plate falls below 20 N

Every key but ``model`` and ``motion`` is optional; a key outside this list is refused naming it.
The ``model``'s suffix says which problem source reads it (:mod:`problems.registry`), and each takes its own
keys: ``.osim`` every key above; ``.json``, a model of the suite's own data format (like
``problems/data/arm30.json``; :mod:`problems.files.native_problem`: every method and mode runs on it), ``name``,
``model``, ``motion``, ``lowpass_hz``, ``start_s``, ``end_s`` and the ``emg`` keys; ``.npz``, frame problems
as ``bench export --frames`` writes them (:mod:`problems.files.frame_file`: the methods on a problem's own frames
run on it), ``name``, ``model``, ``start_s`` and ``end_s``, no motion.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from problems.errors import UsageError
from problems.files.shared_data import expand
from problems.registry import source_for_model, sources

KEYS = {"name": str, "model": str, "motion": str, "lowpass_hz": (int, float), "start_s": (int, float),
        "end_s": (int, float), "external_loads": str, "actuators": str, "min_control": (int, float),
        "physiology": bool, "emg": str, "emg_map": str, "frame_step": int, "joints": list,
        "body_mass_kg": (int, float), "contact_force": str, "contact_joint": str, "contact_column": str,
        "contact_quantity": str, "contact_time": str, "contact_time_column": str, "foot_off_s": (int, float),
        "emg_c3d_frame_at_t0": int, "emg_bandpass_hz": list, "emg_lowpass_hz": (int, float)}
PATH_KEYS = ("model", "motion", "external_loads", "actuators", "emg", "emg_map", "contact_force")


def read(path: Path | str, skip_absent: bool = False, reserved=()) -> dict[str, dict]:
    """``{name: source as dict}`` of the problems a file declares (files checked, paths made
    absolute relative to the file).  ``skip_absent``: a problem whose model or motion file is
    not there is left out, with a note on stderr (reference data that may not be present).
    ``reserved``: names a file problem may not take (the registry's built-in problems)."""
    import sys

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no such problem file")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: not valid TOML ({exc})") from None
    if set(doc) != {"problem"}:
        raise UsageError(f"{path}: a problem file holds [[problem]] tables only (found: {', '.join(doc) or 'nothing'})")
    tables = doc["problem"] if isinstance(doc["problem"], list) else [doc["problem"]]
    out: dict[str, dict] = {}
    if not tables:
        raise UsageError(f"{path}: no [[problem]] table")
    for k, table in enumerate(tables, start=1):
        where = f"{path} [[problem]] {k}"
        if not isinstance(table, dict):
            raise UsageError(f"{where}: a problem is a [[problem]] table of keys, got {type(table).__name__} "
                             f"{table!r}")
        known = [*KEYS, *sorted({k for s in sources().values() for k in s.keys} - set(KEYS))]
        unknown = set(table) - set(known)
        if unknown:
            raise UsageError(f"{where}: unknown key(s) {', '.join(sorted(unknown))} (valid: {', '.join(known)})")
        if not isinstance(table.get("model"), str):
            raise UsageError(f"{where}: 'model' is required (a path)")
        for key, value in table.items():
            if key not in KEYS:
                continue  # a key of a plugin's source: its source checks it
            kind = KEYS[key]
            if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
                raise UsageError(f"{where}: '{key}' has the wrong type ({type(value).__name__})")
        files = {key: (path.parent / expand(table[key])) for key in PATH_KEYS if key in table}
        name = table.get("name") or Path(table["model"]).stem
        absent = [str(f) for f in files.values() if not f.exists()]
        if skip_absent and absent:
            print(f"note: {where}: problem '{name}' left out ({absent[0]} is not there)", file=sys.stderr)
            continue
        check_name(name, where, reserved)
        if name in out:
            raise UsageError(f"{where}: problem name '{name}' repeats")
        source = source_for_model(files["model"], where)  # the model's suffix says which source reads it
        other = sorted(set(table) - {"name", "model"} - set(source.keys))
        if other:
            raise UsageError(f"{where}: {', '.join(other)} do not apply to a {files['model'].suffix} model "
                             f"({source.kind}: {source.description}; it takes {', '.join(sorted(source.keys))})")
        needed = sorted(set(source.requires) - set(table))
        if needed:
            raise UsageError(f"{where}: '{needed[0]}' is required (for a {files['model'].suffix} model)")
        out[name] = source.entry(table, files, where)
        if ("emg" in files) != ("emg_map" in files):
            raise UsageError(f"{where}: 'emg' and 'emg_map' go together (the map says which muscles each channel "
                             "stands for)")
        if "emg" in files:
            from problems.emg import EmgSource

            try:
                out[name]["emg"] = EmgSource.make(files["emg"], files["emg_map"], table.get("emg_c3d_frame_at_t0"),
                                                  table.get("emg_bandpass_hz"), table.get("emg_lowpass_hz")).as_dict()
            except UsageError as exc:
                raise UsageError(f"{where}: {exc}") from None
    return out


def check_name(name: str, where: str, reserved=()) -> None:
    """A file problem's name: plain, and not one of ``reserved`` (the built-in problems' names)."""
    if name in reserved:
        raise UsageError(f"{where}: problem name '{name}' is a built-in problem's; give it another name")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise UsageError(f"{where}: a problem name is letters, digits, '_', '.' or '-', got '{name}'")
