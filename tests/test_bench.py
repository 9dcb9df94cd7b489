"""The harness end to end on a tiny case list: the results store, resume keyed on case ids
with parameters, certification of every row, and its error messages."""

import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.harness.cases import Case, all_cases
from bench.harness.run import run_cases
from bench.harness.settings import default_settings
from bench.harness.store import Store
from bench.report import build
from bench.studies.sweep import bench_all_table
from solvers import registry


def test_cases_write_store_summary_frames_and_report(tmp_path):
    cases = [Case("salute", "pinv", "numba", "open_loop"),
             Case("salute", "qp_bounded", "dual_newton", "open_loop"),
             Case("salute", "qp_bounded", "daqp", "open_loop")]
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=True, progress=False, csv=True)
    s = pd.read_csv(tmp_path / "summary.csv")
    assert list(s["case_id"]) == [c.id for c in cases]
    assert len(pd.read_csv(tmp_path / "frames.csv")) == 3 * 601  # --csv: the long table as CSV too
    assert (s["status"] == "ok").all()
    exact = s[s["solver"] == "qp_bounded"]
    assert exact["gap_p2_pct"].abs().max() < 1e-6
    assert exact["kkt_p2_max"].max() < 1e-6  # our stationarity check at the exact optimum
    assert s.loc[s["solver"] == "pinv", "gap_p2_pct"].iloc[0] >= -1e-6
    # pinv is certified with its own bound tolerance (stresses down to xi), and says so
    assert s.loc[s["solver"] == "pinv", "bound_tolerance_Ncm2"].iloc[0] == pytest.approx(0.01)
    frames = Store(tmp_path).frames_table()
    assert len(frames) == 3 * 601 and set(frames["case_id"]) == {c.id for c in cases}
    store = Store(tmp_path)
    assert len(list(store.dir.glob("*.parquet"))) == 3
    stored = store.case_frames(cases[0].id)
    assert {"stress_DELT1_Ncm2", "activation_DELT1"} <= set(stored.columns)
    sto = tmp_path / "sto" / "salute_pinv_numba_open_loop_stress_Ncm2.sto"
    assert sto.exists()  # OpenSim-readable results of the primary backends
    report = build(tmp_path, with_plots=True)
    assert "salute" in report.read_text()
    assert (tmp_path / "cost_vs_runtime_salute.png").exists()
    # resume skips finished cases: nothing is recomputed, nothing duplicated
    before = {p.name: p.stat().st_mtime_ns for p in store.dir.glob("*.parquet")}
    ran = run_cases(cases, tmp_path, default_settings(), resume=True, write_stresses=True, progress=False)
    assert len(ran) == 0
    assert {p.name: p.stat().st_mtime_ns for p in store.dir.glob("*.parquet")} == before
    assert len(pd.read_csv(tmp_path / "summary.csv")) == 3
    assert len(Store(tmp_path).frames_table()) == 3 * 601


def test_case_ids_carry_parameters_and_resume_keys_on_them(tmp_path):
    plain = Case("salute", "pinv", "numpy", "open_loop")
    z10 = Case.make("salute", "pinv", "numpy", "open_loop", {"pinv.Z": 10.0})
    assert plain.id != z10.id and "pinv.Z=10.0" in z10.id and plain.slug != z10.slug
    settings = default_settings()
    assert plain.fingerprint(settings) != z10.fingerprint(settings)
    run_cases([plain, z10], tmp_path, settings, resume=False, write_stresses=False, progress=False)
    s = pd.read_csv(tmp_path / "summary.csv").set_index("case_id")
    assert s.loc[z10.id, "cost_p2"] != pytest.approx(s.loc[plain.id, "cost_p2"], rel=1e-6)
    # a stored case made under other settings is not taken for this one
    changed = default_settings()
    changed = changed.with_overrides({"pinv.xi_Ncm2": -0.1})
    ran = run_cases([plain], tmp_path, changed, resume=True, write_stresses=False, progress=False)
    assert len(ran) == 1
    with pytest.raises(KeyError, match="unknown setting 'pinv.Zed'"):
        Case.make("salute", "pinv", "numpy", "open_loop", {"pinv.Zed": 1}).settings(settings)


def test_ok_means_certified_reserves_and_large_z(tmp_path):
    """Reserves that do the work and a Z so large that A A^T is singular cannot give an ok
    row with an uncertified residual, nor a gap below the exact optimum."""
    reserves = Case.make("salute", "qp_bounded", "dual_newton", "open_loop", {"reserve_weight": 1e-12})
    big_z = Case.make("salute", "pinv", "numba", "open_loop", {"pinv.Z": 1e9})
    run_cases([reserves, big_z], tmp_path, default_settings(), resume=False, write_stresses=False,
              progress=False)
    s = pd.read_csv(tmp_path / "summary.csv").set_index("case_id")
    r = s.loc[reserves.id]
    assert r["status"] != "ok" and r["frames_uncertified"] > 0
    assert r["frames_needing_reserves"] > 0 and r["reserve_max_rad_s2"] > 1.0
    assert r["residual_uncertified_max"] == pytest.approx(r["reserve_max_rad_s2"], rel=1e-6)
    assert not (r["gap_p2_pct"] < 0)  # NaN (nothing certified) or >= 0
    z = s.loc[big_z.id]
    assert z["status"] != "ok" and z["frames_solved"] < z["frames"]
    frames = Store(tmp_path).frames_table()
    zf = frames[frames["case_id"] == big_z.id]
    tol = 1e-6 * np.maximum(1.0, 1.0)
    assert (zf.loc[zf["status"] == "solved", "residual"] <= tol * 1e3).all()
    assert set(zf.loc[zf["status"] != "solved", "method_status"]) <= {"rank_deficient", "failed", "infeasible"}


def test_crash_becomes_a_row(tmp_path):
    run_cases([Case("salute", "pinv", "numba", "sideways")], tmp_path, default_settings(),
              resume=False, write_stresses=False, progress=False)
    s = pd.read_csv(tmp_path / "summary.csv")
    assert s["status"].iloc[0] == "error" and "sideways" in s["message"].iloc[0]


def test_cli_errors_name_valid_choices(capsys, tmp_path):
    assert main(["run", "--problem", "salute", "--solver", "magic", "--out", str(tmp_path)]) == 2
    assert "valid:" in capsys.readouterr().err
    assert main(["run", "--problem", "salutte", "--solver", "pinv", "--out", str(tmp_path)]) == 2
    assert "unknown problem 'salutte'" in capsys.readouterr().err
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--set", "pinv.Q=1",
                 "--out", str(tmp_path)]) == 2
    assert "unknown setting 'pinv.Q'" in capsys.readouterr().err
    assert main(["list"]) == 0
    assert "qp_bounded" in capsys.readouterr().out


def test_case_list_is_data_and_every_entry_is_valid():
    table = bench_all_table()
    for e in table:
        method = registry.get_method(e.method)
        assert set(e.modes) <= set(method.modes) and set(e.quick_modes) <= set(e.modes)
    quick = all_cases(["salute"], quick=True, table=table)
    assert len(quick) == 13 and len({c.id for c in quick}) == 13
    full = all_cases(["salute", "salute_loaded"], quick=False, table=table)
    assert len({c.id for c in full}) == len(full)


README_EXAMPLE = '''
import numpy as np

from solvers.base import BatchSolution, Solution, Status
from solvers.registry import per_frame


class MinNorm:
    name, description = "minnorm", "x = A+ b, no elimination"

    def setup(self, n, m):
        pass

    def solve_frames(self, A, b, lb, ub):
        y = np.linalg.solve(A @ A.transpose(0, 2, 1), b[:, :, None])[:, :, 0]
        x = np.einsum("fnm,fn->fm", A, y)
        f = len(x)
        return BatchSolution(x, [Status.SOLVED] * f, np.ones(f), np.zeros(f), 0.0, 0.0, [""] * f, [{}] * f)

    def solve_frame(self, A, b, lb, ub):
        out = self.solve_frames(A[None], b[None], lb[None], ub[None])
        return Solution(out.sigma_Ncm2[0], Status.SOLVED)


METHODS = [per_frame(MinNorm)]
'''


def test_readme_recipe_adds_a_solver_in_one_file_and_one_line(tmp_path, monkeypatch):
    """The README's MinNorm example, from one file plus one registry line, runs through the
    harness open loop and in tracking, and is certified like every method: it claims every
    frame solved, but the minimum-norm answer has negative stresses, so no frame passes."""
    readme = (__import__("pathlib").Path(__file__).resolve().parents[1] / "docs" / "extending.md").read_text()
    assert textwrap.dedent(README_EXAMPLE).strip() in readme
    (tmp_path / "minnorm_example.py").write_text(README_EXAMPLE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_METHODS", dict(registry.methods()))
    registry.register_module("minnorm_example")  # the one registry line
    try:
        cases = [Case("salute", "minnorm", "default", "open_loop")]
        run_cases(cases, tmp_path / "out", default_settings(), resume=False, write_stresses=False, progress=False)
        s = pd.read_csv(tmp_path / "out" / "summary.csv").iloc[0]
        assert s["frames_method_solved"] == 601
        assert s["status"] == "failed" and s["frames_uncertified"] == 601
        assert s["residual_uncertified_max"] < 1e-8  # A x = b holds; the bounds do not
        # the row says what failed, how far and where; the violation is a number, computed here
        # independently: the most negative minimum-norm stress over the frames
        from problems.registry import get_problem

        fs = get_problem("salute").frames()
        x = np.einsum("fnm,fn->fm", fs.A, np.linalg.solve(fs.A @ fs.A.transpose(0, 2, 1), fs.b[:, :, None])[:, :, 0])
        worst = float(np.max(np.maximum(fs.lb - x, x - fs.ub)))
        assert s["bound_violation_uncertified_max_Ncm2"] == pytest.approx(worst, rel=1e-6)
        assert "certificate rejected 601 of 601 frames" in s["message"]
        assert "outside their bounds" in s["message"] and f"worst {worst:.3g} N/cm² below lb" in s["message"]
    finally:
        sys.modules.pop("minnorm_example", None)


def test_cli_collocation_options_reach_the_solver(tmp_path):
    """`bench run` in trajectory mode: --intervals and --hard-tracking (the old name of
    --prescribed-motion) arrive (q = q_d at the nodes: zero tracking error; the scored nodes
    are the mesh's) and are in the case id; CasADi's VM, so nothing is compiled."""
    assert main(["run", "--problem", "salute", "--solver", "dc_p2", "--mode", "trajectory",
                 "--intervals", "12", "--hard-tracking", "--no-activation-dynamics",
                 "--set", "collocation.derivatives=vm", "--out", str(tmp_path)]) == 0
    s = pd.read_csv(tmp_path / "summary.csv").iloc[0]
    assert "collocation.intervals=12" in s["case_id"] and "collocation.tracking=prescribed" in s["case_id"]
    assert s["status"] == "ok" and s["frames"] == 13 and s["mesh_intervals"] == 12
    assert s["derivatives"] == "vm"
    assert s["rms_error_deg_max"] < 1e-9


def test_kkt_p_is_the_rows_own_criterion_and_holds_at_the_exact_optimum(tmp_path):
    cases = [Case.make("salute", "nlp_p", "dual_newton", "open_loop", {"criterion.p": 4.0}),
             Case("salute", "qp_bounded", "dual_newton", "open_loop"),
             Case("salute", "pinv", "numba", "open_loop")]
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    s = pd.read_csv(tmp_path / "summary.csv").set_index("solver")
    assert s.loc["nlp_p", "kkt_p"] == 4.0 and s.loc["qp_bounded", "kkt_p"] == 2.0
    for exact in ("nlp_p", "qp_bounded"):
        assert s.loc[exact, "kkt_p_max"] <= 1e-9 and s.loc[exact, "kkt_p_frames_over_1e-9"] == 0
    assert s.loc["qp_bounded", "kkt_p_max"] == s.loc["qp_bounded", "kkt_p2_max"]
    # the p = 4 optimum is not the p = 2 one: the test at p = 2 tells them apart
    assert s.loc["nlp_p", "kkt_p2_max"] > 1e-6
    assert np.isnan(s.loc["pinv", "kkt_p"])  # the note's method minimises no criterion on these bounds
