"""``bench report DIR --rescore``: every metric recomputed from the runs stored in DIR.

Each stored case's run (``bench.harness.runs``) is restored, its rebuilt frames checked against the
run's checksum, and scored again by today's metrics with the settings the run was made with
(the manifest's, and the case's own overrides); its file is then replaced whole (as a run
writes it), so an interrupted rescore leaves every case either as it was or rescored.  Rows
without a stored run (skipped, failed or timed-out cases; runs made with ``--no-stresses``;
stores from before runs were kept) keep their rows, and the count of each is printed.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from bench.harness import output
from bench.harness.cases import Case, case_problem, validate_case
from bench.harness.runs import RunNotRestorable, restore
from bench.harness.scoring import score
from bench.harness.store import DAMAGE, RUN_KEY, Store, file_metadata, warn
from problems.emg import emg_of
from problems.errors import UsageError
from problems.registry import changed_since, joint_loads_of
from solvers.registry import get_method

#: Row entries that are not metrics: kept from the stored row.
KEPT = ("settings_fingerprint", "wall_s", "timing", "worker")


@dataclass
class Rescored:
    rescored: list[str] = field(default_factory=list)
    without_run: list[str] = field(default_factory=list)
    refused: dict[str, str] = field(default_factory=dict)

    def describe(self) -> str:
        text = f"rescored {len(self.rescored)} case(s)"
        if self.without_run:
            text += f"; {len(self.without_run)} without a stored run kept their rows"
        if self.refused:
            text += f"; {len(self.refused)} refused (named above)"
        return text


def rescore(out: Path, progress: bool = False) -> Rescored:
    """Rescore every case stored in ``out`` (locked while it runs); see the module's docstring.
    ``progress``: a progress bar on stderr."""
    out = Path(out)
    store = Store(out)
    if not store.files():
        raise UsageError(f"{out}: no results store to rescore ({store.dir} has no case files)")
    store.check_runs_format()
    man = output.read_manifest(out, required=True)
    from bench.harness.settings import Settings

    if not isinstance(man.get("settings"), dict):
        raise UsageError(f"{out / 'manifest.json'} has no settings: the runs cannot be rescored with the "
                         "settings they were made with")
    base = Settings.from_dict(man["settings"])  # read_manifest has checked them
    for path in store.files():  # the manifest's settings and each case's own, checked as `--set` checks them
        try:
            validate_case(Case.parse(store.read_row(path)["case_id"]), base)
        except UsageError as exc:
            raise UsageError(f"{out / 'manifest.json'}: {exc}; nothing rescored") from None
    done = Rescored()
    problems: dict = {}
    changed: dict = {}  # per problem from files: why its files are not the run's (None: they are)
    with output.locked(out):
        for path in tqdm(store.files(), desc="rescoring", unit="case", disable=not progress, file=sys.stderr):
            row = store.read_row(path)
            meta = file_metadata(path)
            if RUN_KEY not in meta:
                done.without_run.append(row.get("case_id", path.name))
                continue
            case = Case.parse(row["case_id"])
            settings = case.settings(base)
            entry = settings.problem_files.get(case.problem)
            if entry is not None and case.problem not in changed:
                changed[case.problem] = changed_since(case.problem, entry)
            if entry is not None and changed[case.problem]:
                reason = f"problem '{case.problem}': {changed[case.problem]}; rerun it instead"
                warn(f"{case.id}: not rescored ({reason}); its row is kept")
                done.refused[case.id] = reason
                continue
            try:
                table = store.read_table(path).to_pandas()
                run = restore(table, meta[RUN_KEY], case_problem(case, settings, problems))
            except (RunNotRestorable, UsageError, KeyError, *DAMAGE) as exc:
                warn(f"{case.id}: not rescored ({type(exc).__name__}: {exc}); its row is kept")
                done.refused[case.id] = str(exc)
                continue
            tol = get_method(case.solver).tolerances(case.backend, settings)
            model = man.get("models", {}).get(case.problem, {})
            dofs = run.faced.dofs or tuple(model.get("dofs") or man.get("dofs") or ())
            muscles = tuple(model.get("muscles") or man.get("muscles") or ())
            try:
                emg = emg_of(settings.problem_files, case.problem)
                loads = joint_loads_of(case.problem, case.settings(settings).section("problem"),
                                       settings.problem_files)
            except UsageError as exc:  # e.g. its EMG file moved since the run
                warn(f"{case.id}: not rescored ({exc}); its row is kept")
                done.refused[case.id] = str(exc)
                continue
            new_row, frames = score(case, run, settings.active_threshold_Ncm2, dofs, tol, emg, muscles, loads)
            new_row.update({k: row[k] for k in row if k in KEPT or k.startswith("param_")})
            kept = [c for c in table.columns
                    if c.startswith(("stress_", "activation_", "run:")) and c != "activation_max"]
            frames = pd.concat([frames, table[kept]], axis=1)
            store.write(case, new_row, frames, meta[RUN_KEY])
            done.rescored.append(case.id)
    return done
