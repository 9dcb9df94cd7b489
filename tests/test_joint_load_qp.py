"""qp_joint_load (solvers/joint_load.py): min sum sigma^2 + w |F/BW|^2 on a problem's frames, F the joint's
reaction force as an affine map of the forces.  On random frames with a random map (no OpenSim needed: the map
is given), its answer equals an independent solve of the same QP by CVXPY, both of its backends agree, w = 0 is
the exact bounded p = 2 optimum, and the load falls as w grows."""

from dataclasses import dataclass

import numpy as np
import pytest

from bench.harness.settings import Settings
from problems.frames import Frames
from problems.joint_loads import ReactionMap
from problems.random_frames import MAX_STRESS_NCM2, random_frames
from solvers.joint_load import JointLoadQP
from solvers.kernels.dual_newton import solve_dual

N, M, FRAMES, MASS_KG = 3, 9, 6, 70.0


@dataclass
class _Loads:
    rmap: ReactionMap
    body_mass_kg: float = MASS_KG
    contact: object = None

    def at(self, frames, dofs):
        return self.rmap


@dataclass(frozen=True)
class _Problem:
    name: str
    fs: Frames
    source: object = "files"

    def frames(self):
        return self.fs


def _case(seed: int = 3):
    rf = random_frames(N, M, FRAMES, seed=seed)
    rng = np.random.default_rng(seed)
    muscles = tuple(f"m{j}" for j in range(M))
    fs = Frames(t_s=np.arange(FRAMES) * 0.01, q_rad=np.zeros((FRAMES, N)), qd_rad_s=np.zeros((FRAMES, N)),
                qdd_rad_s2=np.zeros((FRAMES, N)), f_hand_N=np.zeros((FRAMES, 3)), A=rf.A, b=rf.b, lb=rf.lb, ub=rf.ub,
                muscles=muscles, dofs=tuple(f"q{i}" for i in range(N)))
    f_max = rng.uniform(200.0, 2000.0, M)  # N: force per unit control
    order = rng.permutation(M)  # the map lists the actuators in its own order
    C = rng.normal(0.0, 1.0, (FRAMES, 2, 6, M))
    d = rng.normal(0.0, 300.0, (FRAMES, 2, 6))
    rmap = ReactionMap(t_s=fs.t_s, C=C[..., order], d=d, point=np.zeros((FRAMES, 2, 3)), joints=("hip", "knee"),
                       bodies=("femur", "tibia"), actuators=tuple(muscles[j] for j in order),
                       force_per_unit_control=f_max[order], mass_kg=80.0)
    per_sigma = C[:, 1, :3, :] * (f_max / MAX_STRESS_NCM2)  # N of the knee per N/cm^2 of each muscle
    return fs, rmap, per_sigma, d[:, 1, :3]


def _run(monkeypatch, fs, rmap, backend: str, weight: float):
    import problems.registry as registry

    monkeypatch.setattr(registry, "joint_loads_of", lambda name, params, files: _Loads(rmap))
    settings = Settings().with_overrides({"joint_load.weight": weight, "joint_load.joint": "knee"})
    return JointLoadQP().run(_Problem("p", fs), backend, "open_loop", settings, None)


def _cvxpy(fs, per_sigma, d, weight):
    import cvxpy as cp

    bw = MASS_KG * 9.81
    out = []
    for f in range(fs.n_frames):
        x = cp.Variable(M)
        cost = cp.sum_squares(x) + weight / bw ** 2 * cp.sum_squares(per_sigma[f] @ x + d[f])
        cp.Problem(cp.Minimize(cost), [fs.A[f] @ x == fs.b[f], x >= fs.lb[f], x <= fs.ub[f]]).solve(
            solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        out.append(x.value)
    return np.array(out)


@pytest.mark.parametrize("weight", [0.0, 1e3, 1e5])
def test_the_joint_load_qp_equals_an_independent_solve_and_its_backends_agree(monkeypatch, weight):
    fs, rmap, per_sigma, d = _case()
    runs = {b: _run(monkeypatch, fs, rmap, b, weight) for b in ("daqp", "clarabel")}
    ref = _cvxpy(fs, per_sigma, d, weight)
    scale = np.abs(ref).max()
    for b, run in runs.items():
        assert np.abs(run.answer.sigma_Ncm2 - ref).max() < 1e-5 * scale, b
        assert run.answer.extras["kkt_joint_load_max"] < 1e-7, b
        assert np.abs(np.einsum("fnm,fm->fn", fs.A, run.answer.sigma_Ncm2) - fs.b).max() < 1e-8
    if weight == 0.0:  # the exact bounded p = 2 optimum
        exact, *_ = solve_dual(fs.A, fs.b, fs.ub, p=2.0, lb=fs.lb)
        assert np.abs(runs["daqp"].answer.sigma_Ncm2 - exact).max() < 1e-6 * scale


def test_the_knee_load_falls_and_the_stresses_rise_as_the_weight_grows(monkeypatch):
    fs, rmap, per_sigma, d = _case()
    loads, costs = [], []
    for weight in (0.0, 1e2, 1e4, 1e6):
        sigma = _run(monkeypatch, fs, rmap, "daqp", weight).answer.sigma_Ncm2
        loads.append(np.linalg.norm(np.einsum("fcm,fm->fc", per_sigma, sigma) + d, axis=1).sum())
        costs.append(np.sum(sigma ** 2))
    assert all(a >= b - 1e-9 for a, b in zip(loads, loads[1:])) and loads[-1] < loads[0]
    assert all(a <= b + 1e-9 for a, b in zip(costs, costs[1:]))


def test_an_unknown_joint_is_refused_naming_the_problems_joints(monkeypatch):
    import problems.registry as registry
    from problems.errors import UsageError

    fs, rmap, _, _ = _case()
    monkeypatch.setattr(registry, "joint_loads_of", lambda name, params, files: _Loads(rmap))
    settings = Settings().with_overrides({"joint_load.weight": 1.0, "joint_load.joint": "ankle"})
    with pytest.raises(UsageError, match="joint 'ankle' is not among the problem's joints \\(hip, knee\\)"):
        JointLoadQP().run(_Problem("p", fs), "daqp", "open_loop", settings, None)


def test_so_criterion_is_a_kkt_point_of_sos_weighted_problem_on_the_salute():
    """so_criterion (SO's sum a^2, a = sigma / u: u a muscle's deliverable stress, an actuator's sigma_max) on the
    salute: every frame certified and stationary for that weighted criterion (grad 2 sigma / u^2; KKT residual
    below 1e-9 with the bound multipliers' signs), and no frame cheaper under it than the answer."""
    from problems.registry import get_problem
    from solvers.base import certify, kkt_residual
    from solvers.static_methods import SOCriterion

    problem = get_problem("salute")
    fs = problem.frames()
    run = SOCriterion().run(problem, "dual_newton", "open_loop", Settings(), None)
    sigma = run.answer.sigma_Ncm2
    _, _, ok = certify(fs.A, fs.b, fs.lb, fs.ub, sigma)
    assert ok.all()
    u = SOCriterion.scale(fs)
    assert kkt_residual(fs.A, sigma, fs.lb, fs.ub, 2 * sigma / u ** 2).max() < 1e-9
    # against the plain p = 2 optimum (feasible for the same constraints): never cheaper under SO's criterion
    plain, *_ = solve_dual(fs.A, fs.b, fs.ub, p=2.0, lb=fs.lb)
    assert (np.sum((sigma / u) ** 2, axis=1) <= np.sum((plain / u) ** 2, axis=1) * (1 + 1e-9) + 1e-12).all()
