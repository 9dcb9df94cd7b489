"""The architecture's import rules, read from the source (every import statement, at module level
or inside a function): data flows problems -> solvers -> bench; inside ``bench`` the harness never
imports a front end or a study; the maintainer tools in ``tools/`` are imported by nothing and not
installed."""

import ast
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: bench's layers.  The harness: cases, their execution (serial, Dask), scoring and the store.
HARNESS = {"bench", "bench.cases", "bench.engine", "bench.execute", "bench.harness", "bench.metrics",
           "bench.output", "bench.rescore", "bench.runs", "bench.scoring", "bench.settings", "bench.store",
           "bench.worker"}
#: Studies and speed checks, on top of the harness (their readings use the plots and the report).
STUDIES = {"bench.paper", "bench.perf", "bench.regress", "bench.scale", "bench.study", "bench.sweep"}
#: Front ends: the command line, the report and the plots.
FRONT = {"bench.__main__", "bench.cli", "bench.plots", "bench.report"}


def _imports(package: str) -> dict[str, set[str]]:
    """Module name -> every module it imports (absolute names; ``from a import b`` counts as both
    ``a`` and ``a.b``)."""
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module)
                found |= {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level:
                raise AssertionError(f"{path}: a relative import; the suite imports by absolute names")
        out[name] = found
    return out


def _within(names: set[str], prefix: str) -> set[str]:
    return {n for n in names if n == prefix or n.startswith(prefix + ".")}


@pytest.mark.parametrize("package", ["solvers", "problems"])
def test_solvers_and_problems_never_import_bench(package):
    bad = {m: sorted(_within(d, "bench")) for m, d in _imports(package).items() if _within(d, "bench")}
    assert not bad, f"{package} imports bench (data flows problems -> solvers -> bench): {bad}"


def test_problems_never_import_solvers():
    bad = {m: sorted(_within(d, "solvers")) for m, d in _imports("problems").items() if _within(d, "solvers")}
    assert not bad, f"problems imports solvers: {bad}"


def test_every_bench_module_has_a_layer():
    modules, layers = set(_imports("bench")), HARNESS | STUDIES | FRONT
    assert modules == layers, f"unplaced: {sorted(modules - layers)}; gone: {sorted(layers - modules)}"


def test_the_harness_imports_no_front_end_and_no_study():
    deps = _imports("bench")
    bad = {m: sorted(deps[m] & (FRONT | STUDIES)) for m in HARNESS if deps[m] & (FRONT | STUDIES)}
    assert not bad, f"harness modules import front ends or studies: {bad}"


def test_studies_import_no_command_line():
    deps = _imports("bench")
    bad = {m: sorted(deps[m] & {"bench.cli", "bench.__main__"}) for m in STUDIES
           if deps[m] & {"bench.cli", "bench.__main__"}}
    assert not bad, f"studies import the command line: {bad}"


def test_the_maintainer_tools_are_imported_by_nothing_and_not_installed():
    for package in ("bench", "solvers", "problems"):
        bad = {m: sorted(_within(d, "tools")) for m, d in _imports(package).items() if _within(d, "tools")}
        assert not bad, f"{package} imports the maintainer tools: {bad}"
    listed = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    assert not [p for p in listed if p == "tools" or p.startswith("tools.")]
    assert {p.split(".")[0] for p in listed} == {"bench", "solvers", "problems"}


def test_the_rules_catch_a_violation(tmp_path, monkeypatch):
    """The reader is not vacuous: a harness module importing the report is caught."""
    fake = tmp_path / "bench"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    (fake / "store.py").write_text("def f():\n    from bench.report import write\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    deps = _imports("bench")
    assert "bench.report" in deps["bench.store"] and "bench.report.write" in deps["bench.store"]
