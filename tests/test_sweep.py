"""Sweeps: a spec expands to cases with their parameters; on a two-worker Dask LocalCluster,
killing a worker mid-sweep loses nothing and the tables equal a serial run's."""

import os
import signal

import pandas as pd
import pytest

from bench.harness.run import run_cases
from bench.harness.settings import default_settings
from bench.harness.store import Store
from bench.studies.sweep import expand, load_spec, spec_path
from problems.errors import UsageError

SPEC = """
[sweep]
problems = ["salute"]
[[methods]]
method = "pinv"
backends = ["numba"]
[[methods]]
method = "qp_bounded"
backends = ["dual_newton"]
[grid]
"pinv.Z" = [10.0, 1000.0]
"problem.load_kg" = [0.0, 1.5, 3.0]
"problem.duration_s" = [2.0, 3.0]
"""


@pytest.fixture
def spec(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SPEC)
    return load_spec(path)


def test_spec_expands_and_drops_keys_a_method_does_not_read(spec):
    cases = expand(spec, default_settings())
    pinv = [c for c in cases if c.solver == "pinv"]
    qp = [c for c in cases if c.solver == "qp_bounded"]
    assert len(pinv) == 2 * 3 * 2 and len(qp) == 3 * 2  # qp does not read pinv.Z
    assert all("pinv.Z" not in dict(c.params) for c in qp)
    assert len({c.id for c in cases}) == len(cases)


def test_shipped_studies_expand():
    for path in spec_path("z_and_load").parent.glob("*.toml"):
        assert expand(load_spec(path), default_settings())


@pytest.mark.parametrize("text, words", [
    ("[sweep]\nproblems = ['salute']\n", "no [[methods]]"),
    ("[[methods]]\nmethod = 'pinv'\nbackend = 'numba'\n", "takes only"),
    ("[[methods]]\nmethod = 'pinv'\n[grid]\n'pinv.Z' = []\n", "non-empty list"),
    ("[[methods]]\nmethod = 'pinv'\n[grid]\n'pinv.Zed' = [1.0]\n", "unknown setting 'pinv.Zed'"),
    ("[[methods]]\nmethod = 'pinv'\n[grid]\n'problem.load_kg' = [-1.0]\n", "'problem.load_kg' = -1.0: must be >= 0"),
    ("[[methods]]\nmethod = 'nope'\n", "unknown solver 'nope'"),
    ("not toml [", "not valid TOML"),
])
def test_bad_spec_is_named(tmp_path, text, words):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(UsageError) as info:
        expand(load_spec(path), default_settings())
    assert words in str(info.value)


def _table(out):
    drop = ["wall_s", "worker", "timing", "time_setup_s", "time_solve_s", "time_frame_median_s", "time_frame_p90_s"]
    s = pd.read_csv(out / "summary.csv")
    s = s.drop(columns=[c for c in drop if c in s]).sort_values("case_id").reset_index(drop=True)
    f = Store(out).frames_table()
    f = f.drop(columns=[c for c in ("time_s",) if c in f]).sort_values(["case_id", "frame"]).reset_index(drop=True)
    return s, f


@pytest.fixture(scope="module")
def engine():
    pytest.importorskip("distributed")
    from bench.harness.engine import DaskEngine

    with DaskEngine(jobs=2) as eng:
        eng.start()
        yield eng


class KillOneWorker:
    """Delegates to the engine; after the first finished case, SIGKILLs one worker process."""

    def __init__(self, engine):
        self.engine, self.killed = engine, []

    def describe(self):
        return self.engine.describe()

    def run(self, *args):
        for k, item in enumerate(self.engine.run(*args)):
            if k == 0:
                pids = self.engine.client.run(os.getpid)
                victim = sorted(pids)[0]
                os.kill(pids[victim], signal.SIGKILL)
                self.killed.append(victim)
            yield item


def test_sweep_on_two_workers_with_one_killed_equals_the_serial_run(tmp_path, spec, engine):
    cases = expand(spec, default_settings())
    serial = tmp_path / "serial"
    run_cases(cases, serial, default_settings(), resume=False, write_stresses=False, progress=False)
    parallel = tmp_path / "dask"
    killer = KillOneWorker(engine)
    ran = run_cases(cases, parallel, default_settings(), resume=False, write_stresses=False, progress=False,
                    engine=killer)
    assert killer.killed and len(ran) == len(cases)
    got, want = _table(parallel), _table(serial)
    pd.testing.assert_frame_equal(got[0], want[0], check_exact=False, rtol=1e-9)
    pd.testing.assert_frame_equal(got[1], want[1], check_exact=False, rtol=1e-9)
    summary = pd.read_csv(parallel / "summary.csv")
    assert set(summary["timing"]) == {"contended"} and summary["worker"].notna().all()
    assert {"param_pinv.Z", "param_problem.load_kg", "param_problem.duration_s"} <= set(summary.columns)
    # resume on the same engine runs nothing again
    again = run_cases(cases, parallel, default_settings(), resume=True, write_stresses=False, progress=False,
                      engine=engine)
    assert len(again) == 0
