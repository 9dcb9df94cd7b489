"""The architecture as the imports show it (every import counted, those inside functions too):
data flows problems -> solvers -> bench, and the harness never imports a front end."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bench", "solvers", "problems")
#: The harness proper: running, storing and scoring cases.
HARNESS = {"bench.harness", "bench.execute", "bench.worker", "bench.engine", "bench.store", "bench.scoring",
           "bench.metrics", "bench.runs", "bench.cases", "bench.settings", "bench.output", "bench.rescore"}
#: What the harness may not import: the front ends (commands, report, plots) and the studies and
#: speed checks built on the harness.
FRONT_ENDS = {"bench.cli", "bench.__main__", "bench.report", "bench.plots", "bench.paper", "bench.study",
              "bench.sweep", "bench.scale", "bench.perf", "bench.regress"}
#: Imports against the direction of the data: none (make_solver, which needs the harness's
#: settings, lives in bench.cases).
KNOWN_UPWARD: set = set()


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


def test_the_harness_never_imports_a_front_end():
    graph = _graph()
    assert HARNESS | FRONT_ENDS | {"bench", "bench.__main__"} >= {m for m in graph if m.startswith("bench")}, \
        "a new module in bench/: say whether it is harness or front end"
    bad = [(m, d) for m in HARNESS for d in graph.get(m, ()) if d in FRONT_ENDS]
    assert not bad, bad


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
