"""``bench scale``: random frames built like ours are feasible, every timed point is certified,
budgets stop a backend, slopes are fitted from the points."""

import numpy as np
import pandas as pd
import pytest

from bench.studies import scale
from problems.random_frames import random_frames
from solvers.kernels.dual_newton_compiled import dual_newton_compiled


def test_random_frames_are_feasible_and_shaped_like_ours():
    for n, m in ((2, 6), (5, 30), (12, 120), (40, 300)):
        r = random_frames(n, m, 50, seed=4)
        assert r.A.shape == (50, n, m) and r.ub.shape == (50, m)
        np.testing.assert_allclose(np.einsum("fnm,fm->fn", r.A, r.sigma_feasible_Ncm2), r.b, atol=1e-9)
        assert (r.sigma_feasible_Ncm2 >= 0).all() and (r.sigma_feasible_Ncm2 <= r.ub).all()
        assert (np.linalg.matrix_rank(r.A) == n).all()
        _, _, _, conv = dual_newton_compiled(r.A, r.b, r.ub, lb=r.lb)
        assert conv.all()


def test_chunks_continue_one_motion():
    whole = random_frames(5, 30, 10, seed=2)
    tail = random_frames(5, 30, 4, seed=2, start=6)
    np.testing.assert_array_equal(whole.A[6:], tail.A)


def test_sweep_times_certifies_and_stops_at_the_budget():
    methods = [("qp_bounded", "dual_newton"), ("pinv", "numba")]
    rows = scale._sweep("frames", "F", [(5, 30, f) for f in (50, 100, 200, 400)], methods, budget_s=60.0,
                        progress=lambda msg: None)
    df = pd.DataFrame(rows)
    assert (df["status"] == "ok").all() and (df["frames_certified"] == df["F"]).all()
    sl = scale.slopes(df)
    assert set(sl["method"]) == {"qp_bounded", "pinv"} and (sl["points"] == 4).all()
    assert np.isfinite(sl["slope"]).all()  # how fast time grows is `bench scale`'s to judge, not a test's
    tight = pd.DataFrame(scale._sweep("frames", "F", [(5, 30, f) for f in (50, 100, 200)],
                                      [("qp_bounded", "dual_newton_numpy")], budget_s=1e-9,
                                      progress=lambda msg: None))
    assert list(tight["status"]) == ["ok", "not run", "not run"]
    assert "budget" in tight["note"].iloc[1]


def test_a_backend_whose_warm_up_overruns_the_budget_stops_its_sweep_at_once(monkeypatch):
    """HiGHS never finished the actuator-heavy 23 x 121 frames (a quick `bench scale` sat in its warm-up for
    over 10 minutes): a warm-up over the budget is a 'not run' row for that point and the method's larger
    ones, and the sweep goes on with the next method."""
    import time

    class Slow:
        def setup(self, n, m):
            pass

        def solve_frames(self, A, b, lb, ub):
            time.sleep(0.1)

    real = scale._solver
    monkeypatch.setattr(scale, "_solver", lambda name, backend: ((Slow(), None) if name == "slow"
                                                                  else real(name, backend)))
    monkeypatch.setattr(scale, "WARM_UP_FLOOR_S", 0.0)
    rows = pd.DataFrame(scale._sweep("frames", "F", [(5, 30, f) for f in (50, 100)],
                                     [("slow", "any"), ("qp_bounded", "dual_newton")], budget_s=0.03,
                                     progress=lambda msg: None))
    slow, fast = rows[rows["method"] == "slow"], rows[rows["method"] == "qp_bounded"]
    assert list(slow["status"]) == ["not run", "not run"]
    assert "warm-up on 2 frames took" in slow["note"].iloc[0]
    assert fast["status"].iloc[0] == "ok"  # its set-up (a compile or a cache load) is not its warm-up


def test_highs_on_a_frame_it_never_finishes_gives_a_failed_frame_within_its_time_limit():
    """The frame HiGHS's QP solver ran on for 10 minutes (actuator-heavy 23 x 121) ends at its time limit as a
    frame that is not solved (or, should a later HiGHS solve it, as a certified one)."""
    import time

    from problems.random_frames import actuator_frames
    from solvers.base import Status, certify
    from solvers.kernels.qp import HIGHS_TIME_LIMIT_S, QPSolver, qpsolvers_backends

    if "highs" not in qpsolvers_backends():
        pytest.skip("HiGHS is not installed (qpsolvers lists no 'highs')")
    r = actuator_frames(23, 121, 1, seed=23139)
    solver = QPSolver(bounded=True, backend="highs")
    solver.setup(23, 121)
    t0 = time.perf_counter()
    out = solver.solve_frames(r.A, r.b, r.lb, r.ub)
    assert time.perf_counter() - t0 <= 4 * HIGHS_TIME_LIMIT_S
    if out.status[0] is Status.SOLVED:
        assert certify(r.A, r.b, r.lb, r.ub, out.sigma_Ncm2)[2].all()


def test_slopes_recover_a_known_power_law():
    """time = c x^k on every point gives slope k exactly; fewer than 3 points give none."""
    x = np.array([10, 20, 40, 80, 160])
    rows = [{"sweep": "frames", "axis": "F", "method": "a", "backend": "b", "x": xi, "time_s": 3e-4 * xi**1.25}
            for xi in x]
    rows += [{"sweep": "frames", "axis": "F", "method": "c", "backend": "d", "x": xi, "time_s": 1e-3 * xi}
             for xi in x[:2]]
    sl = scale.slopes(pd.DataFrame(rows))
    assert list(sl["method"]) == ["a"] and sl["slope"].iloc[0] == pytest.approx(1.25, abs=1e-12)


def test_plot_takes_a_frame_and_an_axes():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = scale._sweep("muscles", "m", [(5, m, 20) for m in (10, 30)], [("qp_bounded", "dual_newton")],
                        budget_s=60.0, progress=lambda msg: None)
    fig, ax = plt.subplots()
    scale.plot_sweep(ax, pd.DataFrame(rows), "m")
    assert len(ax.lines) == 1
    plt.close(fig)


def test_gait_frames_are_feasible_and_shaped_like_a_gait_model():
    from problems.random_frames import gait_frames

    for n, m in ((10, 28), (23, 100), (40, 120)):
        r = gait_frames(n, m, 30, seed=6)
        assert r.A.shape == (30, n, m)
        np.testing.assert_allclose(np.einsum("fnm,fm->fn", r.A, r.sigma_feasible_Ncm2), r.b,
                                   atol=1e-9 * np.abs(r.b).max())
        assert (r.sigma_feasible_Ncm2 >= r.lb).all() and (r.sigma_feasible_Ncm2 <= r.ub).all()
        actuators = np.isinf(r.ub[0])
        assert actuators.sum() == n and np.isinf(r.lb[0][actuators]).all()  # unbounded, one per joint
        assert (r.lb[0][~actuators] > 0).all()  # lb != 0, as with physiology on
        norms = np.linalg.norm(r.A[0], axis=0)
        assert norms.max() / norms.min() >= 1e4  # column scales spread over 1e4


def test_gait_sweep_rows_and_ratios_to_daqp():
    methods = [("qp_bounded", "dual_newton"), ("daqp_direct", "C library")]
    from problems.random_frames import gait_frames

    rows = scale._sweep("gait", "m", [(10, 28, 20), (23, 100, 20)], methods, budget_s=60.0,
                        progress=lambda msg: None, make=gait_frames)
    df = pd.DataFrame(rows)
    assert (df["status"] == "ok").all() and (df["frames_certified"] == 20).all()
    gr = scale.gait_ratios(df)
    assert len(gr) == 4 and (gr["certified_share"] == 1.0).all()
    daqp = gr[gr["method"] == "daqp_direct"]
    assert np.allclose(daqp["ratio_to_daqp"], 1.0)
    ours = gr[gr["method"] == "qp_bounded"].set_index(["n", "m"])["ratio_to_daqp"]
    frames = df.set_index(["method", "n", "m"])["time_per_frame_s"]
    assert ours[(23, 100)] == pytest.approx(frames[("qp_bounded", 23, 100)] / frames[("daqp_direct", 23, 100)])


def test_actuator_frames_are_feasible_and_shaped_like_a_running_model_with_reserves():
    """23 joints, 92 muscles, 6 residuals and 23 reserves (the 3-D running model's sizes): feasible by
    construction, residuals and reserves unbounded with columns 1e2-1e4 times below a median muscle's, muscles
    with lb = 1 % of ub, and at the exact optimum the reserves carry load and cross zero over the motion."""
    from problems.random_frames import actuator_frames
    from solvers.kernels.dual_newton import solve_dual

    n, m, frames = 23, 121, 120
    r = actuator_frames(n, m, frames, seed=5)
    assert r.A.shape == (frames, n, m)
    np.testing.assert_allclose(np.einsum("fnm,fm->fn", r.A, r.sigma_feasible_Ncm2), r.b, atol=1e-9 * np.abs(r.b).max())
    assert (r.sigma_feasible_Ncm2 >= r.lb).all() and (r.sigma_feasible_Ncm2 <= r.ub).all()
    free = np.isinf(r.ub[0])
    assert free.sum() == 6 + n and np.isinf(r.lb[0][free]).all() and (r.lb[0][~free] > 0).all()
    norms = np.linalg.norm(r.A[0], axis=0)
    ratio = np.median(norms[~free]) / norms[free]
    assert ratio.min() >= 0.5 and ratio.max() >= 1e3
    sigma, _, _, conv = solve_dual(r.A, r.b, r.ub, 2.0, r.lb)
    assert conv.all()
    reserves = sigma[:, -n:]
    assert (np.abs(reserves) > 1e-3).mean() > 0.5  # the optimum needs them
    assert (np.sign(reserves[1:]) != np.sign(reserves[:-1])).any()  # and they cross zero


def test_actuator_sweep_rows_and_ratios_to_daqp():
    from problems.random_frames import actuator_frames

    methods = [("qp_bounded", "dual_newton"), ("nlp_p3", "dual_newton"), ("daqp_direct", "C library")]
    rows = scale._sweep("actuators", "m", [(23, 121, 20)], methods, budget_s=60.0, progress=lambda msg: None,
                        make=actuator_frames)
    df = pd.DataFrame(rows)
    assert (df["status"] == "ok").all() and (df["frames_certified"] == 20).all()
    ar = scale.gait_ratios(df, "actuators")
    assert len(ar) == 3 and np.allclose(ar[ar["method"] == "daqp_direct"]["ratio_to_daqp"], 1.0)
    assert (ar["ratio_to_daqp"] > 0).all()
