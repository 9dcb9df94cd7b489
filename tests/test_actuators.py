"""Problem-declared actuators (reserve actuators as OpenSim's pipelines declare them): their
columns, their certification with the muscles, their report in N m, and the methods that
cannot honour them saying so."""

import numpy as np
import pandas as pd
import pytest

from bench.harness.cases import Case, make_solver
from bench.harness.run import run_cases
from bench.harness.settings import default_settings
from bench.harness.store import Store
from problems.actuators import Actuator, ActuatorError, reserves, with_actuators
from problems.arm.problem import Problem
from problems.registry import get_problem
from solvers.kernels.dual_newton import dual_newton


@pytest.fixture(scope="module")
def heavy():
    return get_problem("salute_heavy_reserves")


def test_actuator_column_is_the_acceleration_of_its_torque(salute, salute_frames):
    """A control u on an actuator of optimal force F about coordinate j accelerates the arm by
    M^-1 e_j u F: the variable x = u sigma_max times its column must give exactly that."""
    data = salute.model.data
    acts = (Actuator("r_elbow", "elbow_flexion", optimal_force_Nm=2.5, min_control=-3, max_control=4),)
    ext = with_actuators(salute_frames, acts, data.max_stress_Ncm2)
    m = data.n_muscles
    assert ext.A.shape[2] == m + 1 and ext.actuators == ("r_elbow",)
    u = 0.7
    x = u * data.max_stress_Ncm2
    j = data.coordinates.index("elbow_flexion")
    torque = np.zeros((salute_frames.n_frames, data.n_dof))
    torque[:, j] = u * 2.5
    expected = np.linalg.solve(salute_frames.M_kgm2, torque[:, :, None])[:, :, 0]
    np.testing.assert_allclose(ext.A[:, :, m] * x, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ext.lb[:, m], -3 * data.max_stress_Ncm2)
    np.testing.assert_allclose(ext.ub[:, m], 4 * data.max_stress_Ncm2)
    np.testing.assert_array_equal(ext.A[:, :, :m], salute_frames.A)  # muscles untouched


@pytest.mark.parametrize("bad, words", [
    (Actuator("a", "no_such_dof"), "no coordinate 'no_such_dof'"),
    (Actuator("a", "elbow_flexion", optimal_force_Nm=0.0), "optimal_force_Nm must be > 0"),
    (Actuator("a", "elbow_flexion", min_control=1.0, max_control=-1.0), "min_control <= max_control"),
])
def test_bad_actuator_is_named(salute, salute_frames, bad, words):
    with pytest.raises(ActuatorError, match=words):
        with_actuators(salute_frames, (bad,), salute.model.data.max_stress_Ncm2)


def test_heavy_load_needs_the_reserves(heavy):
    """Muscles alone cannot hold the 10 kg salute on some frames; with the reserves every
    frame has an exact solution, and the torques it reports account for the shortfall."""
    f = heavy.frames()
    m = f.n_muscles
    _, _, _, conv = dual_newton(f.A[:, :, :m], f.b, f.ub[:, :m], lb=f.lb[:, :m])
    assert (~conv).sum() > 0  # some frames out of the muscles' reach
    sigma, _, _, conv = dual_newton(f.A, f.b, f.ub, lb=f.lb)
    assert conv.all()
    # what the muscles leave over, as generalized forces, is the reserve torque
    shortfall = f.b - np.einsum("fnm,fm->fn", f.A[:, :, :m], sigma[:, :m])
    torque = np.einsum("fnk,fk->fn", f.M_kgm2, shortfall)
    coords = [f.dofs.index(a.coordinate) for a in heavy.declared_actuators]
    np.testing.assert_allclose(torque[:, coords], sigma[:, m:] * f.actuator_force_per_unit, atol=1e-8)


def test_declared_actuators_through_the_harness(tmp_path, heavy):
    cases = [Case("salute_heavy_reserves", "qp_bounded", "dual_newton", "open_loop"),
             Case("salute_heavy_reserves", "qp_bounded", "daqp", "open_loop"),
             Case("salute_heavy_reserves", "nlp_p3", "dual_newton", "open_loop"),
             Case("salute_heavy_reserves", "qp_bounded", "dual_newton", "tracking"),
             Case("salute_heavy_reserves", "pinv", "numba", "open_loop"),
             Case("salute_heavy_reserves", "dc_p2", "trapezoidal", "trajectory")]
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=True, progress=False, csv=True)
    s = pd.read_csv(tmp_path / "summary.csv").set_index("case_id")
    dn, dq, p3, tr, pv, dc = (s.loc[c.id] for c in cases)
    for row in (dn, dq, p3):
        assert row["status"] == "ok" and row["actuators"] == len(heavy.actuators)
        assert row["frames_using_actuators"] > 0 and row["actuator_max_Nm"] > 0
    assert abs(dn["gap_p2_pct"]) < 1e-6 and abs(dq["gap_p2_pct"]) < 1e-6  # two QP codes agree
    assert dq["actuator_max_Nm"] == pytest.approx(dn["actuator_max_Nm"], rel=1e-6)
    assert abs(p3["gap_p3_pct"]) < 1e-6
    # active counts are muscles only
    assert dn["active_max"] <= heavy.model.data.n_muscles
    from problems.protocol import ACTUATORS_IN_MODEL, CAPABILITIES, ZERO_LOWER_BOUNDS

    # one rule, one kind of row: each names what the problem lacks
    for row, lacks in ((tr, ACTUATORS_IN_MODEL), (pv, ZERO_LOWER_BOUNDS), (dc, ACTUATORS_IN_MODEL)):
        assert row["status"] == "skipped" and CAPABILITIES[lacks] in row["message"], row["message"]
    frames = Store(tmp_path).case_frames(cases[0].id)
    cols = [f"actuator_{name}_Nm" for name in heavy.actuators]
    assert set(cols) <= set(frames.columns)
    assert "stress_reserve_elbow_flexion_Ncm2" not in frames.columns  # muscles' columns only
    assert (tmp_path / "sto" / "salute_heavy_reserves_qp_bounded_dual_newton_open_loop_actuator_force.sto").exists()


def test_qp_nonneg_is_certified_on_its_own_problem(salute):
    """qp_nonneg drops the upper bound: a stress above the deliverable one is its answer
    (activation over 1), not a failed certificate; qp_bounded on the same frames is honest
    about the frames that the bounds make infeasible."""
    from bench.harness.scoring import certify_run
    from problems.arm.motions import salute_loaded
    from solvers.method import run_open_loop

    heavy_no_reserves = Problem("h", salute.model, salute_loaded(load_kg=10.0, dt_s=0.05))
    frames = heavy_no_reserves.frames()
    nn = run_open_loop(make_solver("qp_nonneg", "dual_newton"), frames)
    assert np.isinf(nn.ub).all()
    assert (nn.answer.sigma_Ncm2 > frames.ub + 1e-6).any()
    assert certify_run(nn)["passed"].all()
    bd = run_open_loop(make_solver("qp_bounded", "dual_newton"), frames)
    assert (np.array([s.value for s in bd.answer.method_status]) == "infeasible").any()


def test_reserves_option_keeps_general_lower_bounds(salute_frames):
    """--reserves relaxes the equality only: lb still holds for the muscles."""
    lb = np.full_like(salute_frames.lb, 0.5)
    sol = make_solver("qp_bounded", "dual_newton", reserve_weight=1.0).solve_frames(
        salute_frames.A[:20], salute_frames.b[:20], lb[:20], salute_frames.ub[:20])
    assert sol.sigma_Ncm2.min() >= 0.5 - 1e-9


def test_reserve_helper_names_each_coordinate(salute):
    acts = reserves(salute.model.data.coordinates, optimal_force_Nm=2.0)
    assert [a.coordinate for a in acts] == list(salute.model.data.coordinates)
    assert all(a.min_control == -a.max_control for a in acts)


def test_every_kind_of_problem_meets_the_problem_protocol(heavy):
    """One contract for every problem (problems.protocol.Problem), with one type for its actuators:
    their names, in the order of their columns, on the built-in arm, on a model of our format from
    files, and (by its class: building it needs OpenSim) on a problem from OpenSim files."""
    from pathlib import Path

    from problems.files.problem_file import read
    from problems.opensim.problem import OsimProblem
    from problems.protocol import Problem as ProblemProtocol

    assert isinstance(heavy, ProblemProtocol)
    assert heavy.actuators == heavy.frames().actuators and all(isinstance(a, str) for a in heavy.actuators)
    assert heavy.actuators == tuple(a.name for a in heavy.declared_actuators) and len(heavy.actuators) == 5
    files = read(Path(__file__).parent / "data" / "tiny2dof.toml")
    tiny = get_problem("tiny2dof_reach", files=files)
    assert isinstance(tiny, ProblemProtocol) and tiny.actuators == ()
    members = [m for m in vars(ProblemProtocol) if not m.startswith("_")] + ["name"]
    assert all(hasattr(OsimProblem, m) or m in OsimProblem.__dataclass_fields__ for m in members), members


def test_the_headline_gap_is_relative_to_the_optimums_muscles(tmp_path, heavy):
    """issue 44 §2: on a problem with actuators the gap relative to the whole optimum is diluted by the
    actuators' part (on the knee patient 20x: 0.064 % against 1.44 % over the muscles).  gap_p2_muscles_pct
    has the same numerator over the optimum's muscle part alone: gap_p2_muscles_pct = gap_p2_pct x mean C_2* /
    mean C_2*(muscles), with that optimum computed here independently; on the arm (no actuators) they are
    equal; the headline is it, never below 0 but for rounding."""
    from bench.harness.metrics import criterion
    from solvers.kernels.dual_newton import solve_dual

    cases = [Case("salute_heavy_reserves", "qp_bounded", "quadprog", "open_loop"),
             Case("salute", "pinv", "numba", "open_loop"),
             Case.make("salute", "pinv", "numba", "open_loop", {"pinv.xi_Ncm2": -1.0})]
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    rows = pd.read_csv(tmp_path / "summary.csv").set_index("case_id")
    f = heavy.frames()
    x, _, _, conv = solve_dual(f.A, f.b, f.ub, lb=f.lb)
    assert conv.all()
    whole, muscles = criterion(x, 2.0).mean(), criterion(x[:, :f.n_muscles], 2.0).mean()
    assert muscles < whole  # the reserves carry part of the 10 kg
    qp = rows.loc[cases[0].id]
    assert qp["status"] == "ok"
    assert qp["gap_p2_muscles_pct"] == pytest.approx(qp["gap_p2_pct"] * whole / muscles, rel=1e-6, abs=1e-9)
    assert abs(qp["gap_headline_pct"]) < 1e-5 and qp["headline_criterion"] == "p2"
    arm, relaxed = rows.loc[cases[1].id], rows.loc[cases[2].id]
    assert arm["gap_p2_muscles_pct"] == pytest.approx(arm["gap_p2_pct"], rel=1e-12)
    assert arm["gap_headline_pct"] == pytest.approx(arm["gap_p2_pct"], rel=1e-12) and arm["gap_headline_pct"] > 0
    # xi = -1: below the posed optimum (negative stresses); judged against the widened problem's optimum
    assert relaxed["gap_p2_pct"] < 0 and relaxed["gap_headline_pct"] == pytest.approx(relaxed["gap_p2_certified_pct"])
    assert relaxed["gap_headline_pct"] > 0
