"""Direct collocation on a short stretch of the salute: Bellman check, defects, schemes, failure."""

import casadi as ca
import numpy as np
import pytest

from solvers.kernels.dual_newton import dual_newton
from solvers.trajectory.collocation import forward_replay, nodes_frame_problems, solve_collocation, transcribe
from solvers.trajectory.collocation_settings import CollocationSettings
from solvers.trajectory.compiled import compiler

# The formulation tests run the per-point blocks in CasADi's VM (the same functions the C
# compiler gets); test_compiled_equals_vm_and_generic_ad checks the compiled path once.
VM = {"derivatives": "vm"}
PLAIN = {**VM, "activation_dynamics": False}  # excitation = activation


def _short(motion, frames):
    keys = ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "f_hand_N", "load_kg")
    return motion.__class__(**{**motion.__dict__, **{k: getattr(motion, k)[:frames] for k in keys}})


@pytest.fixture(scope="module")
def short(salute):
    return _short(salute.motion, 41)  # 0.2 s


@pytest.mark.parametrize("p", [2.0, 3.0])
def test_hard_tracking_equals_per_node_static_optimum(salute, short, p):
    """Without activation dynamics and with q = q_d at the nodes, the dynamic optimum is the
    per-node static optimum at the same states (the note's Bellman argument)."""
    res = solve_collocation(salute.model, short, CollocationSettings(p=p, tracking="hard", intervals=8, **PLAIN))
    assert res.success, res.status
    fs = nodes_frame_problems(salute.model, res)
    static, _, _, conv = dual_newton(fs.A, fs.b, fs.ub, p=p)
    assert conv.all()
    assert np.abs(res.sigma_Ncm2 - static).max() < 1e-4  # N/cm^2, IPOPT tol 1e-8
    assert np.degrees(np.abs(res.q_rad - res.q_desired_rad)).max() < 1e-9


def test_defects_vanish_and_replay_starts_on_the_trajectory(salute, short):
    res = solve_collocation(salute.model, short, CollocationSettings(intervals=8, **PLAIN))
    assert res.success and res.max_violation < 1e-7
    drift = forward_replay(salute.model, res)
    assert np.abs(drift[1]).max() < 0.05  # first node after 25 ms: replay still on it


def test_schemes_agree_as_mesh_refines(salute):
    motion = _short(salute.motion, 21)  # 0.1 s
    gaps = []
    for intervals in (2, 4, 8):
        sols = [solve_collocation(salute.model, motion, CollocationSettings(
            tracking="hard", intervals=intervals, scheme=s, **PLAIN)) for s in ("trapezoidal", "hermite_simpson")]
        assert all(s.success for s in sols)
        gaps.append(np.abs(sols[0].sigma_Ncm2 - sols[1].sigma_Ncm2)[-1].max())
    assert gaps[2] < gaps[1] < gaps[0]


def test_activation_dynamics_changes_the_answer_and_stays_bounded(salute, short):
    res = solve_collocation(salute.model, short, CollocationSettings(intervals=8, activation_dynamics=True, **VM))
    assert res.success, res.status
    assert res.activation.min() >= -1e-8 and res.activation.max() <= 1 + 1e-8
    assert res.excitation is not None and res.excitation.shape == res.activation.shape
    plain = solve_collocation(salute.model, short, CollocationSettings(intervals=8, **PLAIN))
    assert plain.success and plain.excitation is None
    # the activations lag their excitations, so the stresses differ from the run without them
    assert np.abs(res.sigma_Ncm2 - plain.sigma_Ncm2).max() > 1e-3


def test_infeasible_load_is_a_failure_status_not_an_exception(salute, short):
    heavy = short.__class__(**{**short.__dict__, "f_hand_N": np.tile([0.0, -5000.0, 0.0], (short.n_frames, 1))})
    opts = CollocationSettings(tracking="hard", intervals=4, max_iter=100, **PLAIN)
    res = solve_collocation(salute.model, heavy, opts)
    assert not res.success
    # IPOPT's own name for how it failed
    assert res.status in ("Infeasible_Problem_Detected", "Maximum_Iterations_Exceeded", "Restoration_Failed",
                          "Search_Direction_Becomes_Too_Small", "Error_In_Step_Computation"), res.status


def test_bad_settings_name_valid_choices():
    with pytest.raises(ValueError, match="valid: trapezoidal, hermite_simpson"):
        CollocationSettings(scheme="euler")


@pytest.mark.parametrize("act, scheme, tracking", [
    (True, "trapezoidal", "weighted"), (False, "hermite_simpson", "weighted"), (True, "hermite_simpson", "hard")])
def test_assembled_derivatives_equal_casadi_ad_of_the_whole_nlp(salute, short, act, scheme, tracking):
    """grad_f, jac_g and hess_lag assembled from per-point blocks equal CasADi's own AD of the
    NLP expressions, at a random point with random multipliers."""
    tr = transcribe(salute.model, short, CollocationSettings(
        intervals=3, activation_dynamics=act, scheme=scheme, tracking=tracking, **VM))
    x, g, f = tr.nlp["x"], tr.nlp["g"], tr.nlp["f"]
    lam_f, lam_g = ca.MX.sym("lf"), ca.MX.sym("lg", g.numel())
    reference = ca.Function("ref", [x, lam_f, lam_g], [ca.gradient(f, x), ca.jacobian(g, x),
                                                        ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), x)[0])])
    rng = np.random.default_rng(7)
    x0 = tr.x0 + 0.05 * rng.standard_normal(tr.x0.size)
    lf, lg = 0.7, rng.standard_normal(g.numel())
    grad_ref, jac_ref, hess_ref = (np.asarray(ca.densify(v)) for v in reference(x0, lf, lg))
    grad = np.asarray(tr.derivative_functions["grad_f"](x0, [])[1]).ravel()
    jac = np.asarray(ca.densify(tr.derivative_functions["jac_g"](x0, [])[1]))
    hess = np.asarray(ca.densify(tr.derivative_functions["hess_lag"](x0, [], lf, lg)))
    for mine, ref in ((grad, grad_ref.ravel()), (jac, jac_ref), (hess, hess_ref)):
        assert np.abs(mine - ref).max() <= 1e-9 * max(1.0, np.abs(ref).max())
    assert np.abs(hess_ref).max() > 0 and np.abs(jac_ref).max() > 0


@pytest.mark.skipif(compiler() is None, reason="no C compiler: collocation runs its blocks in the VM")
def test_compiled_equals_vm_and_generic_ad(salute, short):
    """The benchmark's configuration (p = 2, activation dynamics) three ways: per-point blocks
    compiled to C, the same blocks in the VM, CasADi's AD of the whole graph."""
    sols = {d: solve_collocation(salute.model, short, CollocationSettings(
        intervals=8, activation_dynamics=True, derivatives=d)) for d in ("compiled", "vm", "casadi")}
    assert all(s.success for s in sols.values()), {d: s.status for d, s in sols.items()}
    assert sols["compiled"].info["derivatives"] == "compiled", sols["compiled"].info["derivatives"]
    for d in ("vm", "casadi"):
        assert abs(sols[d].cost - sols["compiled"].cost) <= 1e-9 * sols[d].cost
        assert np.abs(sols[d].sigma_Ncm2 - sols["compiled"].sigma_Ncm2).max() < 1e-6


@pytest.mark.skipif(compiler() is None, reason="no C compiler: collocation runs its blocks in the VM")
def test_every_p_shares_one_compiled_library_and_equals_the_vm(salute, short):
    """p is an input of the compiled point functions: dc_p2 and dc_p3 load one library (one C
    compile per model and dynamics, not one per criterion), and at p = 3 it gives the VM's answer."""
    base = {"intervals": 8, "activation_dynamics": True}
    two = solve_collocation(salute.model, short, CollocationSettings(p=2.0, **base))
    three = solve_collocation(salute.model, short, CollocationSettings(p=3.0, **base))
    vm = solve_collocation(salute.model, short, CollocationSettings(p=3.0, derivatives="vm", **base))
    assert two.success and three.success and vm.success, (two.status, three.status, vm.status)
    assert three.info["library"] == two.info["library"]
    assert three.info["compile_s"] == 0.0
    assert abs(three.cost - vm.cost) <= 1e-9 * vm.cost
    assert np.abs(three.sigma_Ncm2 - vm.sigma_Ncm2).max() < 1e-6


def test_the_point_effort_is_the_sum_of_abs_sigma_to_the_p(salute):
    """effort = sum |sigma|^p for any p, p an input: sigma^2 for p = 2 on either sign."""
    from solvers.trajectory.collocation import _point_functions

    funcs, _ = _point_functions(salute.model, CollocationSettings(activation_dynamics=False, **VM))
    point = funcs["colloc_point"]
    n, m = salute.model.data.n_dof, salute.model.data.n_muscles
    rng = np.random.default_rng(3)
    sigma = rng.uniform(-5.0, 40.0, m)
    w = np.concatenate([0.1 * rng.standard_normal(3 * n), sigma])
    for p in (2.0, 3.0, 2.5):
        out = point(w, np.zeros(3), np.zeros(n), p)
        assert np.asarray(out[4]).ravel() == pytest.approx(sigma)
        assert float(out[2]) == pytest.approx(np.sum(np.abs(sigma) ** p), rel=1e-12)
    # its Hessian at sigma = 0 exactly: 2 at p = 2 (sigma^2's), 0 at p = 3 (6 |sigma|), never NaN
    import casadi as ca

    ws = ca.SX.sym("w", w.size)
    for p, want in ((2.0, 2.0), (3.0, 0.0)):
        effort = point(ws, np.zeros(3), np.zeros(n), p)[2]
        at_zero = np.concatenate([w[: 3 * n], np.zeros(sigma.size)])
        h = np.asarray(ca.Function("h", [ws], [ca.hessian(effort, ws)[0]])(at_zero))[3 * n:, 3 * n:]
        assert np.isfinite(h).all() and np.allclose(np.diag(h), want) and np.allclose(h - np.diag(np.diag(h)), 0)


def test_p_below_two_or_infinite_is_refused_naming_it():
    for p in (0.5, 1.5, float("inf")):
        with pytest.raises(ValueError, match="p must be finite and >= 2"):
            CollocationSettings(p=p)


def test_failing_compiler_falls_back_to_the_vm(salute, short, tmp_path, monkeypatch):
    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    res = solve_collocation(salute.model, short, CollocationSettings(
        intervals=4, activation_dynamics=True, tau_activation_s=0.02))  # a key no other test compiled
    assert res.success, res.status
    assert res.info["derivatives"].startswith("vm (compiling failed"), res.info["derivatives"]


def test_bad_derivatives_setting_names_valid_choices():
    with pytest.raises(ValueError, match="valid: compiled, vm, casadi"):
        CollocationSettings(derivatives="jit")


def test_trajectory_rows_are_scored_against_the_desired_motion(tmp_path):
    """Hard tracking without activation dynamics: trapezoidal leaves an alternating mode in
    qd and qdd that the effort uses (nodes far from the desired frames' optimum while q is
    exact: flagged as a transcription artefact); the row still matches its own-state optimum."""
    import pandas as pd

    from bench.harness.cases import Case
    from bench.harness.run import run_cases
    from bench.harness.settings import default_settings
    from bench.harness.store import Store

    params = {"collocation.intervals": 40, "collocation.tracking": "hard",
              "collocation.activation_dynamics": False, "collocation.derivatives": "vm"}
    case = Case.make("salute", "dc_p2", "trapezoidal", "trajectory", params)
    run_cases([case], tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    row = pd.read_csv(tmp_path / "summary.csv").iloc[0]
    assert row["status"] == "ok" and abs(row["gap_p2_pct"]) < 1e-4  # its own states' optimum
    assert row["max_error_deg"] < 1e-6
    assert row["interior_nodes_off_desired_share"] > 0.5 and bool(row["transcription_artefact"])
    assert row["qdd_error_max_rad_s2"] > 1.0  # the alternating mode in qdd
    frames = Store(tmp_path).frames_table()
    assert {"opt_desired_p2", "gap_desired_p2_pct"} <= set(frames.columns)


@pytest.mark.parametrize("scheme", ["trapezoidal", "hermite_simpson"])
def test_prescribed_motion_without_activation_dynamics_is_the_static_qp_at_every_node(scheme):
    """q, qd, qdd prescribed and the kinematic defects dropped: each node is the static problem
    of the desired frame, so dc_p2 equals the exact QP there (DAQP-independent: our compiled
    dual Newton on the desired frames), both transcriptions."""
    from bench.harness.cases import Case, make_solver, run_case
    from bench.harness.settings import default_settings

    case = Case.make("salute", "dc_p2", scheme, "trajectory",
                     {"collocation.intervals": 40, "collocation.tracking": "prescribed",
                      "collocation.activation_dynamics": False, "collocation.derivatives": "vm",
                      "collocation.tol": 1e-10})
    run, skipped = run_case(case, default_settings(), {}, None)
    assert skipped is None and run.answer.extras["ipopt_status"] == "Solve_Succeeded"
    exact = make_solver("qp_bounded", "daqp").solve_frames(run.desired.A, run.desired.b, run.desired.lb,
                                                            run.desired.ub)
    assert all(s.value == "solved" for s in exact.status)
    assert np.abs(run.answer.sigma_Ncm2 - exact.sigma_Ncm2).max() <= 1e-6
