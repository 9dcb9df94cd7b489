"""The built-in arm's joint reactions (problems.arm.equations.ArmModel.joint_reactions) against a
Newton-Euler sum written independently: per joint, the momentum balance of the child's whole subtree,
with the bodies' poses from the model file by plain numpy rotations and their accelerations by central
differences along q(t) = q + qd t + qdd t^2 / 2 (no recursion, no CasADi, no code of the model's)."""

from __future__ import annotations

import numpy as np
import pytest

from problems.arm.equations import evaluate_batched, load_model
from problems.arm.model_data import DEFAULT_MODEL_FILE, load_model_data

DATA = load_model_data(DEFAULT_MODEL_FILE)


def _rodrigues(axis, angle):
    k = np.asarray(axis, dtype=float)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _poses(q, data=DATA):
    """{body: (R body -> thorax, origin in the thorax)}."""
    index = {c: i for i, c in enumerate(data.coordinates)}
    poses = {"thorax": (np.eye(3), np.zeros(3))}
    for body in data.bodies:
        r_p, o_p = poses[body.parent]
        rot = r_p @ body.orientation_in_parent
        for r in body.rotations:
            rot = rot @ _rodrigues(r.axis, q[index[r.coordinate]])
        poses[body.name] = (rot, o_p + r_p @ body.location_in_parent_m)
    return poses


def _subtree(name, data=DATA):
    out, grew = {name}, True
    while grew:
        grew = False
        for b in data.bodies:
            if b.parent in out and b.name not in out:
                out.add(b.name)
                grew = True
    return out


def _newton_euler_sum(q, qd, qdd, force_N, f_hand_N, h=1e-5, data=DATA):
    """Per body with a joint: (force, moment) its joint exerts on it, in its frame, at its origin."""
    DATA = data  # noqa: N806  (the model this sum is of)

    def at(t):
        return _poses(q + qd * t + 0.5 * qdd * t * t, data)

    def omega(t):  # angular velocity in the thorax, from R' R^T
        w = {}
        p0, pp, pm = at(t), at(t + h), at(t - h)
        for name in p0:
            skew = (pp[name][0] - pm[name][0]) / (2 * h) @ p0[name][0].T
            w[name] = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
        return w

    p0, pp, pm = at(0.0), at(h), at(-h)
    w0, wp, wm = omega(0.0), omega(h), omega(-h)
    g = np.asarray(DATA.gravity_m_s2)
    # external point forces on the bodies (thorax frame): each muscle's straight segments, the hand force
    points = []  # (body, point in the thorax, force in the thorax)
    for k, mus in enumerate(DATA.muscles):
        where = [(p.body, p0[p.body][1] + p0[p.body][0] @ p.location_m) for p in mus.points]
        for (ba, xa), (bb, xb) in zip(where[:-1], where[1:]):
            u = (xb - xa) / np.linalg.norm(xb - xa)
            points += [(ba, xa, force_N[k] * u), (bb, xb, -force_N[k] * u)]
    hand = DATA.hand_point
    points.append((hand.body, p0[hand.body][1] + p0[hand.body][0] @ hand.location_m, f_hand_N))
    out = {}
    for body in DATA.bodies:
        if not body.rotations:
            continue
        sub = _subtree(body.name, data)
        origin = p0[body.name][1]
        f_total, m_total = np.zeros(3), np.zeros(3)
        for b in DATA.bodies:
            if b.name not in sub:
                continue
            com = [p[b.name][1] + p[b.name][0] @ b.com_m for p in (pm, p0, pp)]
            a = (com[2] - 2 * com[1] + com[0]) / h**2
            inertia = p0[b.name][0] @ b.inertia_kgm2 @ p0[b.name][0].T
            alpha = (wp[b.name] - wm[b.name]) / (2 * h)
            f_b = b.mass_kg * (a - g)
            f_total += f_b
            m_total += np.cross(com[1] - origin, f_b) + inertia @ alpha + np.cross(w0[b.name], inertia @ w0[b.name])
        for b, x, f in points:
            if b in sub:
                f_total -= f
                m_total -= np.cross(x - origin, f)
        rot = p0[body.name][0]
        out[f"{body.name}_joint"] = (rot.T @ f_total, rot.T @ m_total)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_reactions_equal_a_newton_euler_sum_over_each_subtree(seed):
    """Any state, muscle forces, actuator torques and hand force: C_F F + C_tau tau + d equals the subtree
    momentum balance, with qdd from forward dynamics under those forces (to 1e-6 of the largest load)."""
    rng = np.random.default_rng(seed)
    model = load_model()
    lo, hi = DATA.ranges_rad[:, 0], DATA.ranges_rad[:, 1]
    q = lo + (hi - lo) * rng.uniform(0.2, 0.8, DATA.n_dof)
    qd = rng.normal(0, 1.5, DATA.n_dof)
    force = rng.uniform(0, 300, DATA.n_muscles)
    tau = rng.normal(0, 5, DATA.n_dof)
    f_hand = rng.normal(0, 30, 3)
    mass, bias, moment_arms, _, _ = evaluate_batched(model.frame_terms, q[None], qd[None], f_hand[None])
    qdd = np.linalg.solve(mass[0], moment_arms[0] @ force + tau + bias[0])
    c_f, c_tau, d = (np.asarray(x) for x in model.joint_reactions(q, qd, f_hand))
    ours = (c_f @ force + c_tau @ tau + d.ravel()).reshape(-1, 6)
    theirs = _newton_euler_sum(q, qd, qdd, force, f_hand)
    assert list(theirs) == list(model.joints)
    expected = np.array([np.concatenate(theirs[j]) for j in model.joints])
    scale = np.abs(expected).max()
    assert scale > 10.0  # a real load, not an empty comparison
    np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-6 * scale)


def test_the_moment_about_each_free_axis_is_what_the_actuator_on_it_supplies():
    """A joint transmits no moment about its own free axis except an actuator's torque there (Simbody
    counts applied mobility forces in a mobilizer's reaction): the ball-like shoulder transmits no moment
    at all without actuators, the elbow's and the forearm's only across their axes."""
    rng = np.random.default_rng(5)
    model = load_model()
    q = DATA.ranges_rad.mean(axis=1)
    qd = rng.normal(0, 1, DATA.n_dof)
    force = rng.uniform(0, 200, DATA.n_muscles)
    tau = rng.normal(0, 3, DATA.n_dof)
    c_f, c_tau, d = (np.asarray(x) for x in model.joint_reactions(q, qd, np.zeros(3)))
    passive = (c_f @ force + d.ravel()).reshape(-1, 6)
    driven = (c_f @ force + c_tau @ tau + d.ravel()).reshape(-1, 6)
    index = {c: i for i, c in enumerate(DATA.coordinates)}
    for row, body in zip(range(3), [b for b in DATA.bodies if b.rotations]):
        last = body.rotations[-1]
        scale = np.abs(passive[row]).max()
        assert abs(passive[row, 3:] @ last.axis) < 1e-9 * scale
        assert abs(driven[row, 3:] @ last.axis - tau[index[last.coordinate]]) < 1e-9 * max(scale, 1.0)
        if len(body.rotations) == 3:  # three independent axes: no moment passes at all
            assert np.abs(passive[row, 3:]).max() < 1e-9 * scale


def test_a_rows_joint_loads_on_the_salute_are_the_newton_euler_sum_of_its_own_forces(tmp_path):
    """Through the harness (bench run --csv): the exact optimum on the loaded salute carries, on every frame
    checked, the shoulder, elbow and forearm reactions of the Newton-Euler sum fed its muscle forces
    (stress x PCSA), the hand's load and the prescribed motion (the row satisfies A sigma = b, so forward
    dynamics under its forces is that motion); in N only (the arm is a limb: no body weight), exported in
    OpenSim's ReactionLoads layout."""
    import json

    import pandas as pd

    from bench.cli import main
    from problems.opensim.io import read_storage
    from problems.registry import get_problem

    out = tmp_path / "run"
    assert main(["run", "--problem", "salute_loaded", "--solver", "qp_bounded", "--csv", "--out", str(out)]) == 0
    row = pd.read_csv(out / "summary.csv").iloc[0]
    frames = pd.read_csv(out / "frames.csv")
    assert row["status"] == "ok" and np.isnan(row["joint_load_peak_BW"]) and np.isnan(row["body_mass_kg"])
    motion = get_problem("salute_loaded").motion
    model = load_model()
    per = json.loads(row["joint_loads"])
    assert list(per) == list(model.joints)
    peak = max(v["peak_N"] for v in per.values())
    assert row["joint_load_peak_N"] == pytest.approx(peak)
    _, names, t_force, force_N = read_storage(next(p for p in (out / "sto").glob("*_force.sto")))
    assert np.allclose(t_force, frames["t_s"]) and names == list(DATA.muscle_names)  # its force file, as SO's
    for f in np.linspace(0, len(frames) - 1, 7).astype(int):
        theirs = _newton_euler_sum(motion.q_rad[f], motion.qd_rad_s[f], motion.qdd_rad_s2[f], force_N[f],
                                   motion.f_hand_N[f])
        for joint, (force, moment) in theirs.items():
            ours = frames.loc[f, [f"jr_{joint}_{c}_N" for c in ("fx", "fy", "fz")]
                              + [f"jr_{joint}_{c}_Nm" for c in ("mx", "my", "mz")]].to_numpy(dtype=float)
            np.testing.assert_allclose(ours, np.concatenate([force, moment]), rtol=0, atol=1e-5 * peak)
    for joint, entry in per.items():
        resultant = frames[f"jr_{joint}_F_N"].to_numpy()
        assert entry["peak_N"] == pytest.approx(resultant.max()) and np.isnan(entry["peak_BW"])
    exported = next((out / "sto").glob("*_JointReaction_ReactionLoads.sto"))
    _, labels, t_sto, data = read_storage(exported)
    body = per["ulna_joint"]["body"]
    column = data[:, labels.index(f"ulna_joint_on_{body}_in_{body}_fy")]
    np.testing.assert_allclose(column, frames["jr_ulna_joint_fy_N"].to_numpy()[:len(t_sto)], rtol=1e-7, atol=1e-6)


@pytest.mark.skipif(not __import__("problems.opensim.tool", fromlist=["available"]).available(),
                    reason="OpenSim is not installed (pip install opensim)")
def test_the_arms_reactions_equal_opensim_joint_reaction_on_the_exported_model(tmp_path):
    """A third implementation: the arm exported as an OpenSim model (PathActuators on our paths, the hand load as
    an ExternalForce), OpenSim 4.6's JointReaction fed the row's force file and a states file of our q, q'
    equals our shoulder, elbow and forearm reactions to 1e-6 of the peak."""
    import pandas as pd

    from bench.cli import main
    from problems.arm.osim_export import write_osim
    from problems.opensim import tool as opensim_tool
    from problems.opensim.io import read_storage, write_external_loads
    from problems.registry import get_problem

    out = tmp_path / "run"
    assert main(["run", "--problem", "salute_loaded", "--solver", "qp_bounded", "--csv", "--out", str(out)]) == 0
    frames = pd.read_csv(out / "frames.csv")
    motion = get_problem("salute_loaded").motion
    write_osim(DATA, tmp_path / "arm.osim", actuators="path_actuators")
    hand = DATA.hand_point
    write_external_loads(tmp_path / "hand.xml", motion.t_s, motion.f_hand_N, hand.body, hand.location_m)
    np.savez(tmp_path / "states.npz", t=motion.t_s, q=motion.q_rad, qd=motion.qd_rad_s,
             dofs=np.array(DATA.coordinates, dtype=str))
    forces = next(p for p in (out / "sto").glob("*_force.sto"))
    opensim_tool.run("joint_reaction", "--model", str(tmp_path / "arm.osim"), "--states", str(tmp_path / "states.npz"),
                     "--forces", str(forces), "--external-loads", str(tmp_path / "hand.xml"),
                     "--out", str(tmp_path / "jr"))
    _, labels, t_jr, theirs = read_storage(tmp_path / "jr" / "model_JointReaction_ReactionLoads.sto")
    at = [int(np.argmin(np.abs(frames["t_s"].to_numpy() - t))) for t in t_jr]
    assert np.abs(frames["t_s"].to_numpy()[at] - t_jr).max() < 1e-6 and len(at) > 500
    model = load_model()
    worst, peak = 0.0, 0.0
    for joint, body in zip(model.joints, [b.name for b in DATA.bodies if b.rotations]):
        cols = [labels.index(f"{joint}_on_{body}_in_{body}_{c}") for c in ("fx", "fy", "fz", "mx", "my", "mz")]
        ours = frames[[f"jr_{joint}_{c}_N" for c in ("fx", "fy", "fz")]
                      + [f"jr_{joint}_{c}_Nm" for c in ("mx", "my", "mz")]].to_numpy()[at]
        worst = max(worst, float(np.abs(ours - theirs[:, cols]).max()))
        peak = max(peak, float(np.abs(theirs[:, cols]).max()))
    print(f"largest difference {worst:.3g} N or N m of a {peak:.4g} peak ({worst / peak:.2g})")
    assert peak > 100.0 and worst < 1e-6 * peak, (worst, peak)


def test_a_native_models_joint_loads_use_its_own_max_stress(tmp_path):
    """A model of our format from files whose max isometric stress is not the arm's (the tiny 2-DOF model at
    62.78 N/cm^2): its rows' muscle forces are sigma x PCSA (its force file) and their joint loads the
    Newton-Euler sum of those forces, not twice them."""
    import json
    from pathlib import Path

    import pandas as pd

    from bench.cli import main
    from problems.arm.model_data import load_model_data
    from problems.files.native_problem import NativeSource, native_problem
    from problems.opensim.io import read_storage

    here = Path(__file__).parent / "data"
    raw = json.loads((here / "tiny2dof.json").read_text())
    raw["max_isometric_stress_Ncm2"] = 62.78
    (tmp_path / "strong.json").write_text(json.dumps(raw))
    (tmp_path / "p.toml").write_text(f'[[problem]]\nname = "strong"\nmodel = "{tmp_path / "strong.json"}"\n'
                                     f'motion = "{here / "tiny2dof_reach.mot"}"\n')
    out = tmp_path / "run"
    assert main(["run", "--problem-file", str(tmp_path / "p.toml"), "--solver", "qp_bounded", "--csv",
                 "--out", str(out)]) == 0
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["status"] == "ok", row["message"]
    frames = pd.read_csv(out / "frames.csv")
    data = load_model_data(tmp_path / "strong.json")
    assert data.max_stress_Ncm2 == 62.78
    motion = native_problem("strong", NativeSource.make(str(tmp_path / "strong.json"),
                                                        str(here / "tiny2dof_reach.mot"))).motion
    _, names, t_force, force_N = read_storage(next((out / "sto").glob("*_force.sto")))
    _, snames, _, stress = read_storage(next((out / "sto").glob("*_stress_Ncm2.sto")))
    np.testing.assert_allclose(force_N, stress[:, [snames.index(n) for n in names]] * data.pcsa_cm2, rtol=1e-9)
    joints = [f"{b.name}_joint" for b in data.bodies if b.rotations]
    peak = float(row["joint_load_peak_N"])
    assert peak > 1.0
    for f in np.linspace(0, len(frames) - 1, 5).astype(int):
        k = int(np.argmin(np.abs(motion.t_s - frames["t_s"][f])))
        theirs = _newton_euler_sum(motion.q_rad[k], motion.qd_rad_s[k], motion.qdd_rad_s2[k], force_N[f],
                                   motion.f_hand_N[k], data=data)
        for joint in joints:
            ours = frames.loc[f, [f"jr_{joint}_{c}_N" for c in ("fx", "fy", "fz")]
                              + [f"jr_{joint}_{c}_Nm" for c in ("mx", "my", "mz")]].to_numpy(dtype=float)
            np.testing.assert_allclose(ours, np.concatenate(theirs[joint]), rtol=0, atol=1e-5 * peak)
