"""How long a run will take, said before it starts, and an ETA that moves only by what it learns.

Every case's wall time is recorded on this machine (``case-times.json`` in the suite's cache folder,
``problems.cache.cache_dir``), without the compile time a collocation row reports (``compile_s``), which
is kept apart.  A case is estimated from this machine's record of it; one never timed here from the
committed reference run (``results/reference/summary.csv``, with the machine it ran on); one in neither
from its method's known cases on other problems scaled by how much longer this problem's cases take than
theirs (the median ratio over the cases known on both), else from the median of its method's known cases
(else of all known cases).  The ETA is the remaining cases' estimates times what the run has learned, per
problem: the ratio of its finished cases' times to their estimates, started (with the weight of
:data:`PRIOR_WEIGHT_S` of estimate, so one case moves it a little) at that of the other problems' finished
cases, itself started at 1."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: The estimate's own weight (s) when the learned ratio is formed: a ratio from 30 s of cases moves it halfway.
PRIOR_WEIGHT_S = 30.0
#: Cases shorter than this (s) do not scale one problem's estimates to another's.
MIN_SCALING_S = 0.05
#: The committed reference run, the estimate for cases this machine has not timed.
REFERENCE = Path(__file__).resolve().parents[2] / "results" / "reference"


def history_path() -> Path:
    """This machine's record: ``$REDUNDANCY_BENCH_CASE_TIMES`` (the tests keep theirs apart), else
    ``case-times.json`` in the cache folder."""
    import os

    from problems.cache import cache_dir

    own = os.environ.get("REDUNDANCY_BENCH_CASE_TIMES", "").strip()
    return Path(own).expanduser() if own else cache_dir() / "case-times.json"


def read_history(path: Path | None = None) -> dict:
    """``{case id: {"wall_s": ..., "compile_s": ...}}`` recorded on this machine ({} when there is none or it
    cannot be read: an estimate is never worth an error)."""
    path = path or history_path()
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict):
        return {}
    return {k: v for k, v in data.items() if isinstance(v, dict) and _number(v.get("wall_s")) is not None}


def _number(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v >= 0 else None


def record(times: dict[str, dict], path: Path | None = None) -> None:
    """Add the cases just timed to this machine's record (written whole, atomically; a cache folder that
    cannot be written leaves the record as it was)."""
    if not times:
        return
    path = path or history_path()
    data = read_history(path)
    data.update(times)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(data, indent=0, sort_keys=True))
        os.replace(tmp, path)
    except OSError:
        pass


def case_time(row: dict) -> dict | None:
    """What the record keeps of a finished case's row: its wall time without compiles, and the compile time."""
    wall = _number(row.get("wall_s"))
    if wall is None or row.get("status") in ("error", "timeout"):
        return None
    compiled = _number(row.get("compile_s")) or 0.0
    import time

    return {"wall_s": round(max(wall - compiled, 0.0), 3), "compile_s": round(compiled, 3), "at": round(time.time())}


def reference_times(folder: Path = REFERENCE) -> tuple[dict, str]:
    """The reference run's case wall times (compiles taken out) and the machine it ran on."""
    import pandas as pd

    try:
        summary = pd.read_csv(folder / "summary.csv", usecols=lambda c: c in ("case_id", "wall_s", "compile_s"))
        man = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError, KeyError):
        return {}, ""
    times = {}
    for row in summary.to_dict("records"):
        kept = case_time({**row, "status": "ok"})
        if kept is not None:
            times[str(row["case_id"])] = kept
    return times, f"{man.get('cpu', '?')}, {man.get('cpu_count', '?')} CPUs"


@dataclass
class Estimate:
    """Each pending case's estimated seconds and where the estimate came from."""

    seconds: dict[str, float]
    source: dict[str, str]
    machine: str = ""
    lanes: int = 1  # cases run at a time, any case on any (a Dask engine's workers)
    tools: set | None = None  # two lanes: these cases (methods that run beside ours) beside the others, one at a time
    done_s: float = 0.0  # finished cases' estimates
    took_s: float = 0.0  # and what they took
    left: dict[str, float] = field(default_factory=dict)
    by_problem: dict[str, tuple[float, float]] = field(default_factory=dict)  # problem: (estimated, taken) s

    def __post_init__(self):
        self.left = dict(self.seconds)

    def _span(self, seconds: dict[str, float], ours_first_s: float = 0.0) -> float:
        """The wall time of these cases: shared among the lanes; with two lanes (ours one at a time, the other
        lane's beside them, ours taking the other's once done) at least our cases' own time.
        ``ours_first_s``: work our lane does before its cases (the compiles), beside the other lane's."""
        total = float(sum(seconds.values()))
        if self.tools is not None:
            ours = sum(v for k, v in seconds.items() if k not in self.tools)
            return max(ours + ours_first_s, (total + ours_first_s) / 2)
        return total / max(self.lanes, 1) + ours_first_s

    def add_seconds(self, extra: dict[str, float]) -> None:
        """Add time to cases (a collocation case's compile of its C code, in whichever lane it runs)."""
        for cid, s in extra.items():
            if cid in self.seconds:
                self.seconds[cid] += s
                self.left[cid] = self.left.get(cid, 0.0) + s

    def with_compiles_s(self, compile_s: float) -> float:
        """The estimated wall time with ``compile_s`` of compiles first (in our lane, with two lanes)."""
        return self._span(self.seconds, compile_s)

    @property
    def total_s(self) -> float:
        """The cases' estimated wall time."""
        return self._span(self.seconds)

    def ratio(self) -> float:
        """Time taken over time estimated, learned from the finished cases."""
        return (self.took_s + PRIOR_WEIGHT_S) / (self.done_s + PRIOR_WEIGHT_S)

    def problem_ratio(self, problem: str) -> float:
        """The same, for one problem's cases: its own finished cases' ratio, started (with the prior's weight)
        at what the other problems' finished cases taught, so that it is the run's ratio until the problem's
        own cases teach otherwise and a short first case moves it little.  A user's model whose first case
        takes ten times its estimate (made from another problem's cases) scales its own other cases most."""
        done, took = self.by_problem.get(problem, (0.0, 0.0))
        rest = (self.took_s - took + PRIOR_WEIGHT_S) / (self.done_s - done + PRIOR_WEIGHT_S)
        return (took + PRIOR_WEIGHT_S * rest) / (done + PRIOR_WEIGHT_S)

    def finished(self, case_id: str, wall_s: float) -> None:
        est = self.left.pop(case_id, None)
        if est is not None and np.isfinite(wall_s):
            self.done_s += est
            self.took_s += wall_s
            done, took = self.by_problem.get(_problem(case_id), (0.0, 0.0))
            self.by_problem[_problem(case_id)] = (done + est, took + wall_s)

    def remaining_s(self) -> float:
        ratios = {p: self.problem_ratio(p) for p in {_problem(c) for c in self.left}}
        return self._span({c: s * ratios[_problem(c)] for c, s in self.left.items()})

    def describe(self, compile_s: float = 0.0) -> str:
        counts = {k: list(self.source.values()).count(k) for k in ("here", "reference", "scaled", "method")}
        parts = [f"{counts['here']} timed on this machine"] if counts["here"] else []
        if counts["reference"]:
            parts.append(f"{counts['reference']} from the reference run ({self.machine})")
        if counts["scaled"]:
            parts.append(f"{counts['scaled']} from their method's cases on other problems, scaled by how long their "
                         "problem's other cases take")
        if counts["method"]:
            parts.append(f"{counts['method']} from their method's other cases")
        extra = f", compiles {duration(compile_s)}" if compile_s > 0 else ""
        lanes = (f", {len(self.tools)} of them in a lane beside ours" if self.tools is not None
                 else f", {self.lanes} at a time" if self.lanes > 1 else "")
        return (f"estimate: {duration(self.with_compiles_s(compile_s))} for {len(self.seconds)} cases{lanes}{extra} "
                f"({'; '.join(parts)})")


def key(case_id: str, fingerprint: str) -> str:
    """A case's entry in the record: its id and its settings' fingerprint (the same case with other
    settings, --quick's shorter mesh, takes another time)."""
    return f"{case_id}@{fingerprint}"


def estimate(cases: list[tuple[str, str]], history: dict | None = None, reference: tuple[dict, str] | None = None
             ) -> Estimate | None:
    """The estimate of ``cases``, (``Case.id``, settings fingerprint) pairs, or None when no case of any
    method is known.  A case is known here with these settings, else (the last time it ran) with others."""
    history = read_history() if history is None else history
    ref, machine = reference_times() if reference is None else reference
    by_id = _newest(history)
    seconds, source = {}, {}
    for cid, fingerprint in cases:
        hit = history.get(key(cid, fingerprint)) or by_id.get(cid)
        if hit is not None:
            seconds[cid], source[cid] = float(hit["wall_s"]), "here"
        elif cid in ref:
            seconds[cid], source[cid] = float(ref[cid]["wall_s"]), "reference"
    known = {**{k: v["wall_s"] for k, v in ref.items()}, **{k: v["wall_s"] for k, v in by_id.items()}}
    if not known:
        return None
    for cid, _ in cases:
        if cid in seconds:
            continue
        solver = _solver(cid)
        scaled = [v * factor for k, v in known.items() if _solver(k) == solver
                  for factor in [_problem_factor(_problem(cid), _problem(k), known)] if factor is not None]
        if scaled:  # the method's cases on other problems, times how much longer this problem's cases take
            seconds[cid], source[cid] = float(np.median(scaled)), "scaled"
            continue
        same = [v for k, v in known.items() if _solver(k) == solver]
        seconds[cid], source[cid] = float(np.median(same or list(known.values()))), "method"
    return Estimate(seconds, source, machine)


def _problem_factor(problem: str, other: str, known: dict[str, float]) -> float | None:
    """How much longer ``problem``'s cases take than ``other``'s: the median ratio over the cases (method,
    backend, mode, settings) known on both; None where they share none."""
    if problem == other:
        return None
    mine = {_rest(k): v for k, v in known.items() if _problem(k) == problem}
    # cases under MIN_SCALING_S are mostly process overhead: no measure of a problem's size
    ratios = [mine[r] / v for k, v in known.items()
              if _problem(k) == other and (r := _rest(k)) in mine and v >= MIN_SCALING_S and mine[r] >= MIN_SCALING_S]
    return float(np.median(ratios)) if ratios else None


def compile_estimate(kernels: tuple, case_ids: list[str], history: dict | None = None,
                     collocation: bool = True) -> float:
    """The compiles this run will do, estimated (s): each numba kernel of ``kernels`` (``solvers.kernels.
    precompile.Kernel``) not yet cached here
    (its last compile time here, else the reference run's), and (``collocation``), where this machine holds
    no compiled collocation derivatives for the current code yet, the compile times recorded with the
    collocation cases (:func:`case_compiles`; the harness adds those to their cases instead)."""
    from solvers.kernels.precompile import uncompiled

    history = read_history() if history is None else history
    ref, _ = reference_times()
    try:
        ref_compiles = json.loads((REFERENCE / "manifest.json").read_text()).get("compile_s") or {}
    except (OSError, ValueError):
        ref_compiles = {}
    total = 0.0
    for name in uncompiled(kernels):
        took = history.get(f"compile:{name}", {}).get("compile_s", ref_compiles.get(name))
        total += _number(took) or 0.0
    return total + (sum(case_compiles(case_ids, history, ref).values()) if collocation else 0.0)


def case_compiles(case_ids: list[str], history: dict | None = None, ref: dict | None = None) -> dict[str, float]:
    """Where this machine holds no compiled collocation derivatives yet: the compile time recorded with each
    case that compiled them (here, else in the reference run), by case id; {} otherwise.  The harness runs
    such a case first in its lane, so that the compile is not left to the end of the run."""
    if collocation_compiled():
        return {}
    history = read_history() if history is None else history
    ref = reference_times()[0] if ref is None else ref
    by_id = _newest(history)
    out = {}
    for cid in case_ids:
        took = _number((by_id.get(cid) or ref.get(cid) or {}).get("compile_s")) or 0.0
        if took > 0:
            out[cid] = took
    return out


def collocation_compiled() -> bool:
    """Whether this machine holds a collocation library compiled from the current code: one newer than the
    code its name hashes (a library from before an update or a pull is stale: its name is another)."""
    import inspect

    from problems.cache import cache_dir

    libraries = list(cache_dir().glob("collocation_point_*.so"))
    if not libraries:
        return False
    import problems.arm.equations
    import problems.arm.muscles
    import solvers.trajectory.collocation

    sources = [Path(inspect.getfile(m)) for m in (problems.arm.equations, problems.arm.muscles,
                                                   solvers.trajectory.collocation)]
    newest_source = max(p.stat().st_mtime for p in sources)
    return any(lib.stat().st_mtime >= newest_source for lib in libraries)


def _newest(history: dict) -> dict:
    """Each case id's newest entry, whatever its settings (entries keyed id@fingerprint, stamped ``at``)."""
    out: dict = {}
    for k, v in history.items():
        if "@" in k:
            cid = k.rsplit("@", 1)[0]
            if cid not in out or (_number(v.get("at")) or 0) >= (_number(out[cid].get("at")) or 0):
                out[cid] = v
    return out


def _problem(case_id: str) -> str:
    return case_id.split("/", 1)[0]


def _rest(case_id: str) -> str:
    """A case id without its problem: the same case on another problem has the same rest."""
    return case_id.split("/", 1)[1] if "/" in case_id else case_id


def _solver(case_id: str) -> str:
    parts = case_id.split("/")
    return parts[1].split("[")[0] if len(parts) > 2 else case_id


def duration(seconds: float) -> str:
    """``"45 s"`` below 90 s, else ``"2 min 05 s"``: rounded to the second first, so that 119.6 s reads
    ``2 min 00 s``, never ``1 min 60 s``."""
    seconds = float(seconds)
    if seconds < 89.5:
        return f"{seconds:.0f} s"
    whole = int(round(seconds))
    return f"{whole // 60} min {whole % 60:02d} s"
