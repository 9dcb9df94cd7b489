"""The run's manifest (what it says of the machine: :mod:`bench.harness.provenance`), its output folder, and
OpenSim-readable result files per case."""

from __future__ import annotations

import fcntl
import json
import os
import sys
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

import numpy as np

from bench.harness.provenance import manifest
from problems.errors import UsageError


def write_manifest(out: Path, data: dict) -> None:
    path = out / "manifest.json"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    os.replace(tmp, path)


def record_command(out: Path, wall_s: float) -> None:
    """The finished command's wall time (cases, compiles, report and plots: what a user waits) and the size of
    what the run folder holds, into its manifest: the records the docs' run figures are generated from."""
    out = Path(out)
    man = read_manifest(out)
    sizes = {"cases": 0, "opensim": 0, "other": 0}
    for path in out.rglob("*"):
        if path.is_file() and not path.is_symlink():
            top = path.relative_to(out).parts[0]
            sizes[top if top in ("cases", "opensim") else "other"] += path.stat().st_size
    man["command_wall_s"] = round(float(wall_s), 1)
    man["output_bytes"] = {**sizes, "total": sum(sizes.values())}
    write_manifest(out, man)


def read_manifest(out: Path, required: bool = False) -> dict:
    """The run's manifest; a missing one is {} (or an error when ``required``), a damaged one
    is an error naming the file."""
    path = Path(out) / "manifest.json"
    if not path.exists():
        if required:
            raise UsageError(f"{path}: not found")
        return {}
    data = read_json_object(path, f"{path} is damaged", "delete it or rerun without --resume")
    check_manifest_shape(path, data)
    check_manifest_settings(path, data)
    return data


#: The manifest's entries that readers use, and the JSON type each must have.
MANIFEST_SHAPE = {"cases": list, "dofs": list, "muscles": list, "models": dict, "pcsa_cm2": dict,
                  "settings": dict, "history": list, "packages": dict, "compile_s": dict, "output_bytes": dict}


def check_manifest_shape(path: Path, data: dict) -> None:
    """Each entry a reader uses has its type (a list of names, a table of a problem's names, ...);
    anything else is a UsageError naming the file and the entry (a manifest is input like any file)."""
    for key, kind in MANIFEST_SHAPE.items():
        if key in data and not isinstance(data[key], kind):
            raise RefusedSettings(f"{path}: entry '{key}' is {type(data[key]).__name__}, expected "
                                  f"{'a list' if kind is list else 'a table'} (damaged or not of this suite?)")
    for key in ("cases", "dofs", "muscles"):
        if key in data and not all(isinstance(v, str) for v in data[key]):
            raise RefusedSettings(f"{path}: entry '{key}' holds something other than names")
    for name, model in (data.get("models") or {}).items():
        if not isinstance(model, dict) or not all(isinstance(model.get(k, []), list) for k in ("dofs", "muscles")):
            raise RefusedSettings(f"{path}: entry 'models' / '{name}' is not a table of its dofs and muscles")
    pcsa = data.get("pcsa_cm2") or {}
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pcsa.values()):
        raise RefusedSettings(f"{path}: entry 'pcsa_cm2' holds something other than numbers")


#: What each entry of a run folder must be, where it exists.
RUN_FOLDER_ENTRIES = {"manifest.json": "file", "summary.csv": "file", "frames.csv": "file", "report.md": "file",
                      "details.md": "file", "emg.csv": "file", "cases": "folder", "sto": "folder", "opensim": "folder"}


def check_run_folder(out: Path) -> None:
    """Refuse, in one line naming the entry, a run folder whose entries are of the wrong kind (summary.csv
    a folder, cases a file): found before anything runs, so that no case's result is lost at the end."""
    out = Path(out)
    for folder in (out, out / "cases", out / "sto"):  # a run folder holds no links: nothing is written through one
        if folder.is_dir() and not folder.is_symlink():
            for entry in folder.iterdir():
                if entry.is_symlink() and entry != out / "opensim":  # opensim/: cases refuse it themselves
                    raise UsageError(f"{entry}: a link (to {os.path.realpath(entry)}) in a run folder; the suite "
                                     "writes nothing through one: remove it, or give another --out")
    for name, kind in RUN_FOLDER_ENTRIES.items():
        path = out / name
        if not (path.exists() or path.is_symlink()):
            continue
        if path.is_symlink() and name != "opensim":
            raise UsageError(f"{path}: a link in a run folder; the suite writes nothing through one")
        if (kind == "file" and not path.is_file()) or (kind == "folder" and not path.is_dir()):
            found = "a broken link" if not path.exists() else ("a folder" if path.is_dir() else "a file")
            raise UsageError(f"{path}: expected a {kind}, found {found}; move it away (a run folder's entries "
                             "are the suite's)")


class RefusedSettings(UsageError):
    """A run folder's manifest holds settings that this suite refuses (never only a warning)."""


def check_manifest_settings(path: Path, data: dict) -> None:
    """A run folder may come from someone else: its settings are checked as ``--set`` checks a value
    (bench.harness.settings, the one schema) before anything reads them; a refused or unknown one is
    a UsageError naming the file and the key.  Nothing is built or opened by the check."""
    settings = data.get("settings")
    if settings is None:
        return
    if not isinstance(settings, dict):
        raise RefusedSettings(f"{path}: 'settings' is {type(settings).__name__}, expected a table of settings")
    from bench.harness.settings import Settings

    try:
        Settings.from_dict(settings)
    except UsageError as exc:
        hint = ("; a plugin's settings section? give its --plugin" if "unknown setting" in str(exc) else "")
        raise RefusedSettings(f"{path}: its settings are refused ({exc}{hint})") from None


def read_json_object(path: Path, what: str, hint: str = "") -> dict:
    """A JSON object from ``path``; anything else is a UsageError starting with ``what``."""
    try:
        data = json.loads(Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UsageError(f"{what}: not valid JSON ({exc}){'; ' + hint if hint else ''}") from None
    except RecursionError:
        raise UsageError(f"{what}: nested too deep to be a file of this suite{'; ' + hint if hint else ''}") from None
    except IsADirectoryError:
        raise UsageError(f"{what}: a folder, not a file{'; ' + hint if hint else ''}") from None
    if not isinstance(data, dict):
        raise UsageError(f"{what}: expected a JSON object, got {type(data).__name__}")
    return data


def resumed_manifest(out: Path, new: dict) -> dict:
    """On ``--resume``: the original run's date, command and commit stay; this run is
    appended to ``history``."""
    old = read_manifest(out)
    if not old:
        return new
    entry = {k: new.get(k) for k in ("date", "command", "git_commit")}
    history = list(old.get("history") or [{k: old.get(k) for k in ("date", "command", "git_commit")}])
    merged = {**new, **{k: old[k] for k in ("date", "command", "git_commit") if k in old}}
    merged["history"] = history + [{**entry, "resumed": True}]
    return merged


RESULTS_ROOT = Path("results")


def default_out_dir(root: Path = RESULTS_ROOT) -> Path:
    """A new folder ``results/<date-time>`` (``-2``, ``-3``, ... if that name is taken), created
    here so that two runs started in the same second do not share it."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    root.mkdir(parents=True, exist_ok=True)
    for k in range(1, 1000):
        path = root / (stamp if k == 1 else f"{stamp}-{k}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise UsageError(f"{root}: cannot find a free folder name for {stamp}")


def latest_out_dir(root: Path = RESULTS_ROOT) -> Path:
    """The newest run folder under ``root`` (what ``--resume`` without ``--out`` resumes)."""
    runs = sorted((p for p in root.glob("2*") if (p / "manifest.json").exists()),
                  key=lambda p: (p / "manifest.json").stat().st_mtime) if root.exists() else []
    if not runs:
        raise UsageError(f"--resume without --out: no earlier run under {root}/ to resume; "
                         "give --out DIR")
    return runs[-1]


def prepare_out(out: str | Path | None, resume: bool) -> Path:
    """The output folder for a run: ``--out`` (created if needed; a file or an unwritable
    place is an error naming it), the latest run (``--resume`` alone) or a new one."""
    if out is None:
        if resume:
            path = latest_out_dir()
            print(f"resuming {path}", file=sys.stderr)
            return path
        return default_out_dir()
    if not str(out).strip():
        raise UsageError("--out '': give a folder name (the current folder is never used as a run folder)")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {path}: is a file, not a folder")
    if resume and not is_run_folder(path):
        raise UsageError(f"--resume --out {path}: nothing to resume there "
                         f"({'no such folder' if not path.exists() else 'no manifest.json: not a run of this suite'}); "
                         "drop --resume to start a run there")
    if path.is_dir() and not is_run_folder(path) and any(p.name != ".lock" for p in path.iterdir()):
        raise UsageError(f"--out {path}: holds files and is not a run folder of this suite (no manifest.json); "
                         "give a new or empty folder (nothing in it is deleted or overwritten)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {path}: cannot create it ({exc.strerror or exc})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise UsageError(f"--out {path}: not writable")
    return path


def check_writable(folder: Path, what: str) -> None:
    """A UsageError naming ``folder`` unless a file can be made in it (permissions, a read-only
    or immutable folder), before a command writes anything there."""
    probe = Path(folder) / f".write-test-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"{folder}: cannot write there ({exc.strerror or exc}); {what}") from None


def is_run_folder(path: Path) -> bool:
    """Whether ``path`` is a folder this suite wrote (it holds the manifest a run writes first)."""
    return (Path(path) / "manifest.json").is_file()


def mark_run_folder(out: Path, settings: dict | None = None) -> None:
    """Write a manifest into a folder a command other than a case run fills (paper, studies,
    scale), so that a later ``--out`` on it is known to be this suite's."""
    if not is_run_folder(out):
        write_manifest(out, manifest(settings or {}, sys.argv))


@contextmanager
def locked(out: Path):
    """Hold ``OUT/.lock`` for a run: a second run on the same folder refuses in one line."""
    path = Path(out) / ".lock"
    try:
        fh = open(path, "a+")
    except OSError as exc:
        raise UsageError(f"{path}: cannot open the lock file ({exc.strerror or exc})") from None
    held = False
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            raise UsageError(f"{out} is in use by another run ({holder}); wait for it to finish "
                             "or choose another --out") from None
        try:  # the file may have been removed by the run that held it just before: then it is not the lock
            same = os.fstat(fh.fileno()).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            raise UsageError(f"{out} was in use by another run that just finished; run again")
        held = True
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}")
        fh.flush()
        yield
    finally:
        if held:  # a finished run leaves no lock file behind (removed while still holding it)
            path.unlink(missing_ok=True)
        fh.close()


def write_forces(path: Path, frames, muscles: list[str], pcsa_cm2: dict, actuators: list[str], name: str) -> None:
    """Muscle forces (N) and actuator values (N m, N) per certified frame, as OpenSim's Static Optimization
    writes them: a ``time`` column, then one column per actuator of the model under its own name (the
    frames' ``actuator_<name>_<unit>`` columns without the unit)."""
    from problems.opensim.io import write_storage

    def muscle_force(m: str) -> np.ndarray:  # a MocoInverse or CMC row's passive part too (its joint loads have it)
        force = frames[f"stress_{m}_Ncm2"].to_numpy(dtype=float) * float(pcsa_cm2[m])
        passive = f"passive_force_{m}_N"
        return force + frames[passive].to_numpy(dtype=float) if passive in frames else force

    forces = np.column_stack([muscle_force(m) for m in muscles]
                             + [frames[c].to_numpy(dtype=float) for c in actuators]) if muscles else None
    names = list(muscles) + [c[len("actuator_"):].rsplit("_", 1)[0] for c in actuators]
    keep = np.isfinite(forces).all(axis=1)
    t = frames["t_s"].to_numpy(dtype=float)[keep]
    write_storage(path, t, names, forces[keep], name=name)


def write_reaction_loads(path: Path, frames, bodies: dict, name: str) -> bool:
    """A row's joint reactions in the layout of OpenSim's ``_JointReaction_ReactionLoads.sto`` (on the child, in
    the child: per joint ``<joint>_on_<body>_in_<body>_`` fx fy fz mx my mz px py pz), over its frames with
    reactions; ``bodies``: each joint's child body (the row's ``joint_loads``).  False when it has none."""
    from problems.opensim.io import write_storage

    labels, cols = [], []
    for joint, body in bodies.items():
        for comp, unit in (("fx", "N"), ("fy", "N"), ("fz", "N"), ("mx", "Nm"), ("my", "Nm"), ("mz", "Nm"),
                           ("px", "m"), ("py", "m"), ("pz", "m")):
            col = f"jr_{joint}_{comp}_{unit}"
            if col not in frames:
                return False
            labels.append(f"{joint}_on_{body}_in_{body}_{comp}")
            cols.append(col)
    if not cols:
        return False
    data = frames[cols].to_numpy(dtype=float)
    keep = np.isfinite(data).all(axis=1)
    if not keep.any():
        return False
    write_storage(path, frames["t_s"].to_numpy(dtype=float)[keep], labels, data[keep], name=name)
    return True


def write_sto(out: Path, case, frames, pcsa_cm2: dict | None = None, bodies: dict | None = None) -> list[Path]:
    """A case's stresses, activations and actuator forces (.sto) and, where it has a trajectory,
    its coordinates (.mot, degrees) under ``out/sto/``, from its per-frame table in the store,
    so that the OpenSim GUI can show a result beside the exported model
    (``python -m bench export --model-out``); with ``pcsa_cm2`` (each muscle's, the manifest's) also
    ``<stem>_force.sto``: OpenSim's ``StaticOptimization_force.sto`` layout, every muscle's force in N
    (stress x PCSA) and every actuator's value (N m or N) under the model's own names, over the
    certified frames, for OpenSim's JointReaction analysis (its ``forces_file``) or the GUI; with ``bodies``
    (each joint's child body) and the row's joint loads, ``<stem>_JointReaction_ReactionLoads.sto``."""
    from problems.opensim.io import write_motion, write_storage

    folder = out / "sto"
    folder.mkdir(exist_ok=True)
    stem = "_".join((case.problem, case.solver, case.backend, case.mode))
    if case.params:
        stem += "_" + case.slug.rsplit("__", 1)[-1]
    t = frames["t_s"].to_numpy()
    muscles = [c[len("stress_"):-len("_Ncm2")] for c in frames.columns
               if c.startswith("stress_") and c.endswith("_Ncm2")]
    actuators = [c for c in frames.columns if c.startswith("actuator_") and not c.startswith("actuator_max_")]
    tables = [("stress_Ncm2", muscles, [f"stress_{m}_Ncm2" for m in muscles]),
              ("activation", muscles, [f"activation_{m}" for m in muscles])]
    if actuators:
        tables.append(("actuator_force", [c[len("actuator_"):] for c in actuators], actuators))
    written = []
    for name, labels, cols in tables:
        if not labels:
            continue
        path = folder / f"{stem}_{name}.sto"
        data = np.nan_to_num(frames[cols].to_numpy(dtype=float), nan=0.0)
        write_storage(path, t, labels, data, name=f"{stem} {name}")
        written.append(path)
    if pcsa_cm2 is not None and muscles and all(m in pcsa_cm2 for m in muscles):
        path = folder / f"{stem}_force.sto"
        write_forces(path, frames, muscles, pcsa_cm2, actuators, f"{stem}: Static Optimization forces layout")
        written.append(path)
    path = folder / f"{stem}_JointReaction_ReactionLoads.sto"
    if bodies and write_reaction_loads(path, frames, bodies, f"{stem}: Joint Reaction Loads (on child, in child)"):
        written.append(path)
    dofs = [c[len("q_"):-len("_rad")] for c in frames.columns if c.startswith("q_") and c.endswith("_rad")]
    q = frames[[f"q_{d}_rad" for d in dofs]].to_numpy(dtype=float)
    if dofs and np.isfinite(q).any():
        path = folder / f"{stem}_coordinates.mot"
        write_motion(path, t, np.nan_to_num(q), dofs)
        written.append(path)
    record_derived(out, written)
    return written


def case_workdir(out: Path, case) -> Path:
    """A case's own folder for the files its method writes (OpenSim's setup files, model, motion and
    results): ``out/opensim/<slug>``, keyed like its case file, so that two cases never share one
    (two cases that differ only in a setting had, and on two workers wrote the same files at once)."""
    return Path(out) / "opensim" / case.slug


def inside_out(out: Path, path: Path) -> bool:
    """Whether ``path`` is in the run folder ``out`` with no link on the way (a link may point anywhere:
    the suite writes, moves and deletes nothing outside ``--out``)."""
    out, path = Path(out), Path(path)
    try:
        rel = path.relative_to(out)
    except ValueError:
        return False
    here = out
    for part in rel.parts:
        here = here / part
        if here.is_symlink():
            return False
    return True


#: The derived files this suite wrote into a run folder (sto/, emg.csv, opensim/*.tar.xz, plots, report),
#: relative to it: a new run into the folder deletes them with the case files that made them.
DERIVED_RECORD = ".derived-files.json"


def record_derived(out: Path, paths) -> None:
    """Add ``paths`` (files this suite just wrote in ``out``) to the folder's record of derived files."""
    out = Path(out)
    record = out / DERIVED_RECORD
    known = _derived(out)
    for p in paths:
        try:
            rel = Path(p).absolute().relative_to(out.absolute()).as_posix()
        except ValueError:
            continue
        if rel not in known:
            known.append(rel)
    tmp = record.with_name(f".{record.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(known, indent=0) + "\n")
    os.replace(tmp, record)


def _derived(out: Path) -> list[str]:
    try:
        data = json.loads((Path(out) / DERIVED_RECORD).read_text())
    except (OSError, ValueError):
        return []
    return [p for p in data if isinstance(p, str)] if isinstance(data, list) else []


def _derived_name(rel: str) -> bool:
    """Whether a path (relative to a run folder) has the shape of a file a run derives: sto/*.sto or .mot,
    emg.csv, opensim/*.tar.xz, a plot (*.png, *.pdf) at the top; never a run's own entries."""
    parts = Path(rel).parts
    if len(parts) == 1:
        return parts[0] == "emg.csv" or parts[0].endswith((".png", ".pdf"))
    if len(parts) == 2 and parts[0] == "sto":
        return parts[1].endswith((".sto", ".mot"))
    return len(parts) == 2 and parts[0] == "opensim" and parts[1].endswith(".tar.xz")


def clear_derived(out: Path) -> list[Path]:
    """Delete the derived files an earlier run wrote here (only regular files in ``out`` reached without
    a link: a name in the record that is now a folder, a link or the user's is left alone); returns them."""
    out = Path(out)
    gone = []
    for rel in _derived(out):
        path = out / rel
        if (".." in Path(rel).parts or not _derived_name(rel) or not inside_out(out, path) or not path.is_file()):
            continue  # the record may come with a folder someone sent: only names a run derives are deleted
        path.unlink()
        gone.append(path)
    (out / DERIVED_RECORD).unlink(missing_ok=True)
    return gone


def archive_opensim(out: Path, cases) -> list[Path]:
    """The OpenSim work folder of each of ``cases`` (this run's: setup files, the model and motion given
    to OpenSim, and everything OpenSim wrote) packed into ``<folder>.tar.xz`` and the folder removed: the
    same files at a tenth of the size.  Nothing else is touched: not another run's folder, nor a folder
    behind a link (``out/opensim`` a link to a big disk: what is there is the user's)."""
    import shutil
    import tarfile

    packed = []
    for case in cases:
        folder = case_workdir(out, case)
        if not folder.is_dir() or not inside_out(out, folder):
            continue
        target = folder.with_name(folder.name + ".tar.xz")
        tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
        # xz's preset 1: a fifth larger than its default 6 and five times faster (a CMC case's files:
        # 1.1 s against 5.5 s), at the end of every run that ran OpenSim
        with tarfile.open(tmp, "w:xz", preset=1) as tar:
            tar.add(folder, arcname=folder.name)
        os.replace(tmp, target)
        shutil.rmtree(folder)
        packed.append(target)
    if packed:
        record_derived(out, packed)
    return packed
