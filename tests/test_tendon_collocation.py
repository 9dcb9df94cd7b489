"""Compliant tendons: OpenSim's DeGrooteFregly2016 equations in problems.opensim.dgf against closed forms and
against OpenSim's own residual, the static capacity at equilibrium, and MocoInverse with implicit tendon
compliance beside our collocation on the same problem (solvers.trajectory.tendon_collocation)."""

from __future__ import annotations

import numpy as np
import pytest

from problems.opensim import dgf


def _params(m: int = 1, **over) -> dict:
    base = {"max_isometric_force_N": 1000.0, "optimal_fiber_length_m": 0.1, "tendon_slack_length_m": 0.2,
            "pennation_angle_at_optimal_rad": 0.3, "max_contraction_velocity_per_s": 10.0,
            "tendon_strain_at_one_norm_force": 0.049, "passive_fiber_strain_at_one_norm_force": 0.6,
            "active_force_width_scale": 1.0, "fiber_damping": 0.0, "ignore_passive_fiber_force": 0.0}
    base.update(over)
    return {k: np.full(m, float(v)) for k, v in base.items()}


def test_at_slack_tendon_and_optimal_fibre_the_residual_is_its_closed_form():
    """Tendon at its slack length (F~t = 0: the curve passes through 0 at zero strain), the fibre at its
    optimal length and still: f_L = f_V = 1, cos(alpha) = cos(alpha_opt), so the residual is
    -(a + f_PE(1)) cos(alpha_opt) with f_PE(1) = (1 - offset) / (e^4 - offset), offset = e^(4 (0.2 - 1) / 0.6)."""
    par = _params()
    alpha = 0.3
    lmt = np.array([[0.2 + 0.1 * np.cos(alpha)]])
    zero = np.zeros((1, 1))
    offset = np.exp(4.0 * (0.2 - 1.0) / 0.6)
    f_pe = (1.0 - offset) / (np.exp(4.0) - offset)
    for a in (0.0, 0.37, 1.0):
        r = dgf.equilibrium_residual(par, lmt, zero, np.full((1, 1), a), zero, zero)
        assert r[0, 0] == pytest.approx(-(a + f_pe) * np.cos(alpha), abs=1e-12)
    terms = dgf.fibre_terms(par, lmt, zero, zero, zero)
    assert terms["norm_fiber_length"][0, 0] == pytest.approx(1.0, abs=1e-12)
    assert terms["gain_N"][0, 0] == pytest.approx(1000.0 * np.cos(alpha), rel=1e-12)
    no_passive = dgf.fibre_terms(_params(ignore_passive_fiber_force=1.0), lmt, zero, zero, zero)
    assert no_passive["passive_N"][0, 0] == 0.0


def test_the_force_velocity_curve_passes_through_its_anchors():
    """A straight fibre (no pennation) shortening at its maximum speed produces no active force (f_V(-1) = 0);
    the tendon at F~t = 1 is 1 + strain long (the tendon curve's definition of the strain parameter)."""
    par = _params(pennation_angle_at_optimal_rad=0.0)
    lmt = np.array([[0.2 + 0.1]])
    zero = np.zeros((1, 1))
    fast = dgf.fibre_terms(par, lmt, np.array([[-1.0]]), zero, zero)  # v_max l_opt = 1 m/s
    assert fast["norm_fiber_velocity"][0, 0] == pytest.approx(-1.0, abs=1e-12)
    assert fast["gain_N"][0, 0] == pytest.approx(0.0, abs=1e-9)
    one = np.ones((1, 1))
    stretched = dgf.fibre_terms(par, np.array([[0.2 * 1.049 + 0.1]]), zero, one, zero)
    assert stretched["norm_fiber_length"][0, 0] == pytest.approx(1.0, abs=1e-12)  # the tendon took 0.2 x 0.049


def _arm26():
    from problems.files.shared_data import WHERE, shared_root
    from problems.opensim import tool as opensim_tool

    if not opensim_tool.available():
        pytest.skip("OpenSim is not installed (pip install opensim): the residual to compare with is OpenSim's")
    arm26 = shared_root() / "opensim-models" / "arm26"
    if not (arm26 / "arm26.osim").is_file():
        pytest.skip(f"OpenSim's arm26 example is not at {arm26} " + WHERE)
    return opensim_tool, arm26


@pytest.mark.parametrize("passive, damping", [(0, 0.0), (1, 0.0), (1, 0.01)])
def test_our_equilibrium_residual_is_opensims(tmp_path, passive, damping):
    """At random states of arm26's muscles as DeGrooteFregly2016 with compliant tendons (passive fibre force
    off and on; fibre damping 0 and, as walk3d's and the knee patient's muscles carry, 0.01), our residual
    equals OpenSim's calcEquilibriumResidual to 1e-12."""
    import re

    tool, arm26 = _arm26()
    model = tmp_path / "dgf.osim"
    tool.run("dgf_model", "--model", str(arm26 / "arm26.osim"), "--tendon", "compliant", "--passive", str(passive),
             "--out", str(model))
    text, count = re.subn(r"<fiber_damping>[^<]*<", f"<fiber_damping>{damping!r}<", model.read_text())
    assert count == 6
    model.write_text(text)
    probe = tmp_path / "probe.npz"
    one = np.full((1, 6), 0.5)
    np.savez(tmp_path / "s.npz", lmt=one, vmt=0 * one, a=one, ft=one, dft=0 * one)
    tool.run("dgf_residual", "--model", str(model), "--states", str(tmp_path / "s.npz"), "--out", str(probe))
    par = dict(np.load(probe))
    rng = np.random.default_rng(7)
    shape = (50, 6)
    lopt, lts = par["optimal_fiber_length_m"], par["tendon_slack_length_m"]
    states = {"lmt": lts * (1 + rng.uniform(0, 0.04, shape)) + lopt * rng.uniform(0.6, 1.5, shape),
              "vmt": rng.uniform(-3, 3, shape) * lopt, "a": rng.uniform(0, 1, shape),
              "ft": rng.uniform(0.01, 1.5, shape), "dft": rng.uniform(-3, 3, shape)}
    np.savez(tmp_path / "s.npz", **states)
    tool.run("dgf_residual", "--model", str(model), "--states", str(tmp_path / "s.npz"), "--out", str(probe))
    theirs = dict(np.load(probe))
    assert bool(theirs["ignore_passive_fiber_force"].all()) is (passive == 0)
    assert np.all(theirs["fiber_damping"] == damping)
    ours = dgf.equilibrium_residual(theirs, **states)
    assert np.abs(theirs["residual"]).max() > 0.1  # states off equilibrium: the comparison means something
    assert np.abs(ours - theirs["residual"]).max() <= 1e-12


def test_the_static_capacity_with_compliant_tendons_is_the_equilibrium_at_full_activation(tmp_path):
    """The frame builder's capacity on a compliant model: the tendon force at equilibrium with the tendon
    steady at activation 1 and at 0 (OpenSim's residual solved in the child); our residual there is 0."""
    tool, arm26 = _arm26()
    model = tmp_path / "dgf.osim"
    tool.run("dgf_model", "--model", str(arm26 / "arm26.osim"), "--tendon", "compliant", "--passive", "1",
             "--out", str(model))
    tool.run("frames", "--model", str(model), "--motion", str(arm26 / "arm26_InverseKinematics.mot"),
             "--lowpass-hz", "6", "--capacity", "tendon_force", "--out", str(tmp_path / "terms.npz"))
    terms = dict(np.load(tmp_path / "terms.npz"))
    par = {k: terms[f"dgf_{k}"] for k in dgf.PARAMETERS}
    f_max = par["max_isometric_force_N"]
    at_zero = terms["tendon_force_at_zero_N"] / f_max
    at_one = (terms["active_force_N"] + terms["tendon_force_at_zero_N"]) / f_max
    zero = np.zeros_like(at_one)
    for a, ft in ((1.0, at_one), (0.0, at_zero)):
        r = dgf.equilibrium_residual(par, terms["L"], terms["Ldot"], np.full_like(ft, a), ft, zero)
        assert np.abs(r[ft > 0]).max() <= 1e-9
    assert (terms["active_force_N"] > 0).all()


def test_beside_mocoinverse_with_compliant_tendons(tmp_path):
    """MocoInverse on arm26 with implicit tendon compliance (converged to 1e-6, 1 N m reserves) is certified
    at its own fibre states, and our Hermite-Simpson collocation on its problem (its mesh and midpoints, its
    objective with the tendon force's derivative term, its activation dynamics) gives its objective to 1e-3
    relative and its tendon forces to 1e-2 of the peak."""
    _, arm26 = _arm26()
    import pandas as pd

    from bench.cli import main

    assert main(["run", "--osim", str(arm26 / "arm26.osim"), "--motion", str(arm26 / "arm26_InverseKinematics.mot"),
                 "--lowpass-hz", "6", "--no-plots", "--solver", "moco_inverse", "--set", "opensim.moco_tolerance=1e-6",
                 "--set", "opensim.moco_reserves_Nm=1", "--set", "opensim.moco_tendon=compliant",
                 "--out", str(tmp_path / "m")]) == 0
    row = pd.read_csv(tmp_path / "m" / "summary.csv").iloc[0]
    assert row["status"] == "ok", row["message"]
    assert row["tendon"] == "compliant"
    assert row["dc_same_status"] == "Solve_Succeeded"
    assert abs(row["dc_same_objective_rel"]) <= 1e-3
    assert row["dc_same_force_diff_of_peak"] <= 1e-2


def test_dc_rows_with_compliant_tendons_on_a_users_model(tmp_path):
    """``collocation.tendon = compliant`` on arm26's files: dc_p2's row is certified on the frames it faced (its
    own fibre states), says its tendons, and at no point asks more of a muscle than its capacity there."""
    _, arm26 = _arm26()
    import pandas as pd

    from bench.cli import main

    assert main(["run", "--osim", str(arm26 / "arm26.osim"), "--motion", str(arm26 / "arm26_InverseKinematics.mot"),
                 "--lowpass-hz", "6", "--solver", "dc_p2", "--set", "collocation.tendon=compliant",
                 "--out", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "tendon_compliance_arm26_dc_p2_trapezoidal.png").is_file()
    row = pd.read_csv(tmp_path / "c" / "summary.csv").iloc[0]
    assert row["status"] == "ok", row["message"]
    assert row["tendon"] == "compliant"
    assert row["constraint_violation_max"] <= 1e-8
    # beside it the same muscles with rigid tendons: compared muscle by muscle, in a figure
    assert row["rigid_status"] == "Solve_Succeeded"
    assert row["tendon_rigid_diff_muscle"] in {"TRIlong", "TRIlat", "TRImed", "BIClong", "BICshort", "BRA"}
    assert 0 <= row["tendon_rigid_diff_of_peak"] < 1


def test_compliant_tendons_are_refused_on_our_own_model():
    """The arm's collocation has the skeleton in its NLP and rigid tendons: compliant ones are refused, naming
    the setting."""
    from bench.harness.settings import Settings
    from problems.registry import get_problem
    from solvers.registry import get_method

    settings = Settings().with_overrides({"collocation.tendon": "compliant"})
    with pytest.raises(ValueError, match="collocation.tendon"):
        get_method("dc_p2").run(get_problem("salute"), "trapezoidal", "trajectory", settings, None)


def _solve_both(tmp_path, arm26, tool, strain: float | None, rate_weight: float = 0.0):
    """Compliant and rigid tendons on arm26's muscles (DeGrooteFregly2016, passive force off), the compliant
    model's tendon strain at F_max replaced by ``strain``, the tendon force's derivative weighted by
    ``rate_weight`` (the rigid answer has no such term): the two answers' tendon forces (F, m)."""
    import re

    from problems.arm.model_data import load_model_data
    from problems.opensim.problem import static_frames
    from solvers.trajectory.collocation_settings import CollocationSettings
    from solvers.trajectory.frames_collocation import solve_on_frames
    from solvers.trajectory.tendon_collocation import MuscleTendon, solve_compliant

    out = {}
    for tendon in ("compliant", "rigid"):
        model = tmp_path / f"{tendon}.osim"
        tool.run("dgf_model", "--model", str(arm26 / "arm26.osim"), "--tendon", tendon, "--out", str(model))
        if tendon == "compliant" and strain is not None:
            text = re.sub(r"<tendon_strain_at_one_norm_force>[^<]*<", f"<tendon_strain_at_one_norm_force>{strain!r}<",
                          model.read_text())
            model.write_text(text)
        tool.run("frames", "--model", str(model), "--motion", str(arm26 / "arm26_InverseKinematics.mot"),
                 "--lowpass-hz", "6", "--capacity", "tendon_force", "--out", str(tmp_path / f"{tendon}.npz"))
        terms = dict(np.load(tmp_path / f"{tendon}.npz"))
        raw, passive0, static, _ = static_frames(terms, load_model_data().max_stress_Ncm2)
        static = static.problems()
        settings = CollocationSettings(tendon=tendon, activation_smoothing=0.1, tendon_force_rate_weight=rate_weight)
        if tendon == "compliant":
            res = solve_compliant(static, passive0, MuscleTendon.from_terms(terms), raw.pcsa_cm2, settings)
            assert res.success and res.max_violation <= 1e-8
            out[tendon] = res.info["norm_tendon_force"] * terms["max_isometric_force_N"][None, :]
        else:
            res = solve_on_frames(static, settings)
            assert res.success
            out[tendon] = (res.sigma_Ncm2[:, :6] + passive0) * raw.pcsa_cm2[None, :]
    return out["compliant"], out["rigid"]


def test_a_stiffer_tendon_brings_the_compliant_answer_to_the_rigid_one(tmp_path):
    """The rigid tendon is the compliant one's limit: with the tendon's strain at F_max cut from arm26's 0.033
    to 1e-3 and 1e-5 the compliant answer's tendon forces come closer and closer to the rigid answer's, within
    1e-3 of its peak at 1e-5 (same objective without the derivative's term, points, activation dynamics)."""
    tool, arm26 = _arm26()
    gaps = []
    for strain in (None, 1e-3, 1e-5):
        compliant, rigid = _solve_both(tmp_path, arm26, tool, strain)
        gaps.append(np.abs(compliant - rigid).max() / np.abs(rigid).max())
    assert gaps[2] < gaps[1] < gaps[0]
    assert gaps[2] <= 1e-3, gaps
