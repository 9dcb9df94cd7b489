"""The architecture as the imports show it (every import counted, those inside functions too):
data flows problems -> solvers -> bench; inside each package the sub-packages keep their direction
(bench: the harness never imports a front end or a study; solvers: the per-frame kernels never import
a whole-motion or OpenSim method; problems: the arm never imports the OpenSim side); nothing imports
the maintainer tools, which are not installed, and every sub-package is installed and says what it is."""

import ast
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bench", "solvers", "problems")
#: bench's front ends: the command line, the report and the plots; the rest is the harness proper
#: (bench.harness) or the studies and speed checks built on it (bench.studies).
FRONT = {"bench", "bench.__main__", "bench.cli", "bench.options", "bench.report", "bench.plots"}
#: Imports against the direction of the data: none (make_solver, which needs the harness's
#: settings, lives in bench.harness.cases).
KNOWN_UPWARD: set = set()
#: (importer's sub-package, sub-package it must never import).  solvers.opensim may use our trajectory
#: solvers (MocoInverse's row solves its own problem with our collocation beside it), never the reverse.
FORBIDDEN = [("bench.harness", "bench.studies"), ("bench.harness", "bench.cli"), ("bench.harness", "bench.report"),
             ("bench.harness", "bench.plots"), ("bench.studies", "bench.cli"), ("bench.studies", "bench.__main__"),
             ("solvers.kernels", "solvers.trajectory"), ("solvers.kernels", "solvers.opensim"),
             ("solvers.trajectory", "solvers.opensim"),
             ("problems.arm", "problems.opensim")]


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _graph() -> dict[str, set[str]]:
    modules = {_module(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            deps |= {t for t in targets if t in modules and t != name}
        graph[name] = deps
    return graph


def test_problems_and_solvers_never_import_bench():
    bad = [(m, d) for m, deps in _graph().items() for d in deps
           if m.split(".")[0] in ("problems", "solvers") and d.split(".")[0] == "bench"]
    bad += [(m, d) for m, deps in _graph().items() for d in deps
            if m.split(".")[0] == "problems" and d.split(".")[0] == "solvers"]
    assert set(bad) == KNOWN_UPWARD, sorted(set(bad) - KNOWN_UPWARD) or f"fixed: {KNOWN_UPWARD - set(bad)}"


def test_every_bench_module_has_a_place():
    placed = {m for m in _graph() if m.startswith("bench")
              if m in FRONT or _inside(m, "bench.harness") or _inside(m, "bench.studies")}
    assert placed == {m for m in _graph() if m.startswith("bench")}, \
        "a new module in bench/: put it in bench/harness/, bench/studies/ or among the front ends"


@pytest.mark.parametrize("importer, imported", FORBIDDEN)
def test_sub_packages_keep_their_direction(importer, imported):
    bad = [(m, d) for m, deps in _graph().items() if _inside(m, importer) for d in deps if _inside(d, imported)]
    assert not bad, f"{importer} imports {imported}: {bad}"


def test_the_rules_see_an_import_inside_a_function(tmp_path, monkeypatch):
    """Not vacuous: a harness module importing the report inside a function is caught."""
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "bench" / "harness").mkdir()
    (tmp_path / "bench" / "harness" / "__init__.py").write_text("")
    (tmp_path / "bench" / "report.py").write_text("def write():\n    pass\n")
    (tmp_path / "bench" / "harness" / "store.py").write_text("def f():\n    from bench.report import write\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert "bench.report" in _graph()["bench.harness.store"]
    with pytest.raises(AssertionError, match="bench.harness imports bench.report"):
        test_sub_packages_keep_their_direction("bench.harness", "bench.report")


def test_every_package_is_installed_and_says_what_it_is():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {_module(p.parent / "__init__.py") for pkg in PACKAGES for p in (ROOT / pkg).rglob("__init__.py")}
    assert found <= listed, f"packages not listed in pyproject.toml (not installed): {sorted(found - listed)}"
    for name in found - {"problems.data"}:
        doc = ast.get_docstring(ast.parse((ROOT / name.replace(".", "/") / "__init__.py").read_text()))
        assert doc and len(doc) > 80, f"{name}/__init__.py: say what lives there and what it may import"


def test_the_maintainer_tools_are_imported_by_nothing_and_not_installed():
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                assert not [n for n in names if _inside(n, "tools")], f"{path} imports the maintainer tools"
    listed = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    assert not [p for p in listed if _inside(p, "tools")]


def _cycles(graph):
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_known_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_circle(package):
    graph = {m: {d for d in deps if d.split(".")[0] == package} for m, deps in _graph().items()
             if m.split(".")[0] == package}
    assert _cycles(graph) == []


def _names_compared(path: Path, names: set[str]) -> list[str]:
    """Where ``path`` compares something with a method's or backend's name (``==``, ``!=``, ``in`` with a
    literal, ``.startswith``)."""
    def literals(node) -> list[str]:
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return [node.value]
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            return [v for e in node.elts for v in literals(e)]
        return []

    hits = []
    for node in ast.walk(ast.parse(path.read_text())):
        found = []
        if isinstance(node, ast.Compare):
            found = [v for side in (node.left, *node.comparators) for v in literals(side)]
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "startswith":
            found = [v for a in node.args for v in literals(a)]
        hits += [f"{path.relative_to(ROOT)}:{node.lineno}: {v!r}" for v in found if v in names]
    return hits


def test_the_harness_and_front_ends_name_no_method_or_backend():
    """Methods declare what they are (their settings section, exact criterion, kernels, distinct backends, ...);
    the harness, the command line, the report and the plots compare no method's or backend's name: what is
    particular to one method lives in the method, what a report or study shows lives in a study spec
    (``bench/studies``)."""
    from solvers.registry import methods

    names = set()
    for name, method in methods().items():
        names |= {name, *method.backends}
    files = [ROOT / "bench" / f"{m.split('.')[-1]}.py" for m in FRONT if m not in ("bench", "bench.__main__")]
    files += sorted((ROOT / "bench" / "harness").glob("*.py"))
    hits = [h for f in files for h in _names_compared(f, names)]
    assert hits == [], "\n".join(hits)


@pytest.mark.parametrize("entry", ["problems.opensim.tool", "solvers.opensim.tool_runs"])
def test_the_opensim_child_entries_never_import_casadi(entry):
    """OpenSim's wheel bundles a CasADi of its own that cannot share a process with the casadi package: the
    modules that run as OpenSim's child process (``python -m <entry>``) must not load it, whatever they import."""
    import subprocess

    code = f"import sys, {entry}; print(sorted(m for m in ('casadi', 'numba') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert "casadi" not in out, f"{entry} loads casadi: {out}"
