import importlib.util

import pytest

_MISSING = [m for m in ("numpy", "casadi", "numba", "pyarrow", "pandas", "distributed")
            if importlib.util.find_spec(m) is None]
if _MISSING:  # e.g. pytest run outside the project's environment
    pytest.exit(f"the suite's dependencies are not installed here (missing: {', '.join(_MISSING)}); "
                "set up with: python3 -m venv .venv && . .venv/bin/activate && pip install -e '.[test,opensim]'",
                returncode=4)


try:  # the fuzz tests' profiles (tests/test_fuzz.py): "ci" by default, "long" with --hypothesis-profile=long
    from hypothesis import HealthCheck
    from hypothesis import settings as _hypothesis_settings

    for _name, _seeded in (("ci", True), ("long", False)):
        _hypothesis_settings.register_profile(
            _name, derandomize=_seeded, deadline=None, print_blob=True,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
    _hypothesis_settings.load_profile("ci")
except ImportError:
    pass

import os  # noqa: E402
import tempfile  # noqa: E402

# The tests' case times are kept apart from this machine's record (the run estimates' one: a test's timings,
# beside other tests, would skew a user's estimate); set here, so that the CLI run in a subprocess sees it too
os.environ.setdefault("REDUNDANCY_BENCH_CASE_TIMES",
                      os.path.join(tempfile.mkdtemp(prefix="bench-test-times-"), "case-times.json"))

from problems.frames import motion_frames  # noqa: E402
from problems.registry import get_problem  # noqa: E402


@pytest.fixture(scope="session")
def salute():
    return get_problem("salute")


@pytest.fixture(scope="session")
def salute_frames(salute):
    return motion_frames(salute.model, salute.motion)



@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """``plugin(name, source)``: a module of methods written to ``tmp_path`` and registered for this test only
    (the registry and ``sys.modules`` as they were afterwards), as a user's ``--plugin`` module is."""
    import sys

    from solvers import registry

    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_METHODS", dict(registry.methods()))
    names = []

    def register(name: str, source: str) -> None:
        (tmp_path / f"{name}.py").write_text(source)
        names.append(name)
        registry.register_module(name)

    yield register
    for name in names:
        sys.modules.pop(name, None)
