"""Problem sources (problems/registry.py): one registry of where problems from files come from, the frames
files ``bench export`` writes read back as a problem, a new source as one module, and the one rule that
skips a method on a problem that lacks what it requires."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from problems.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]


def _stresses(out: Path, case_id: str, muscles) -> np.ndarray:
    from bench.harness.store import Store

    frames = Store(out).case_frames(case_id).sort_values("frame")
    return frames[[f"stress_{m}_Ncm2" for m in muscles]].to_numpy()


@pytest.fixture(scope="module")
def salute_frames(tmp_path_factory):
    """The salute's frames exported (as `bench export --frames` writes them), and a problem file for them."""
    folder = tmp_path_factory.mktemp("frames")
    assert main(["export", "--problem", "salute", "--frames", str(folder / "salute.npz")]) == 0
    (folder / "p.toml").write_text('[[problem]]\nname = "frames"\nmodel = "salute.npz"\nend_s = 0.3\n')
    return folder


def test_exported_frames_are_a_problem_every_frame_method_runs_on(salute_frames, tmp_path):
    """Every method that works on a problem's own frames runs on the exported salute and gives the answer it gives
    on the salute's own frames (the exact QP's stresses equal to 1e-9); the ones that need a model are skipped by
    the one rule, saying what the problem lacks; none errs."""
    from problems.registry import get_problem
    from solvers.kernels.qp import QPSolver

    out = tmp_path / "all"
    assert main(["all", "--problem-file", str(salute_frames / "p.toml"), "--out", str(out), "--no-plots"]) == 0
    rows = pd.read_csv(out / "summary.csv")
    assert set(rows["status"]) <= {"ok", "skipped"}, rows[["case_id", "status", "message"]].to_string()
    ran = rows[rows["status"] == "ok"]
    assert {"pinv", "qp_nonneg", "qp_bounded", "nlp_p3", "so_criterion", "dc_p2", "dc_p3"} <= set(ran["solver"])
    assert (ran["frames_solved"] == ran["frames"]).all() and (ran["frames"] == 61).all()  # 0-0.3 s at 200 Hz
    skipped = rows[rows["status"] == "skipped"]
    opensim = skipped["solver"].isin(["opensim_so", "moco_inverse", "opensim_cmc"])
    assert (skipped["mode"].eq("tracking") | opensim).all() and rows[rows["mode"] == "tracking"]["status"].eq(
        "skipped").all()
    for message in skipped["message"]:
        assert "which problem frames (frame problems from salute.npz) does not offer" in message, message
    salute = get_problem("salute")
    own = salute.frames()
    exact = QPSolver(bounded=True, backend="daqp").solve_frames(own.A[:61], own.b[:61], own.lb[:61], own.ub[:61])
    case = ran[(ran["solver"] == "qp_bounded") & (ran["backend"] == "dual_newton")]["case_id"].iloc[0]
    sigma = _stresses(out, case, salute.model.data.muscle_names)
    assert np.abs(sigma - exact.sigma_Ncm2).max() <= 1e-9 * max(1.0, np.abs(exact.sigma_Ncm2).max())


def test_a_frames_file_with_a_mistake_is_refused_in_one_line(tmp_path):
    from problems.files import problem_file

    good = {"t": np.array([0.0, 0.1]), "q": np.zeros((2, 1)), "qd": np.zeros((2, 1)), "qdd": np.ones((2, 1)),
            "A": np.ones((2, 1, 2)), "b": np.ones((2, 1)), "lb": np.zeros((2, 2)), "ub": np.full((2, 2), 10.0),
            "pcsa": np.ones(2), "muscles": np.array(["a", "b"]), "dofs": np.array(["x"])}
    cases = [({"A": np.ones((2, 1, 3))}, "'A' has shape (2, 1, 3), expected (2, 1, 2)"),
             ({"A": np.full((2, 1, 2), np.nan)}, "A is not finite at frame 0"),
             ({"A": np.ones((2, 1, 2)) * (1 + 1j)}, "'A' holds complex128 values, not real numbers"),
             ({"q": np.array([["a"], ["b"]])}, "'q' holds <U1 values, not real numbers"),
             ({"t": np.array([0.1, 0.0])}, "'t' must be finite times that increase"),
             ({"t": np.zeros((2, 1))}, "'t' must be one time per frame (1-D)"),
             ({"muscles": np.array([{"x": 1}, None], dtype=object)}, "not a frames .npz of plain arrays"),
             ({"muscles": np.array(["a", "a"])}, "'muscles' names 'a' twice"),
             ({"muscles": np.array([], dtype=str), "A": np.ones((2, 1, 0)), "lb": np.zeros((2, 0)),
               "ub": np.zeros((2, 0)), "pcsa": np.ones(0)}, "'muscles' is empty (a file written by an earlier"),
             ({"pcsa": np.array([1.0, 0.0])}, "'pcsa' must be > 0"),
             ({"M": np.ones((2, 5))}, "'M' has shape (2, 5), expected (2, 1, 1)"),
             ({"f_L": np.ones((3, 2))}, "'f_L' has shape (3, 2), expected (2, 2)"),
             ({"actuators": np.array(["r"]), "A": np.ones((2, 1, 3)), "lb": np.zeros((2, 3)),
               "ub": np.ones((2, 3))}, "1 actuators and no 'actuator_force_per_unit'"),
             ({"b": None}, "no b")]
    for change, words in cases:
        data = {**good, **change}
        data = {k: v for k, v in data.items() if v is not None}
        with open(tmp_path / "f.npz", "wb") as fh:
            np.savez(fh, **data)
        (tmp_path / "p.toml").write_text('[[problem]]\nmodel = "f.npz"\n')
        with pytest.raises(UsageError) as info:
            problem_file.read(tmp_path / "p.toml")
        assert words in str(info.value) and "\n" not in str(info.value), str(info.value)
    for damaged, words in ((b"PK\x03\x04 cut short", "BadZipFile"), (None, "not a frames .npz of plain arrays")):
        if damaged is None:  # an .npy (one array, no zip) under the .npz name
            with open(tmp_path / "f.npz", "wb") as fh:
                np.save(fh, np.ones(3))
        else:
            (tmp_path / "f.npz").write_bytes(damaged)
        with pytest.raises(UsageError) as info:
            problem_file.read(tmp_path / "p.toml")
        assert words in str(info.value) and "\n" not in str(info.value), str(info.value)
    (tmp_path / "p.toml").write_text('[[problem]]\nmodel = "f.npz"\nmotion = "m.mot"\n')
    with pytest.raises(UsageError, match="motion do not apply to a .npz model"):
        problem_file.read(tmp_path / "p.toml")
    (tmp_path / "p.toml").write_text('[[problem]]\nmodel = "f.xyz"\n')
    (tmp_path / "f.xyz").write_text("")
    with pytest.raises(UsageError, match=r"no problem source reads '\.xyz' files \(known: \.osim \(osim\)"):
        problem_file.read(tmp_path / "p.toml")


# A throwaway source: one frame of one coordinate moved by two equal muscles, b read from the file.  Its
# exact p = 2 answer is sigma = (b/2, b/2) (both below their bound 10).
TWO_MUSCLES = '''
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from problems.errors import UsageError
from problems.frames import FrameSet


@dataclass(frozen=True, eq=False)
class OneFrame:
    name: str
    b: float
    params: tuple = ()
    model = None
    motion = None
    frame_only = False
    capabilities = frozenset()
    description = "one frame, two equal muscles"
    actuators = ()
    has_lower_bounds = False

    def frames(self):
        z, one = np.zeros((1, 1)), np.ones((1, 2))
        return FrameSet(t_s=np.zeros(1), q_rad=z, qd_rad_s=z, qdd_rad_s2=np.full((1, 1), self.b),
                        f_hand_N=np.zeros((1, 3)), A=np.ones((1, 1, 2)), b=np.full((1, 1), self.b),
                        lb=np.zeros((1, 2)), ub=np.full((1, 2), 10.0), muscles=("m1", "m2"), dofs=("x",),
                        M_kgm2=np.ones((1, 1, 1)), bias_Nm=z, R_m=np.ones((1, 1, 2)), L_m=one,
                        Ldot_m_s=np.zeros((1, 2)), qdd_ge_rad_s2=z, f_L=one, f_V=one, cos_alpha=one,
                        pcsa_cm2=np.ones(2))

    def warnings(self):
        return ()


class TwoMuscles:
    kind = "two_muscles"
    description = "a one-frame problem whose file holds b"
    suffixes = (".twomuscles",)
    keys = frozenset()
    requires = frozenset()
    needs_opensim = False
    entry_paths = ("path",)

    def entry(self, table, files, where):
        try:
            b = float(Path(files["model"]).read_text())
        except ValueError:
            raise UsageError(f"{where}: the file holds no number") from None
        return {"kind": self.kind, "path": str(Path(files["model"]).resolve()), "b": b, "digest": str(b)}

    def problem(self, name, entry):
        return OneFrame(name, entry["b"])

    def changed_since(self, entry):
        return None if Path(entry["path"]).read_text().strip() == entry["digest"] else "changed"

    def joint_loads(self, files, name):
        return None


SOURCES = [TwoMuscles()]
'''


def test_a_new_problem_source_is_one_module(tmp_path):
    """A source in a plugin module (its SOURCES list) reads its own files in the command line's process and in the
    case workers, with no edit of the suite; a method that needs a model is skipped on it by the one rule."""
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "two_muscles_source.py").write_text(TWO_MUSCLES)
    (tmp_path / "one.twomuscles").write_text("3.0\n")
    (tmp_path / "p.toml").write_text('[[problem]]\nname = "one"\nmodel = "one.twomuscles"\n')
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), os.environ.get("PYTHONPATH", "")])}

    def bench(*args):
        return subprocess.run([sys.executable, "-m", "bench", *args, "--plugin", "two_muscles_source"], env=env,
                              capture_output=True, text=True, timeout=600, cwd=ROOT)

    for solver, mode in (("qp_bounded", "open_loop"), ("pinv", "tracking")):
        out = tmp_path / f"{solver}_{mode}"
        ran = bench("run", "--problem-file", str(tmp_path / "p.toml"), "--solver", solver, "--mode", mode,
                    "--out", str(out), "--no-plots")
        assert ran.returncode == 0, ran.stderr
        row = pd.read_csv(out / "summary.csv").iloc[0]
        if mode == "open_loop":
            assert row["status"] == "ok", row.to_dict()
            sigma = _stresses(out, row["case_id"], ("m1", "m2"))
            assert np.allclose(sigma, [[1.5, 1.5]], atol=1e-9)
        else:
            assert row["status"] == "skipped" and "needs our equations of its model" in row["message"]
    (tmp_path / "one.twomuscles").write_text("x\n")
    bad = bench("run", "--problem-file", str(tmp_path / "p.toml"), "--solver", "qp_bounded", "--out",
                str(tmp_path / "bad"))
    assert bad.returncode == 2 and "the file holds no number" in bad.stderr, bad.stderr


def test_a_backend_or_a_program_not_installed_gives_a_skipped_row_saying_what_to_install(tmp_path, monkeypatch,
                                                                                         capsys):
    """A qpsolvers backend that is not installed and OpenSim absent are skipped by the same rule as a problem
    that lacks what a method requires: a row each, saying what to install; the other cases run; ``bench list``
    says so beside the backend."""
    from bench.harness.cases import Case
    from bench.harness.run import run_cases
    from bench.harness.settings import default_settings
    from problems.opensim import tool as opensim_tool
    from solvers.kernels import qp

    installed = qp.qpsolvers_backends()
    monkeypatch.setattr(qp, "qpsolvers_backends", lambda: [b for b in installed if b != "scs"])
    monkeypatch.setattr(opensim_tool, "available", lambda: False)
    cases = [Case("salute", "qp_bounded", "scs", "open_loop"), Case("salute", "opensim_so", "physiology_off",
                                                                     "open_loop"),
             Case("salute", "qp_bounded", "dual_newton", "open_loop")]
    run_cases(cases, tmp_path, default_settings(), resume=False, progress=False, in_process=True)
    rows = pd.read_csv(tmp_path / "summary.csv").set_index("case_id")
    scs, so, exact = (rows.loc[c.id] for c in cases)
    assert scs["status"] == "skipped" and "pip install 'qpsolvers[scs]'" in scs["message"], scs["message"]
    assert so["status"] == "skipped" and "pip install opensim" in so["message"], so["message"]
    assert exact["status"] == "ok"
    with pytest.raises(Exception, match=r"qpsolvers\[scs\]"):  # a direct call says the same
        qp.QPSolver(bounded=True, backend="scs")
    capsys.readouterr()
    assert main(["list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    listed = [line for line in lines if line.strip().startswith("scs ")]
    assert listed and all("pip install 'qpsolvers[scs]'" in line for line in listed)
    # the QPs' daqp (installed; qp_joint_load's daqp says it needs OpenSim, absent here)
    installed = [line for line in lines if line.strip().startswith("daqp ") and "(tight tolerances)" in line]
    assert len(installed) == 2 and not any("pip install" in line for line in installed)


def test_the_skip_rule_asks_a_problem_its_frames_only_where_nothing_else_is_missing():
    """A problem from files may take minutes to build its frames, or fail to: where what it declares already lacks
    what the mode needs (our equations), the rule says so without building them."""
    from bench.harness.cases import Case, skip_reason
    from problems.protocol import CAPABILITIES, EQUATIONS
    from solvers.registry import get_method

    class Unbuilt:
        name, description, capabilities, actuators, frame_only = "unbuilt", "frames never built", frozenset(), (), False

        def frames(self):
            raise AssertionError("the frames were built")

        @property
        def has_lower_bounds(self):
            return bool((self.frames().lb != 0).any())

    why = skip_reason(get_method("pinv"), Unbuilt(), Case("unbuilt", "pinv", "numba", "tracking"))
    assert CAPABILITIES[EQUATIONS] in why and "pinv" in why


def test_exported_frames_with_declared_actuators_run_our_collocation(tmp_path):
    """Frames exported with declared actuators (reserves) are a problem whose model is its frames: the
    collocation on its frames runs on them (the reserves are in that model); the tracking loop, which simulates
    our equations, is skipped saying so."""
    from bench.harness.cases import Case, skip_reason
    from problems.protocol import CAPABILITIES, EQUATIONS
    from problems.registry import get_problem, problem_names
    from solvers.registry import get_method

    assert main(["export", "--problem", "salute_heavy_reserves", "--frames", str(tmp_path / "r.npz")]) == 0
    (tmp_path / "p.toml").write_text('[[problem]]\nname = "reserved"\nmodel = "r.npz"\nend_s = 0.3\n')
    from problems.files import problem_file as pf

    files = pf.read(tmp_path / "p.toml", skip_absent=False, reserved=problem_names())
    problem = get_problem("reserved", files=files)
    assert problem.actuators  # the reserves came along
    assert skip_reason(get_method("dc_p2"), problem, Case("reserved", "dc_p2", "trapezoidal", "trajectory")) is None
    why = skip_reason(get_method("qp_bounded"), problem, Case("reserved", "qp_bounded", "dual_newton", "tracking"))
    assert CAPABILITIES[EQUATIONS] in why
