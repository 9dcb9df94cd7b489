"""``python -m bench studies``: the studies that test the note's claims, each a sweep spec in
``bench/studies/``, run on the sweep engine, then read: every number in a study's
``reading.md`` is computed here from its results (nothing typed in).

* ``p_criterion``: does p = 2 predict the active muscles that other exponents give?
* ``pinv_departure``: where does the note's method depart from the exact optimum (load, speed,
  noise, strength), and on which frames?
* ``z_and_xi``: how the answer depends on Z and xi, with the conditioning of A_s A_s^T.
* ``emg_criterion``: which criterion (p, physiology, SO) agrees best with measured EMG on walk3d?
* ``knee_contact``: which criterion predicts the in-vivo knee contact force best (Grand Challenge patient 5)?
* performance profiles (Dolan-More) of time and cost over the departure study's cases.

Each study writes ``OUT/<study>/`` (the sweep's results store, ``summary.csv``, plots) and
``OUT/<study>/reading.md``; ``OUT/README.md`` lists them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

from bench.studies.readings import departure, emg, knee, p_criterion, z_and_xi
from bench.studies.readings.common import case_stresses, performance_profiles

if TYPE_CHECKING:  # for the hints: the modules import the settings where they use them
    from bench.harness.cases import Case
    from bench.harness.settings import Settings

#: The committed results (``python -m bench studies --update-committed``).
COMMITTED = Path("results/studies")


@dataclass(frozen=True)
class Study:
    """One study: its question, its cases (the sweep spec ``bench/studies/<name>.toml``), its reading of the
    results (every number computed from the store) and its verdict (what did not run to a result).

    ``read(out, summary, settings)`` gives the reading's lines; ``profiles``: the summary's columns whose values
    make a point of its performance profiles (``param_`` prefixes; None: no profiles), over cost ``cost``."""

    name: str
    question: str
    read: Callable[[Path, pd.DataFrame, Settings], list[str]]
    profiles: tuple[str, ...] | None = None
    cost: str | None = "cost_p2"

    def cases(self, settings: Settings, problems: list[str] | None = None) -> tuple[Settings, list[Case]]:
        """The settings with the spec's problem files, and the cases (``problems``: only these of its problems)."""
        from bench.studies.sweep import expand, load_spec, spec_path, spec_problem_files

        path = spec_path(self.name)
        spec = load_spec(path)
        settings = settings.with_overrides({"problem_files": spec_problem_files(spec, path, problems)})
        return settings, expand(spec, settings, problems)

    def run(self, out: Path, engine, settings: Settings, problems: list[str] | None = None) -> pd.DataFrame:
        """Run its cases into the store at ``out`` (on ``engine``), draw the spec's plots; the summary."""
        from bench.harness.run import run_cases
        from bench.report import read_summary
        from bench.studies.sweep import load_spec, spec_path, write_plots

        settings, cases = self.cases(settings, problems)
        run_cases(cases, out, settings, resume=False, write_stresses=True, progress=True, engine=engine)
        summary = read_summary(out)
        write_plots(out, summary, load_spec(spec_path(self.name)).get("sweep", {}).get("plots", []))
        return summary

    def reading(self, out: Path, summary: pd.DataFrame, settings: Settings) -> list[str]:
        """Its reading, with its performance profiles where it has them."""
        lines = self.read(out, summary, settings)
        if self.profiles is not None:
            params = [c for c in summary.columns if c.startswith(self.profiles)]
            lines += [""] + performance_profiles(out, summary, self.name, params, cost=self.cost)
        return lines

    @staticmethod
    def verdict(summary: pd.DataFrame) -> str:
        """How many of its cases gave a result, and which did not (with their status)."""
        done = summary["status"].isin(["ok", "partial", "skipped"])
        text = f"{int(done.sum())}/{len(summary)} cases ok, partial or skipped"
        bad = summary[~done]
        if len(bad):
            text += "; not: " + ", ".join(f"{r['case_id']} ({r['status']})" for _, r in bad.head(5).iterrows())
            text += f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        return text


def _threshold(read):
    """A reading that takes the active threshold (the settings' ``active_threshold_Ncm2``)."""
    return lambda out, summary, settings: read(out, summary, settings.active_threshold_Ncm2)


def _plain(read):
    return lambda out, summary, settings: read(out, summary)


STUDIES = {s.name: s for s in (
    Study("p_criterion", "does p = 2 predict the active muscles that other exponents give?",
          _threshold(p_criterion.read_p), profiles=("param_",), cost=None),  # one criterion, two backends: time
    Study("pinv_departure", "where does the note's method depart from the exact optimum, and on which frames?",
          _threshold(departure.read_departure), profiles=("param_problem.",)),
    # one method at many settings: no profile across methods to draw
    Study("z_and_xi", "how does the answer depend on Z and xi?", _plain(z_and_xi.read_z)),
    Study("emg_criterion", "which criterion agrees best with measured EMG on walk3d?", _plain(emg.read_emg)),
    Study("knee_contact", "which criterion predicts the in-vivo knee contact force best?", _plain(knee.read_knee)),
)}


def run_study(name: str, out: Path, engine, settings: Settings,
              problems: list[str] | None = None) -> pd.DataFrame:
    """Run one study's cases (:meth:`Study.run`)."""
    return STUDIES[name].run(out, engine, settings, problems)


def studies(out: Path, names: tuple[str, ...] = tuple(STUDIES), jobs: int = 2, scheduler: str | None = None,
            problems: list[str] | None = None) -> Path:
    """Run and read the studies (``problems``: only these of each study's problems)."""
    from bench.harness.engine import DaskEngine
    from bench.harness.settings import default_settings

    settings = default_settings()
    out.mkdir(parents=True, exist_ok=True)
    index = ["# Studies (`python -m bench studies`)", ""]
    t_all = time.perf_counter()
    with DaskEngine(jobs=jobs, scheduler=scheduler) as engine:
        for name in names:
            study, t0, folder = STUDIES[name], time.perf_counter(), out / name
            summary = study.run(folder, engine, settings, problems)
            case_stresses.cache_clear()  # the store was just (re)written
            (folder / "reading.md").write_text("\n".join(study.reading(folder, summary, settings)) + "\n")
            index.append(f"- [{name}]({name}/reading.md): {study.question} {len(summary)} cases, "
                         f"{time.perf_counter() - t0:.0f} s ({study.verdict(summary)})")
    index += ["", f"These: {time.perf_counter() - t_all:.0f} s on {engine.describe()}.", ""]
    readme = out / "README.md"
    if readme.is_file():  # the studies not run now keep their lines
        kept = [ln for ln in readme.read_text().splitlines()
                if ln.startswith("- [") and ln[3:].split("]")[0] in STUDIES and ln[3:].split("]")[0] not in names]
        index[2:2] = kept
    readme.write_text("\n".join(index))
    return out
