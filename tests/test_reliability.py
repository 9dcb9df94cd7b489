"""The reliability pass's reproductions (``../shared/repro/``), each as a test of the wanted
behaviour: nothing of the user's deleted, a damaged or misplaced file named and rerun, every bad
value refused in one line (exit status 2, no output folder made)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.harness.cases import Case
from bench.harness.run import run_cases
from bench.harness.settings import default_settings
from bench.harness.store import Store

DATA = Path(__file__).parent / "data"


def _refused(argv, capsys, *words, out: Path | None = None):
    """``python -m bench ARGV`` exits 2 with one line on stderr holding ``words``; no ``out``."""
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    if out is not None:
        assert not out.exists(), f"{out} was made"
    return err


# --- D5, D6: settings are data, never code ------------------------------------------------------

HOSTILE_OPTIONS = [
    ('{jit = true, compiler = "shell", jit_options = {compiler = "sh -c \\"echo owned > PWNED\\" #"}}', "'jit'"),
    ('{"ipopt.output_file" = "VICTIM"}', "ipopt.output_file"),
    ('{"ipopt.option_file_name" = "VICTIM"}', "ipopt.option_file_name"),
    ('{"ipopt.hsllib" = "VICTIM"}', "ipopt.hsllib"),
    ('{ipopt = {output_file = "VICTIM"}}', "'ipopt'"),
    ('{"ipopt.linear_solver" = "ma27"}', "ipopt.linear_solver"),
    ('{"ipopt.print_level" = 99}', "ipopt.print_level"),
    ('{"ipopt.tol" = "small"}', "ipopt.tol"),
    ('{"ipopt.max_iter" = 2.5}', "ipopt.max_iter"),
    ('{"ipopt.foo" = 1}', "ipopt.foo"),
]


@pytest.mark.parametrize("options, key", HOSTILE_OPTIONS)
def test_a_sweep_specs_casadi_options_are_checked_as_data_before_anything_runs(tmp_path, capsys, options, key):
    """D5, D6: options that would run a shell command (CasADi's jit with the shell compiler) or empty a
    file (IPOPT's output_file) while the spec was only being checked are refused by a schema, in one
    line naming the key; nothing is made, written or run."""
    victim = tmp_path / "victim.txt"
    victim.write_text("my thesis, 3 years of work")
    options = options.replace("PWNED", str(tmp_path / "pwned")).replace("VICTIM", str(victim))
    spec = tmp_path / "s.toml"
    spec.write_text(f'[[methods]]\nmethod = "dc_p2"\nmodes = ["trajectory"]\n[grid]\n'
                    f'"collocation.casadi_options" = [{options}]\n')
    out = tmp_path / "out"
    _refused(["sweep", str(spec), "--jobs", "1", "--out", str(out)], capsys, "casadi_options", key, out=out)
    assert victim.read_text() == "my thesis, 3 years of work"
    assert not (tmp_path / "pwned").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml", "victim.txt"]


def test_options_the_schema_allows_reach_ipopt(tmp_path):
    """The allow-list is what IPOPT itself accepts: a collocation with a few of them solves."""
    from solvers.trajectory.ipopt_options import IPOPT

    assert {"tol", "max_iter", "mu_strategy", "print_level", "linear_solver"} <= set(IPOPT)
    out = tmp_path / "c"
    options = ('{"ipopt.mu_strategy": "monotone", "ipopt.max_iter": 400, "ipopt.acceptable_tol": 1e-6, '
               '"print_time": false}')
    assert main(["run", "--problem", "salute", "--solver", "dc_p2", "--mode", "trajectory", "--set",
                 "collocation.intervals=10", "--set", f"collocation.casadi_options={options}", "--out", str(out),
                 "--no-plots"]) == 0
    assert pd.read_csv(out / "summary.csv")["status"][0] == "ok"


@pytest.mark.parametrize("command", [["report", "--rescore", "--no-plots"], ["report", "--no-plots"]])
def test_a_received_run_folders_manifest_is_checked_before_it_is_read(tmp_path, capsys, command):
    """D6: a run folder someone sends you is untrusted input: a manifest whose settings would run a
    command is refused by `report` and `report --rescore` in one line naming the key, and nothing runs
    (the store held only a pinv case, which needs no CasADi)."""
    out = tmp_path / "run"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    before = (out / "summary.csv").read_text()
    man = json.loads((out / "manifest.json").read_text())
    pwned = tmp_path / "pwned"
    man["settings"]["collocation"]["casadi_options"] = {
        "jit": True, "compiler": "shell", "jit_options": {"compiler": f'sh -c "echo owned > {pwned}" #'}}
    (out / "manifest.json").write_text(json.dumps(man))
    _refused([command[0], str(out), *command[1:]], capsys, "manifest.json", "casadi_options", "'jit'")
    assert not pwned.exists()
    assert (out / "summary.csv").read_text() == before


def test_resume_into_a_folder_whose_manifest_is_refused_runs_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    man = json.loads((out / "manifest.json").read_text())
    man["settings"]["collocation"]["casadi_options"] = {"ipopt.output_file": str(tmp_path / "victim")}
    (out / "manifest.json").write_text(json.dumps(man))
    _refused(["all", "--quick", "--out", str(out), "--resume", "--no-plots"], capsys, "manifest.json",
             "ipopt.output_file")
    assert not (tmp_path / "victim").exists()
    assert [p.name for p in (out / "cases").iterdir() if "qp_bounded" in p.name] == []


# --- D7, D8, D9: nothing outside --out is written, moved or deleted --------------------------------

def test_a_linked_opensim_folder_is_left_alone_by_every_run(tmp_path, capsys):
    """D9: <out>/opensim a link to a big disk of the user's: a run into the folder packs and deletes
    nothing behind it (it had packed each folder there into a .tar.xz and deleted it); an OpenSim case,
    which would write there, is an error row saying so."""
    out, disk = tmp_path / "run", tmp_path / "bigdisk"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    (disk / "subject01").mkdir(parents=True)
    (disk / "subject01" / "trial1.trc").write_text("marker data")
    (out / "opensim").symlink_to(disk)
    before = sorted(str(p.relative_to(disk)) for p in disk.rglob("*"))
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    assert main(["run", "--problem", "salute", "--solver", "opensim_so", "--out", str(out), "--no-plots"]) in (0, 1)
    assert sorted(str(p.relative_to(disk)) for p in disk.rglob("*")) == before
    assert (disk / "subject01" / "trial1.trc").read_text() == "marker data"
    row = pd.read_csv(out / "summary.csv").set_index("solver").loc["opensim_so"]
    from problems.opensim import tool

    if tool.available():
        assert row["status"] == "error" and "is a link" in row["message"]
    else:
        assert row["status"] == "skipped"
    # a link inside a case's own (earlier) work folder is not written through: the folder is made anew
    (out / "opensim").unlink()
    from bench.harness.output import case_workdir

    work = case_workdir(out, Case("salute", "opensim_so", "physiology_off", "open_loop"))
    work.mkdir(parents=True)
    victim = tmp_path / "victim.osim"
    victim.write_text("mine")
    (work / "arm30.osim").symlink_to(victim)
    main(["run", "--problem", "salute", "--solver", "opensim_so", "--out", str(out), "--no-plots"])
    assert victim.read_text() == "mine"


def test_a_new_run_into_a_run_folder_leaves_no_derived_file_of_the_old_one(tmp_path, capsys):
    """S11: a new run into a run folder had kept the old run's sto/*.sto and plots beside its new
    summary.csv (a .sto of a method this run never ran).  The derived files this suite wrote are recorded
    and deleted with the case files that made them; a file of the user's in the folder stays."""
    out = tmp_path / "x"
    assert main(["run", "--problem", "salute", "--solver", "qp_bounded", "--csv", "--out", str(out)]) == 0
    old = sorted(p.name for p in (out / "sto").iterdir())
    assert old and all("qp_bounded" in n for n in old)
    plots = sorted(p.name for p in out.glob("*.png"))
    assert plots
    (out / "sto" / "my_notes.sto").write_text("mine")
    (out / "my_figure.png").write_bytes(b"mine")
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--csv", "--out", str(out), "--no-plots"]) == 0
    assert list(pd.read_csv(out / "summary.csv")["solver"]) == ["pinv"]
    left = sorted(p.name for p in (out / "sto").iterdir())
    assert "my_notes.sto" in left and not [n for n in left if "qp_bounded" in n]
    assert [n for n in left if n != "my_notes.sto"] and all("pinv" in n for n in left if n != "my_notes.sto")
    assert sorted(p.name for p in out.glob("*.png")) == ["my_figure.png"]


def test_a_link_inside_a_run_folder_is_refused_before_anything_is_written(tmp_path, capsys):
    """review: `report.md -> a file of the user's` passed the entry check (is_file follows links) and the
    report was written through it; a link among a run folder's entries, in cases/ or in sto/ (or at a
    temporary's name) is refused in one line, and the file behind it is left as it was."""
    out = tmp_path / "run"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    victim = tmp_path / "victim.txt"
    for place in (out / "report.md", out / "cases" / ".x.parquet.tmp-1", out / ".derived-files.json.tmp-7"):
        victim.write_text("mine")
        if place.exists():
            place.unlink()
        place.symlink_to(victim)
        for argv in (["report", str(out), "--no-plots"],
                     ["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]):
            _refused(argv, capsys, str(place), "link")
            assert victim.read_text() == "mine"
        place.unlink()


def test_a_received_record_of_derived_files_deletes_only_derived_names(tmp_path):
    """review: the record of derived files comes with a folder someone sent; it may list the manifest or a
    file of the user's: only names of the shapes a run derives (sto/, emg.csv, opensim/*.tar.xz, plots) go."""
    from bench.harness.output import DERIVED_RECORD

    out = tmp_path / "run"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    (out / "notes.txt").write_text("mine")
    (out / "old.png").write_bytes(b"png")
    (out / DERIVED_RECORD).write_text(json.dumps(["manifest.json", "notes.txt", "old.png", "../x", "cases"]))
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    assert (out / "notes.txt").read_text() == "mine" and (out / "manifest.json").is_file()
    assert not (out / "old.png").exists()


def test_cases_that_differ_only_in_a_setting_have_work_folders_of_their_own(tmp_path):
    """D7: a sweep over opensim.so_tolerance gave both cases one work folder and one archive (the first
    case's files lost; on two workers both wrote the same files at once)."""
    from bench.harness.output import case_workdir

    a = Case.make("salute", "opensim_so", "physiology_off", "open_loop", {"opensim.so_tolerance": 1e-4})
    b = Case.make("salute", "opensim_so", "physiology_off", "open_loop", {"opensim.so_tolerance": 1e-8})
    plain = Case("salute", "opensim_so", "physiology_off", "open_loop")
    folders = {case_workdir(tmp_path, c) for c in (a, b, plain)}
    assert len(folders) == 3 and all(f.parent == tmp_path / "opensim" for f in folders)
    from problems.opensim import tool

    if not tool.available():
        pytest.skip("OpenSim is not installed: the two SO runs themselves are not made here")
    out = tmp_path / "sweep"
    run_cases([a, b], out, default_settings(), resume=False, write_stresses=False, progress=False)
    archives = sorted((out / "opensim").glob("*.tar.xz"))
    assert [p.name for p in archives] == sorted(case_workdir(out, c).name + ".tar.xz" for c in (a, b))
    import tarfile

    for case, archive in ((a, case_workdir(out, a)), (b, case_workdir(out, b))):
        with tarfile.open(f"{archive}.tar.xz") as tar:
            setup = next(m for m in tar.getmembers() if m.name.endswith(".xml") and "setup" in m.name.lower())
            text = tar.extractfile(setup).read().decode()
        tolerance = dict(case.params)["opensim.so_tolerance"]
        assert f"<optimizer_convergence_criterion>{tolerance:g}" in text.replace("1e-08", "1e-8") or \
            f"<optimizer_convergence_criterion>{tolerance!r}" in text, text[:400]


def test_a_relative_out_is_made_absolute_before_anything_is_sent(tmp_path, monkeypatch):
    """D8: a Dask worker started in another folder wrote the OpenSim cases' files relative to its own
    folder; the harness now sends the run folder as an absolute path."""
    class Recorder:
        def describe(self):
            return "recorder"

        def run(self, pending, settings, out, *rest):
            self.out = out
            yield from ()

    monkeypatch.chdir(tmp_path)
    engine = Recorder()
    run_cases([Case("salute", "pinv", "numba", "open_loop")], Path("rel"), default_settings(), resume=False,
              write_stresses=False, progress=False, engine=engine)
    assert engine.out.is_absolute() and engine.out == tmp_path / "rel"


def test_a_worker_that_cannot_see_the_run_folder_refuses_its_case_in_a_row(tmp_path):
    """D8: the run folder must be shared with every worker; one that cannot see it writes nothing and
    says so (the row had said "OpenSim files in <out>/opensim/..." of files that were elsewhere)."""
    from bench.harness.execute import Job, one_case

    missing = tmp_path / "not-here"
    outcome = one_case(Job(Case("salute", "opensim_so", "physiology_off", "open_loop"), default_settings(), missing),
                       {}, runner=None)
    assert outcome.row["status"] == "error"
    assert "cannot see the run folder" in outcome.row["message"] and str(missing) in outcome.row["message"]
    assert not missing.exists()


# --- D1: --out never deletes what the suite did not write ---------------------------------------

def test_out_on_a_folder_of_the_users_is_refused_and_left_alone(tmp_path, capsys):
    mine = tmp_path / "mine"
    (mine / "cases").mkdir(parents=True)
    (mine / "cases" / "chapter1.txt").write_text("thesis")
    (mine / "summary.csv").write_text("my own table")
    _refused(["run", "--problem", "salute", "--solver", "pinv", "--out", str(mine)], capsys,
             str(mine), "not a run folder")
    assert (mine / "cases" / "chapter1.txt").read_text() == "thesis"
    assert (mine / "summary.csv").read_text() == "my own table"
    assert sorted(p.name for p in mine.rglob("*")) == ["cases", "chapter1.txt", "summary.csv"]


def test_out_empty_string_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _refused(["run", "--problem", "salute", "--solver", "pinv", "--out", ""], capsys, "--out ''")
    assert list(tmp_path.iterdir()) == []


def test_rerun_into_a_run_folder_replaces_only_its_own_case_files(tmp_path):
    cases = [Case("salute", "qp_bounded", "dual_newton", "open_loop")]
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    (tmp_path / "cases" / "notes.txt").write_text("mine")
    (tmp_path / "cases" / "mine.parquet").write_bytes(b"not a case file")
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    assert (tmp_path / "cases" / "notes.txt").read_text() == "mine"
    assert (tmp_path / "cases" / "mine.parquet").read_bytes() == b"not a case file"
    assert list(pd.read_csv(tmp_path / "summary.csv")["case_id"]) == [cases[0].id]


# --- C1, D4: a damaged or misplaced case file is named, left out, and rerun on --resume --------

def _two_cases():
    return [Case("salute", "qp_bounded", "dual_newton", "open_loop"),
            Case("salute", "pinv", "numpy", "open_loop")]


def test_garbage_inside_a_case_file_is_named_left_out_and_rerun(tmp_path, capsys):
    from bench.report import build

    cases = _two_cases()
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=True, progress=False)
    whole = pd.read_csv(tmp_path / "summary.csv")
    victim = Store(tmp_path).path(cases[1])
    data = bytearray(victim.read_bytes())
    start = len(data) // 3  # inside the data pages; the footer (and its summary row) stay intact
    data[start:start + 4000] = np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes()
    victim.write_bytes(bytes(data))
    capsys.readouterr()
    build(tmp_path, with_plots=True)
    err = capsys.readouterr().err
    assert str(victim) in err and "damaged" in err
    assert list(pd.read_csv(tmp_path / "summary.csv")["case_id"]) == [cases[0].id]  # the report went on
    assert main(["report", str(tmp_path), "--csv", "--no-plots"]) == 0
    ran = run_cases(cases, tmp_path, default_settings(), resume=True, write_stresses=True, progress=False)
    assert list(ran["case_id"]) == [cases[1].id]
    again = pd.read_csv(tmp_path / "summary.csv")
    assert list(again["case_id"]) == list(whole["case_id"])
    assert list(again["status"]) == list(whole["status"])


def test_case_file_copied_over_another_case_is_named_and_rerun(tmp_path, capsys):
    cases = _two_cases()
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    store = Store(tmp_path)
    shutil.copyfile(store.path(cases[0]), store.path(cases[1]))
    capsys.readouterr()
    assert main(["report", str(tmp_path), "--no-plots"]) == 0
    err = capsys.readouterr().err
    assert str(store.path(cases[1])) in err and cases[0].id in err
    ids = list(pd.read_csv(tmp_path / "summary.csv")["case_id"])
    assert ids == [cases[0].id]  # never one id twice
    ran = run_cases(cases, tmp_path, default_settings(), resume=True, write_stresses=False, progress=False)
    assert list(ran["case_id"]) == [cases[1].id]
    assert sorted(pd.read_csv(tmp_path / "summary.csv")["case_id"]) == sorted(c.id for c in cases)


# --- D3, S5, U3: a .json model with a bad entry is refused at load, naming it --------------------

def _model_problem(tmp_path, edit) -> Path:
    model = json.loads((DATA / "tiny2dof.json").read_text())
    edit(model)
    (tmp_path / "m.json").write_text(json.dumps(model))
    shutil.copy(DATA / "tiny2dof_reach.mot", tmp_path)
    path = tmp_path / "p.toml"
    path.write_text('[[problem]]\nname="edited"\nmodel="m.json"\nmotion="tiny2dof_reach.mot"\n')
    return path


def _set(path: list, value):
    def edit(model):
        node = model
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return edit


NAN = float("nan")


@pytest.mark.parametrize("edit, words", [
    (lambda m: m["muscles"][1].update(name=m["muscles"][0]["name"]), ["two muscles named"]),
    (_set(["muscles", 0, "tendon_slack_length_m"], NAN), ["tendon_slack_length_m"]),
    (_set(["muscles", 0, "pennation_rad"], 3.0), ["pennation_rad", "3.0"]),
    (_set(["muscles", 0, "pcsa_cm2"], NAN), ["pcsa_cm2"]),
    (_set(["muscles", 0, "pcsa_cm2"], float("inf")), ["pcsa_cm2"]),
    (_set(["muscles", 0, "optimal_fiber_length_m"], -0.1), ["optimal_fiber_length_m"]),
    (_set(["coordinates", 0, "range_rad"], [NAN, 1.0]), ["range_rad"]),
    (_set(["bodies", 0, "mass_kg"], NAN), ["mass_kg"]),
    (_set(["gravity_m_s2"], [0.0, NAN, 0.0]), ["gravity_m_s2"]),
    (_set(["max_isometric_stress_Ncm2"], NAN), ["max_isometric_stress_Ncm2"]),
    (_set(["max_isometric_stress_Ncm2"], -31.0), ["max_isometric_stress_Ncm2"]),
    (_set(["muscles"], []), ["muscles", "at least 1"]),
    (_set(["muscles", 0, "pcsa_cm2"], "big"), ["pcsa_cm2", "big"]),
])
def test_bad_json_model_is_refused_at_load_naming_the_entry(tmp_path, capsys, edit, words):
    problem_file = _model_problem(tmp_path, edit)
    out = tmp_path / "out"
    _refused(["run", "--problem-file", str(problem_file), "--solver", "qp_bounded", "--out", str(out)], capsys,
             "m.json", *words, out=out)


# --- S1, S8, C6, U1, U2, U11: settings checked where --set is parsed; the run applies its own --------

def test_a_cases_active_threshold_applies_to_its_run_and_rescore_agrees(tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["run", "--problem", "salute", "--solver", "qp_bounded", "--set", "active_threshold_Ncm2=5",
                 "--out", str(out)]) == 0
    ran = pd.read_csv(out / "summary.csv")
    assert main(["report", str(out), "--rescore", "--no-plots"]) == 0
    rescored = pd.read_csv(out / "summary.csv")
    assert ran["active_mean"][0] == pytest.approx(rescored["active_mean"][0], rel=1e-12)
    # the threshold counts: the default one (0.31 N/cm^2) finds more muscles active
    default = tmp_path / "d"
    assert main(["run", "--problem", "salute", "--solver", "qp_bounded", "--out", str(default)]) == 0
    assert pd.read_csv(default / "summary.csv")["active_mean"][0] > ran["active_mean"][0]


def test_rescore_checks_the_manifests_settings_as_set_does(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out)]) == 0
    before = (out / "summary.csv").read_text()
    man = json.loads((out / "manifest.json").read_text())
    man["settings"]["pinv"]["xi_Ncm2"] = -5.0
    (out / "manifest.json").write_text(json.dumps(man))
    _refused(["report", str(out), "--rescore", "--no-plots"], capsys, "manifest.json", "xi_Ncm2")
    assert (out / "summary.csv").read_text() == before


def test_a_setting_holding_the_ids_separators_round_trips():
    options = {"ipopt.linear_solver": "mumps", "ipopt.output_file": "a&b=c%d.txt"}
    case = Case.make("salute", "dc_p2", "trapezoidal", "trajectory", {"collocation.casadi_options": options,
                                                                        "pinv.Z": 10.0})
    again = Case.parse(case.id)
    assert again == case and dict(again.params)["collocation.casadi_options"] == options
    assert case.id.count("&") == 1  # the one between the two settings


@pytest.mark.parametrize("argv, words", [
    (["--solver", "pinv", "--set", "case_time_limit_s=0"], ["case_time_limit_s", "> 0"]),
    (["--solver", "pinv", "--mode", "tracking", "--set", 'tracking.omega_rad_s="fast"'], ["omega_rad_s", "fast"]),
    (["--solver", "pinv", "--mode", "tracking", "--set", "tracking.substeps=1.5"], ["substeps", "integer"]),
    (["--solver", "dc_p2", "--mode", "trajectory", "--set", "collocation.intervals=2.5"], ["intervals", "integer"]),
    (["--solver", "dc_p2", "--mode", "trajectory", "--set", "collocation.tol=-1"], ["tol", "> 0"]),
    (["--solver", "dc_p2", "--mode", "trajectory", "--set", 'collocation.casadi_options={"ipopt.foo": 1}'],
     ["casadi_options", "foo"]),
    (["--solver", "qp_bounded", "--set", "problem.load_kg=5"], ["load_kg", "built-in motions only"]),
    (["--solver", "qp_bounded", "--set", 'reserve_weight="abc"'], ["reserve_weight", "abc"]),
    # U12, U15, U16, U20: values that passed the type check and crashed later (a traceback, an error row)
    (["--solver", "pinv", "--set", "problem_files=5"], ["problem_files", "expected a table"]),
    (["--solver", "pinv", "--set", "problem_files=true"], ["problem_files", "expected a table"]),
    (["--solver", "qp_bounded", "--time-limit", "1e10"], ["case_time_limit_s", "<= 1e+07"]),
    (["--solver", "pinv", "--mode", "tracking", "--set", "tracking.omega_rad_s=1e300"], ["omega_rad_s", "<= 10000"]),
    (["--solver", "dc_p2", "--mode", "trajectory", "--set", "collocation.print_level=-5"], ["print_level", ">= 0"]),
    (["--solver", "dc_p2", "--mode", "trajectory", "--intervals", "10000000"], ["intervals", "<= 40000", "GB"]),
    (["--solver", "pinv", "--set", "pinv.Z=1" + "0" * 400], ["pinv.Z", "beyond any finite number"]),
    (["--solver", "dc_p2", "--mode", "trajectory", "--set",
      'collocation.casadi_options={"ipopt.tol": 1' + "0" * 400 + "}"], ["ipopt.tol", "finite"]),
])
def test_bad_setting_values_are_refused_before_any_worker(tmp_path, capsys, argv, words):
    out = tmp_path / "x"
    _refused(["run", "--problem-file", str(DATA / "tiny2dof.toml"), *argv, "--out", str(out)], capsys,
             *words, out=out)


def test_a_noise_seed_numpy_cannot_take_is_refused_before_any_worker(tmp_path, capsys):
    """U16 (the built-in arm: problem settings apply to its motions)."""
    out = tmp_path / "x"
    _refused(["run", "--problem", "salute", "--solver", "qp_bounded", "--set", "problem.noise_deg=0.5", "--set",
              "problem.noise_seed=-1", "--out", str(out)], capsys, "noise_seed", ">= 0", out=out)


def test_a_sweep_grid_is_counted_before_it_is_enumerated(tmp_path, capsys, monkeypatch):
    """U13: a grid of 10^8 points had been enumerated in memory (MemoryError); it is counted first and
    refused past --max-cases with the number, at once."""

    grid = {"pinv.Z": [10.0 * i + 2 for i in range(10)], "pinv.xi_Ncm2": [-0.01 * i - 0.001 for i in range(10)],
            "problem.load_kg": [float(i) for i in range(10)], "problem.noise_seed": list(range(10)),
            "problem.noise_deg": [0.1 * i for i in range(10)], "problem.duration_s": [1.0 + 0.1 * i for i in range(10)],
            "active_threshold_Ncm2": [0.1 * i for i in range(10)],
            "case_time_limit_s": [10.0 * i + 10 for i in range(10)]}
    spec = tmp_path / "big.toml"
    spec.write_text('[[methods]]\nmethod = "pinv"\n[grid]\n' + "".join(f'"{k}" = {v}\n' for k, v in grid.items()))
    out = tmp_path / "o"
    from bench.studies import sweep

    def enumerated(spec):  # the grid must be refused from its count alone, never enumerated
        raise AssertionError("the grid was enumerated before it was counted")

    monkeypatch.setattr(sweep, "_combinations", enumerated)
    _refused(["sweep", str(spec), "--jobs", "1", "--out", str(out)], capsys, "100,000,000 cases", "--max-cases",
             out=out)
    monkeypatch.undo()
    small = tmp_path / "small.toml"
    small.write_text('[[methods]]\nmethod = "pinv"\n[grid]\n"pinv.Z" = [10.0, 100.0, 1000.0]\n')
    _refused(["sweep", str(small), "--jobs", "1", "--max-cases", "2", "--out", str(out)], capsys, "up to 3 cases",
             out=out)


@pytest.mark.parametrize("edit, words", [
    ('m["cases"] = 5', ["'cases' is int"]),
    ('m["dofs"] = 5', ["'dofs' is int"]),
    ('m["models"] = [1]', ["'models' is list"]),
    ('m["settings"]["problem_files"] = 5', ["problem_files", "expected a table"]),
    ('m = "[" * 100000', ["nested too deep"]),
])
@pytest.mark.parametrize("rescore", [False, True])
def test_a_manifest_of_the_wrong_shape_is_one_line(tmp_path, capsys, edit, words, rescore):
    """U21: valid JSON of the wrong shape (or nested 10^5 deep) had given TypeError, AttributeError and
    RecursionError tracebacks.  (A manifest that is not JSON at all is a warning for the report, which
    goes on without it: there it is refused by --rescore only.)"""
    if edit.startswith("m = ") and not rescore:
        out = tmp_path / "run"
        assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
        (out / "manifest.json").write_text("[" * 100000)
        capsys.readouterr()
        assert main(["report", str(out), "--no-plots"]) == 0
        err = capsys.readouterr().err
        assert "nested too deep" in err and "Traceback" not in err
        return
    out = tmp_path / "run"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    path = out / "manifest.json"
    m = json.loads(path.read_text())
    scope = {"m": m}
    exec(edit, scope)  # the test's own edit of its own file (no input from outside)
    m = scope["m"]
    path.write_text(m if isinstance(m, str) else json.dumps(m))
    _refused(["report", str(out), "--no-plots", *(["--rescore"] if rescore else [])], capsys, "manifest.json", *words)


@pytest.mark.parametrize("entry, kind, command", [
    ("summary.csv", "folder", "report"), ("report.md", "folder", "report"), ("cases", "file", "run"),
    ("cases", "file", "report"), ("manifest.json", "folder", "report")])
def test_a_run_folder_entry_of_the_wrong_kind_is_named_before_anything_runs(tmp_path, capsys, entry, kind, command):
    """U22: summary.csv or report.md a folder, cases/ a file: IsADirectoryError / FileExistsError
    tracebacks, the latter only after the case ran (its result lost)."""
    out = tmp_path / "run"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    path = out / entry
    shutil.rmtree(path) if path.is_dir() else path.unlink()
    path.mkdir() if kind == "folder" else path.write_text("x")
    argv = (["report", str(out), "--no-plots"] if command == "report" else
            ["run", "--problem", "salute", "--solver", "qp_bounded", "--out", str(out), "--no-plots"])
    err = _refused(argv, capsys, str(path), f"found a {kind}")
    assert "Traceback" not in err


def test_ctrl_c_during_a_sweep_is_one_line_and_resume_goes_on(tmp_path):
    """U17: Ctrl-C (SIGINT) had printed a 24-line KeyboardInterrupt traceback; now one line saying the
    finished cases are kept, with the command that goes on, exit 130; that command completes the sweep."""
    import signal
    import subprocess
    import sys
    import time

    spec = tmp_path / "s.toml"
    spec.write_text('[sweep]\nmodes = ["tracking"]\n[[methods]]\nmethod = "pinv"\n[grid]\n'
                    '"pinv.Z" = [2.0, 3.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0]\n')
    out = tmp_path / "o"
    argv = [sys.executable, "-m", "bench", "sweep", str(spec), "--jobs", "1", "--out", str(out)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and not list((out / "cases").glob("*.parquet")):
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    lines = [line for line in err.replace("\r", "\n").splitlines()
             if line.strip() and not line.startswith(("cases", "estimate:"))]  # the bar and the run's estimate
    if proc.returncode == 0:
        pytest.skip("the sweep finished before the signal reached it (a fast machine)")
    assert proc.returncode == 130, err
    assert "Traceback" not in err and len(lines) == 1, lines
    assert "interrupted" in lines[0] and "--resume" in lines[0]
    stored = len(list((out / "cases").glob("*.parquet")))
    assert subprocess.run([*argv, "--resume"], capture_output=True).returncode == 0
    assert len(pd.read_csv(out / "summary.csv")) == 8 and stored >= 1


def test_a_full_disk_is_one_line_and_resume_goes_on(tmp_path):
    """U18: a full disk had printed a 30-line OSError traceback; the data was safe.  Needs root (a 400 kB
    tmpfs is mounted for the run folder)."""
    import subprocess
    import sys

    small = tmp_path / "small"
    small.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(small)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (not root, or no mount): the full disk is not made")
    try:
        spec = tmp_path / "s.toml"
        spec.write_text('[sweep]\nmodes = ["tracking"]\n[[methods]]\nmethod = "pinv"\n[grid]\n'
                        '"pinv.Z" = [2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0]\n')
        proc = subprocess.run([sys.executable, "-m", "bench", "sweep", str(spec), "--jobs", "1", "--out",
                               str(small / "o")], capture_output=True, text=True)
        lines = [line for line in proc.stderr.replace("\r", "\n").splitlines()
                 if line.strip() and not line.startswith(("cases", "estimate:"))]
        if proc.returncode == 0:
            pytest.skip("the sweep fitted in 400 kB")
        assert "Traceback" not in proc.stderr and len(lines) == 1, lines
        assert "no space left" in lines[0] and "--resume" in lines[0]
    finally:
        subprocess.run(["umount", str(small)], capture_output=True)


# --- U4, U5, U11: motions and problem files with bad rows, times, windows and types --------------

def _motion_problem(tmp_path, lines_edit=None, extra: str = "") -> Path:
    text = (DATA / "tiny2dof_reach.mot").read_text().splitlines()
    if lines_edit:
        text = lines_edit(text)
    (tmp_path / "m.mot").write_text("\n".join(text) + "\n")
    shutil.copy(DATA / "tiny2dof.json", tmp_path)
    path = tmp_path / "p.toml"
    path.write_text(f'[[problem]]\nname="edited"\nmodel="tiny2dof.json"\nmotion="m.mot"\n{extra}')
    return path


def _data_line(text: list[str], k: int) -> int:
    end = next(i for i, line in enumerate(text) if line.strip().lower() == "endheader")
    return end + 2 + k  # after the labels


def _edit_line(k: int, change):
    def edit(text):
        i = _data_line(text, k)
        text[i] = change(text[i].split("\t"))
        return text
    return edit


@pytest.mark.parametrize("edit, extra, words", [
    (_edit_line(50, lambda v: "\t".join(["nan", *v[1:]])), "", ["line", "time", "nan"]),
    (_edit_line(50, lambda v: "\t".join(["inf", *v[1:]])), "", ["line", "time", "inf"]),
    (_edit_line(50, lambda v: "\t".join(v[:2])), "", ["line", "2 values"]),
    (_edit_line(50, lambda v: "\t".join([v[0], "abc", *v[2:]])), "", ["'abc' is not a number"]),
    (None, "start_s=0.505\nend_s=0.507\n", ["window", "needs at least 3"]),
    (None, "start_s=nan\n", ["start_s", "finite"]),
    (None, "start_s=0.8\nend_s=0.2\n", ["end_s", "after"]),
])
def test_bad_motion_rows_times_and_windows_are_refused(tmp_path, capsys, edit, extra, words):
    problem = _motion_problem(tmp_path, edit, extra)
    out = tmp_path / "out"
    _refused(["run", "--problem-file", str(problem), "--solver", "pinv", "--out", str(out)], capsys, *words,
             out=out)


def test_a_coordinates_column_given_twice_is_refused_naming_it(tmp_path, capsys):
    """S10: a motion with a coordinate's column twice (other values) had been accepted; OpenSim's path took
    the last copy and the .json path the first.  Refused, naming the column and the file."""
    def edit(text):
        end = next(i for i, line in enumerate(text) if line.strip().lower() == "endheader")
        text[end + 1] += "\telbow"
        for i in range(end + 2, len(text)):
            if text[i].strip():
                text[i] += "\t" + repr(float(text[i].split("\t")[2]) + 30.0)
        return [line.replace("nColumns=3", "nColumns=4") for line in text]

    problem = _motion_problem(tmp_path, edit)
    _refused(["run", "--problem-file", str(problem), "--solver", "pinv", "--out", str(tmp_path / "o")], capsys,
             "m.mot", "'elbow' appears twice")


def test_indegrees_that_opensim_would_misread_is_refused(tmp_path, capsys):
    def edit(text):
        return [line.replace("inDegrees=no", "inDegrees=true").replace("inDegrees=yes", "inDegrees=true")
                for line in text]

    problem = _motion_problem(tmp_path, edit)
    assert "inDegrees=true" in (tmp_path / "m.mot").read_text()
    _refused(["run", "--problem-file", str(problem), "--solver", "pinv", "--out", str(tmp_path / "o")], capsys,
             "inDegrees=true", "yes/y")


@pytest.mark.parametrize("text, words", [
    ("problem = 5\n", ["[[problem]] 1", "int"]),
    ("problem = [1, 2]\n", ["[[problem]] 1", "int"]),
])
def test_problem_file_of_the_wrong_shape_is_refused(tmp_path, capsys, text, words):
    (tmp_path / "p.toml").write_text(text)
    _refused(["run", "--problem-file", str(tmp_path / "p.toml"), "--solver", "pinv"], capsys, "p.toml", *words)


# --- U5, U6, U7, U9: sweep specs checked before anything runs -----------------------------------

@pytest.mark.parametrize("text, words", [
    ('points = [1, 2]\n[[methods]]\nmethod = "pinv"\n', ["points", "tables"]),
    ('[[methods]]\nmethod = "pinv"\n[grid]\n"pnv.Z" = [10.0, 1000.0]\n', ["pnv.Z", "unknown setting"]),
    ('[sweep]\nmodes = ["open_loop", "trackng"]\n[[methods]]\nmethod = "pinv"\n', ["trackng", "unknown mode"]),
    ('[[methods]]\nmethod = "pinv"\n[grid]\n"collocation.intervals" = [10, 20]\n',
     ["collocation.intervals", "change nothing"]),
    ('[sweep]\nplots = ["gap_p2_pct"]\n[[methods]]\nmethod = "pinv"\n[grid]\n"pinv.Z" = [10.0, 1000.0]\n',
     ["plots", "pairs"]),
    ('[sweep]\nplots = [["gap_p2_pc", "pinv.Z"]]\n[[methods]]\nmethod = "pinv"\n[grid]\n"pinv.Z" = [10.0, 1e3]\n',
     ["gap_p2_pc", "not a summary column"]),
    ('[sweep]\nplots = [["gap_p2_pct", "pinv.xi_Ncm2"]]\n[[methods]]\nmethod = "pinv"\n[grid]\n"pinv.Z" = [10.0]\n',
     ["pinv.xi_Ncm2", "not a parameter"]),
    ('[[methods]]\nmethod = "pinv"\n[grid]\n"pinv.Z" = [10.0, "big"]\n', ["pinv.Z", "big"]),
])
def test_sweep_spec_mistakes_are_refused_before_any_case(tmp_path, capsys, text, words):
    (tmp_path / "s.toml").write_text(text)
    out = tmp_path / "out"
    _refused(["sweep", str(tmp_path / "s.toml"), "--jobs", "1", "--out", str(out)], capsys, *words, out=out)


def test_a_folder_where_a_file_is_wanted_is_refused(tmp_path, capsys):
    _refused(["sweep", str(tmp_path)], capsys, str(tmp_path), "folder")
    _refused(["regress", "--baseline", str(tmp_path)], capsys, str(tmp_path), "folder")


# --- U10, C4, C5: resume, read-only folders, a cut summary ---------------------------------------

def test_resume_into_a_missing_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "typo"
    _refused(["all", "--quick", "--resume", "--out", str(out)], capsys, "nothing to resume", out=out)


def test_read_only_run_folder_is_one_line(tmp_path, capsys):
    import os
    import stat

    out = tmp_path / "r"
    run_cases([Case("salute", "pinv", "numpy", "open_loop")], out, default_settings(), resume=False,
              write_stresses=True, progress=False)
    if os.geteuid() == 0:
        pytest.skip("running as root: permissions do not stop root (the immutable-flag case needs chattr)")
    mode = out.stat().st_mode
    out.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        _refused(["report", str(out), "--no-plots"], capsys, str(out), "cannot write")
        _refused(["report", str(out), "--rescore", "--no-plots"], capsys, str(out), "cannot write")
    finally:
        out.chmod(mode)


def test_read_only_run_folder_as_root_with_the_immutable_flag(tmp_path, capsys):
    import os
    import subprocess

    out = tmp_path / "r"
    run_cases([Case("salute", "pinv", "numpy", "open_loop")], out, default_settings(), resume=False,
              write_stresses=True, progress=False)
    if os.geteuid() != 0 or shutil.which("chattr") is None:
        pytest.skip("needs root and chattr (the immutable flag stops even root)")
    if subprocess.run(["chattr", "+i", str(out)], capture_output=True).returncode != 0:
        pytest.skip(f"chattr +i is not supported on {out}'s file system")
    try:
        before = (out / "summary.csv").read_bytes()
        _refused(["report", str(out), "--no-plots"], capsys, str(out), "cannot write")
        _refused(["report", str(out), "--rescore", "--no-plots"], capsys, str(out), "cannot write")
        assert (out / "summary.csv").read_bytes() == before
    finally:
        subprocess.run(["chattr", "-i", str(out)], check=True)


def test_summary_cut_mid_row_without_a_store_is_named(tmp_path, capsys):
    cases = [Case("salute", "pinv", "numpy", "open_loop"), Case("salute", "qp_bounded", "dual_newton", "open_loop")]
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    shutil.rmtree(tmp_path / "cases")
    text = (tmp_path / "summary.csv").read_bytes()
    (tmp_path / "summary.csv").write_bytes(text[: len(text) - len(text.splitlines()[-1]) // 2])
    _refused(["report", str(tmp_path), "--no-plots"], capsys, "summary.csv", "cut short")


# --- C3: a damaged numba cache is rebuilt --------------------------------------------------------

KERNEL = """
from numba import njit


@njit(cache=True)
def plus_one(x):
    return x + 1.0
"""

CALL = """
import sys
sys.path.insert(0, sys.argv[1])
import kernel_mod
from solvers.jit_cache import healed
print(healed(kernel_mod, lambda: kernel_mod.plus_one(1.0)))
"""


def test_damaged_numba_cache_is_deleted_and_the_kernel_compiled_again(tmp_path):
    """The mechanism pinv[numba] and the dual Newton kernels use (solvers.jit_cache.healed), on a
    throwaway cached kernel: a garbage cache file is named, deleted and rebuilt; the answer is right."""
    import subprocess
    import sys

    (tmp_path / "kernel_mod.py").write_text(KERNEL)
    run = [sys.executable, "-c", CALL, str(tmp_path)]
    first = subprocess.run(run, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0 and first.stdout.split() == ["2.0"], first.stderr
    cached = list((tmp_path / "__pycache__").glob("kernel_mod.*.nbc"))
    assert cached, "numba wrote no cache file"
    for p in cached:
        p.write_bytes(np.random.default_rng(1).integers(0, 256, 200, dtype=np.uint8).tobytes())
    second = subprocess.run(run, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    assert second.stdout.split() == ["2.0"]
    assert "numba's cache of kernel_mod.py could not be loaded" in second.stderr
    third = subprocess.run(run, capture_output=True, text=True, timeout=300)  # healed for good
    assert third.returncode == 0 and "could not be loaded" not in third.stderr


# --- S2, S3, S4, S7, C2: OpenSim files (need OpenSim) -------------------------------------------

def _opensim_available() -> bool:
    from problems.opensim import tool as opensim_tool

    return opensim_tool.available()


needs_opensim = pytest.mark.skipif(not _opensim_available(), reason="OpenSim is not installed (pip install opensim)")


@pytest.fixture(scope="module")
def arm_files(tmp_path_factory, salute):
    """Our arm as an .osim, and the salute (every 5th sample) as motions: in degrees with
    inDegrees=yes, and the same numbers without the inDegrees line."""
    from problems.arm.osim_export import write_osim

    folder = tmp_path_factory.mktemp("arm_files")
    write_osim(salute.model.data, folder / "arm30.osim")
    t, q = salute.motion.t_s[::5], np.degrees(salute.motion.q_rad[::5])
    names = list(salute.model.data.coordinates)

    def write(path, header):
        lines = ["coordinates", "version=1", f"nRows={len(t)}", f"nColumns={len(names) + 1}", *header, "endheader",
                 "\t".join(["time", *names])]
        lines += ["\t".join(repr(float(v)) for v in (ti, *row)) for ti, row in zip(t, q)]
        path.write_text("\n".join(lines) + "\n")

    write(folder / "ok.mot", ["inDegrees=yes"])
    write(folder / "nohdr.mot", [])
    return folder


@needs_opensim
def test_osim_muscle_without_force_is_refused_naming_it(arm_files, tmp_path, capsys):
    text = (arm_files / "arm30.osim").read_text()
    import re

    first = re.search(r"<max_isometric_force>([^<]+)</max_isometric_force>", text)
    for bad in ("-1218.9", "0", "1e-300"):
        path = tmp_path / f"bad{bad}.osim"
        path.write_text(text[:first.start(1)] + bad + text[first.end(1):])
        out = tmp_path / f"out{bad}"
        _refused(["run", "--osim", str(path), "--motion", str(arm_files / "ok.mot"), "--solver", "qp_bounded",
                  "--out", str(out)], capsys, path.name, "max_isometric_force", out=out)


@needs_opensim
def test_actuator_file_opensim_cannot_read_is_refused(arm_files, tmp_path, capsys):
    (tmp_path / "act.xml").write_text("<<<\n")
    out = tmp_path / "out"
    _refused(["run", "--osim", str(arm_files / "arm30.osim"), "--motion", str(arm_files / "ok.mot"),
              "--actuators", str(tmp_path / "act.xml"), "--solver", "qp_bounded", "--out", str(out)], capsys,
             "act.xml", out=out)


def _loads(folder: Path, until_s: float) -> Path:
    cols = [f"hand_force_{k}{a}" for k in "vp" for a in "xyz"]
    rows = [[i * until_s / 19, 0.0, -19.6, 0.0, 0.0, -0.2, 0.0] for i in range(20)]
    lines = ["l", "version=1", "nRows=20", "nColumns=7", "inDegrees=no", "endheader", "\t".join(["time", *cols])]
    (folder / "l.mot").write_text("\n".join(lines + ["\t".join(map(repr, r)) for r in rows]) + "\n")
    xml = folder / "l.xml"
    xml.write_text('<OpenSimDocument Version="40000"><ExternalLoads name="x"><objects><ExternalForce name="h">'
                   "<applied_to_body>radius</applied_to_body><force_expressed_in_body>ground</force_expressed_in_body>"
                   "<point_expressed_in_body>radius</point_expressed_in_body><force_identifier>hand_force_v"
                   "</force_identifier><point_identifier>hand_force_p</point_identifier><data_source_name>l"
                   f"</data_source_name></ExternalForce></objects><groups /><datafile>{folder / 'l.mot'}</datafile>"
                   "</ExternalLoads></OpenSimDocument>")
    return xml


def test_external_loads_that_do_not_cover_the_window_are_refused(arm_files, tmp_path, capsys):
    """Checked before OpenSim runs (no OpenSim needed): OpenSim would extrapolate the loads."""
    xml = _loads(tmp_path, 0.475)
    out = tmp_path / "out"
    _refused(["run", "--osim", str(arm_files / "arm30.osim"), "--motion", str(arm_files / "ok.mot"),
              "--external-loads", str(xml), "--solver", "qp_bounded", "--out", str(out)], capsys,
             "l.mot", "0-0.475 s", out=out)
    # inside the loads' times, the same files are taken
    from problems.opensim.problem import OsimSource

    source = OsimSource.make(arm_files / "arm30.osim", arm_files / "ok.mot", start_s=0.1, end_s=0.4,
                             external_loads=xml)
    assert source.external_loads_data == str((tmp_path / "l.mot").resolve())


@needs_opensim
def test_motion_in_degrees_without_the_header_is_refused_naming_the_cause(arm_files, tmp_path, capsys):
    """S7, issue 44: a degrees file without inDegrees=yes had run (a warning), then `ok`, exit 0, with
    meaningless forces.  Most coordinates leave their range and would fit in degrees: refused in one line
    naming the likely cause; nothing is solved."""
    out = tmp_path / "d"
    _refused(["run", "--osim", str(arm_files / "arm30.osim"), "--motion", str(arm_files / "nohdr.mot"),
              "--solver", "qp_bounded", "--out", str(out)], capsys, "nohdr.mot", "5 of 5 moving angles",
             "inDegrees=yes", out=out)
    capsys.readouterr()
    main(["run", "--osim", str(arm_files / "arm30.osim"), "--motion", str(arm_files / "ok.mot"),
          "--solver", "qp_bounded", "--out", str(tmp_path / "ok")])
    assert "leave their range" not in capsys.readouterr().err


@needs_opensim
@pytest.mark.parametrize("damage", [b"PK\x03\x04cut", "wrong keys"])
def test_damaged_frame_cache_is_rebuilt(arm_files, tmp_path, monkeypatch, capsys, damage):
    from problems.opensim.problem import OsimSource, build_terms

    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(tmp_path / "cache"))
    source = OsimSource.make(arm_files / "arm30.osim", arm_files / "ok.mot", end_s=0.5)
    whole = build_terms(source)
    (entry,) = (tmp_path / "cache" / "osim_frames").glob("*.npz")
    if damage == "wrong keys":
        np.savez(entry, t=whole["t"])
    else:
        entry.write_bytes(damage)
    capsys.readouterr()
    again = build_terms(source)
    assert "damaged frame cache" in capsys.readouterr().err
    for key in ("A" if "A" in whole else "M", "bias", "R"):
        np.testing.assert_array_equal(again[key], whole[key])
    assert build_terms(source).keys() == whole.keys()  # healed: read from the cache again
    assert "damaged" not in capsys.readouterr().err


# --- D2: the case worker (and what it starts) dies with the harness --------------------------------

SLEEPER = '''
import subprocess
import sys
import time

from problems.lifeline import preexec
from solvers.method import BaseMethod


class Sleeper(BaseMethod):
    name, description, backends, modes = "sleeper", "sleeps", {"default": "sleeps"}, ("open_loop",)

    def run(self, problem, backend, mode, settings, workdir):
        # as the OpenSim tools are started (problems.opensim.tool.run)
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], preexec_fn=preexec)
        workdir.mkdir(parents=True, exist_ok=True)  # the case's own folder (bench.harness.output.case_workdir)
        (workdir / "grandchild.pid").write_text(str(child.pid))
        time.sleep(120)


METHODS = [Sleeper()]
'''

HARNESS = '''
import sys
from pathlib import Path

sys.path.insert(0, sys.argv[1])
from bench.harness.cases import Case
from bench.harness.run import run_cases
from bench.harness.settings import default_settings
from solvers import registry

registry.register_module("sleeper_methods")
run_cases([Case("salute", "sleeper", "default", "open_loop")], Path(sys.argv[2]), default_settings(), resume=False,
          progress=False)
'''


def _children(pid: int) -> list[int]:
    import os

    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc to find the processes (Linux)")
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_case_worker_and_its_children_die_with_the_harness(tmp_path, sig):
    import os
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "sleeper_methods.py").write_text(SLEEPER)
    out = tmp_path / "out"
    harness = subprocess.Popen([sys.executable, "-c", HARNESS, str(tmp_path), str(out)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        def pid_file():
            return next(out.glob("opensim/*/grandchild.pid"), out / "grandchild.pid")

        while not pid_file().exists() and time.monotonic() < deadline and harness.poll() is None:
            time.sleep(0.2)
        assert pid_file().exists(), "the case never started"
        pid_file = pid_file()
        grandchild = int(pid_file.read_text())
        workers = [p for p in _children(harness.pid) if _alive(p)]
        assert workers and all(_alive(p) for p in workers + [grandchild])
        harness.send_signal(getattr(signal, sig))
        harness.wait(30)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in workers + [grandchild]) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [p for p in workers + [grandchild] if _alive(p)], "orphans left running"
    finally:
        if harness.poll() is None:
            harness.kill()
        path = next(out.glob("opensim/*/grandchild.pid"), out / "grandchild.pid")
        if path.exists():
            try:
                os.kill(int(path.read_text()), signal.SIGKILL)
            except ProcessLookupError:
                pass


# --- the distributed path on a real cluster: `dask scheduler` and `dask worker` processes ----------

SMALL_SWEEP = '''[sweep]
problems = ["salute"]
modes = ["tracking"]
[[methods]]
method = "pinv"
backends = ["numpy"]
[grid]
"pinv.Z" = [10.0, 100.0, 1000.0, 10000.0, 100000.0, 1000000.0]
'''


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _comparable(out: Path) -> pd.DataFrame:
    df = pd.read_csv(out / "summary.csv")
    drop = [c for c in df.columns if c.startswith("time") or c in ("wall_s", "worker", "timing")]
    return df.drop(columns=drop).sort_values("case_id").reset_index(drop=True)


def test_sweep_on_a_cluster_of_dask_worker_processes_survives_a_killed_worker(tmp_path):
    """The README's recipe as written: `dask scheduler`, two `dask worker ADDRESS --nthreads 1`
    (their tasks run in daemonic processes), then `bench sweep --scheduler`; one worker process
    (not its nanny) SIGKILLed after the first case is stored; the tables equal the serial run's."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from distributed import Client

    dask_cli = Path(sys.executable).with_name("dask")
    if not dask_cli.exists():
        pytest.skip(f"no `dask` command beside {sys.executable}")
    spec = tmp_path / "small.toml"
    spec.write_text(SMALL_SWEEP)
    serial = tmp_path / "serial"
    assert main(["sweep", str(spec), "--jobs", "1", "--out", str(serial)]) == 0
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(dask_cli), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([str(dask_cli), "worker", address, "--nthreads", "1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
            pids = list(client.run(os.getpid).values())  # the worker processes (not their nannies)
        out = tmp_path / "cluster"
        sweep = subprocess.Popen([sys.executable, "-m", "bench", "sweep", str(spec), "--scheduler", address,
                                  "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 600
        while not list((out / "cases").glob("*.parquet")) and time.monotonic() < deadline and sweep.poll() is None:
            time.sleep(0.05)
        os.kill(pids[0], signal.SIGKILL)  # the worker process itself; its nanny starts another
        stdout, stderr = sweep.communicate(timeout=900)
        assert sweep.returncode == 0, stderr[-3000:]
        got = _comparable(out)
        assert list(got["status"]) == list(_comparable(serial)["status"])
        pd.testing.assert_frame_equal(got, _comparable(serial), check_exact=False, rtol=1e-9)
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(10)


# --- your own solver without editing the suite: --plugin and the entry-point group -----------------

PLUGIN = '''
import numpy as np

from solvers.kernels.qp import QPSolver
from solvers.registry import per_frame


class ExactCopy:
    """The exact bounded QP under another name: a plugin whose rows must certify."""

    name, description = "{name}", "a plugin: the exact bounded QP"

    def __init__(self):
        self._qp = QPSolver(bounded=True, backend="dual_newton_numpy")

    def setup(self, n, m):
        self._qp.setup(n, m)

    def solve_frames(self, A, b, lb, ub):
        return self._qp.solve_frames(A, b, lb, ub)

    def solve_frame(self, A, b, lb, ub):
        return self._qp.solve_frame(A, b, lb, ub)


METHODS = [per_frame(ExactCopy)]
'''


def _install(site: Path, package: str, method: str, entry_point: bool) -> None:
    """A throwaway package installed into ``site`` as pip lays one out: the module, and (for the
    entry-point route) its ``.dist-info`` with METADATA, entry_points.txt and RECORD."""
    site.mkdir(parents=True, exist_ok=True)
    (site / package).mkdir()
    (site / package / "__init__.py").write_text("")
    (site / package / "methods.py").write_text(PLUGIN.replace("{name}", method))
    if entry_point:
        info = site / f"{package}-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {package}\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(f"[redundancy_bench.methods]\n{method} = {package}.methods\n")
        (info / "RECORD").write_text("")


def _bench(args: list[str], site: Path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "bench", *args], env=env, capture_output=True, text=True,
                          timeout=900, cwd=Path(__file__).resolve().parents[1])


@pytest.mark.parametrize("route", ["entry_point", "plugin_option"])
def test_a_plugin_method_runs_in_workers_and_on_dask_without_editing_the_suite(tmp_path, route):
    site = tmp_path / "site"
    _install(site, "bench_plugin_pkg", "plugin_qp", entry_point=route == "entry_point")
    extra = [] if route == "entry_point" else ["--plugin", "bench_plugin_pkg.methods"]
    listed = _bench(["list", *extra], site)
    assert listed.returncode == 0 and "plugin_qp" in listed.stdout, listed.stderr
    out = tmp_path / "run"  # the case runs in the harness's worker process
    ran = _bench(["run", "--problem", "salute", "--solver", "plugin_qp", "--out", str(out), "--no-plots", *extra],
                 site)
    assert ran.returncode == 0, ran.stderr
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["status"] == "ok" and abs(row["gap_p2_pct"]) < 1e-6  # the exact optimum, certified
    (tmp_path / "s.toml").write_text('[[methods]]\nmethod = "plugin_qp"\n')
    swept = _bench(["sweep", str(tmp_path / "s.toml"), "--jobs", "1", "--out", str(tmp_path / "sweep"), *extra],
                   site)  # on an embedded Dask worker
    assert swept.returncode == 0, swept.stderr
    assert list(pd.read_csv(tmp_path / "sweep" / "summary.csv")["status"]) == ["ok"]


def test_a_broken_entry_point_is_named_and_the_suite_goes_on(tmp_path):
    site = tmp_path / "site"
    _install(site, "bench_broken_pkg", "broken_qp", entry_point=True)
    (site / "bench_broken_pkg" / "methods.py").write_text("import no_such_module_here\n")
    listed = _bench(["list"], site)
    assert listed.returncode == 0 and "pinv" in listed.stdout
    assert "broken_qp" in listed.stderr and "no_such_module_here" in listed.stderr


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        kids = _children(todo.pop())
        out += kids
        todo += kids
    return out


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc to find the processes (Linux)")
def test_embedded_dask_workers_and_their_case_workers_die_with_the_harness(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    spec = tmp_path / "small.toml"
    spec.write_text(SMALL_SWEEP)
    out = tmp_path / "out"
    harness = subprocess.Popen([sys.executable, "-m", "bench", "sweep", str(spec), "--jobs", "2", "--out", str(out)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 600
        while not list((out / "cases").glob("*.parquet")) and time.monotonic() < deadline and harness.poll() is None:
            time.sleep(0.05)
        assert harness.poll() is None, "the sweep ended before it could be killed"
        family = [p for p in _descendants(harness.pid) if _alive(p)]
        assert len(family) >= 4  # two Dask workers, each with its case worker
        harness.send_signal(signal.SIGKILL)
        harness.wait(30)
        deadline = time.monotonic() + 20
        while any(_alive(p) for p in family) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [p for p in family if _alive(p)], "processes outlived the harness"
    finally:
        if harness.poll() is None:
            harness.kill()


@pytest.mark.parametrize("address, words", [("notanaddress", ["not a Dask scheduler address"]),
                                            ("tcp://127.0.0.1", ["port"]),
                                            (None, ["cannot connect"])])
def test_a_scheduler_that_is_not_there_is_one_line(tmp_path, capsys, address, words):
    address = address or f"tcp://127.0.0.1:{_free_port()}"  # nothing listens there
    out = tmp_path / "out"
    _refused(["sweep", "z_and_load", "--scheduler", address, "--out", str(out)], capsys, *words, out=out)
    _refused(["all", "--quick", "--scheduler", address, "--out", str(out)], capsys, *words, out=out)


# --- a plugin that declares what it is: its own settings section, exact criterion and compiled kernel --------

DECLARING_PLUGIN = '''
from dataclasses import dataclass, field

from problems.schema import within
from solvers.kernels.nlp import NLPSolver
from solvers.kernels.precompile import Kernel
from solvers.method import PerFrameMethod


@dataclass(frozen=True)
class MineSettings:
    """The plugin's own section: its criterion's exponent."""

    p: float = field(default=2.5, metadata=within(1.0, 4.0, low_open=True))


class Solver:
    """Exact min sum |s|^p (the suite's dual Newton), its equations' residual computed by the plugin's kernel."""

    def __init__(self, p):
        self._nlp = NLPSolver(p=p, backend="dual_newton")

    def setup(self, n, m):
        self._nlp.setup(n, m)

    def solve_frames(self, A, b, lb, ub):
        from bench_declaring_pkg.kernel import residuals

        sol = self._nlp.solve_frames(A, b, lb, ub)
        res = residuals(A, sol.sigma_Ncm2, b)
        sol.messages[:] = [f"residual {r:.1e}" for r in res]
        return sol

    def solve_frame(self, A, b, lb, ub):
        return self._nlp.solve_frame(A, b, lb, ub)


KERNEL = Kernel("bench_declaring_pkg.kernel", "the plugin's residual kernel", "bench_declaring_pkg.kernel:warm")

METHODS = [PerFrameMethod(name="plugin_p", description="a plugin: exact min sum |s|^p, p = mine.p",
                          factory=lambda backend, settings: Solver(settings.mine.p),
                          backend_table={"default": "the dual Newton"}, settings_sections=("mine",),
                          sections={"mine": MineSettings}, kernel_table={"default": (KERNEL,)},
                          exact_p=lambda settings: settings.mine.p)]
'''

DECLARING_KERNEL = '''
import numba
import numpy as np


@numba.njit(cache=True)
def residuals(A, x, b):
    out = np.empty(A.shape[0])
    for k in range(A.shape[0]):
        worst = 0.0
        for i in range(A.shape[1]):
            r = -b[k, i]
            for j in range(A.shape[2]):
                r += A[k, i, j] * x[k, j]
            worst = max(worst, abs(r))
        out[k] = worst
    return out


def warm():
    residuals(np.ones((1, 2, 3)), np.ones((1, 3)), np.ones((1, 2)))
'''


def test_a_plugin_declares_its_section_criterion_and_kernel_and_runs_everywhere_without_editing_the_suite(tmp_path):
    """The plugin's section takes --set and sweeps (a bad entry refused in one line), its declared exact
    criterion is the KKT metric's (its KKT point checked at p = mine.p), its kernel is compiled by the harness
    before the first case (announced, in the manifest's compile_s), through run, a Dask sweep and --rescore."""
    import json

    site = tmp_path / "site"
    (site / "bench_declaring_pkg").mkdir(parents=True)
    (site / "bench_declaring_pkg" / "__init__.py").write_text("")
    (site / "bench_declaring_pkg" / "methods.py").write_text(DECLARING_PLUGIN)
    (site / "bench_declaring_pkg" / "kernel.py").write_text(DECLARING_KERNEL)
    plug = ["--plugin", "bench_declaring_pkg.methods"]
    out = tmp_path / "run"
    ran = _bench(["run", "--problem", "salute", "--solver", "plugin_p", "--set", "mine.p=3.5", "--out", str(out),
                  "--no-plots", *plug], site)
    assert ran.returncode == 0, ran.stderr
    assert "compiling the plugin's residual kernel" in ran.stderr, ran.stderr
    assert "bench_declaring_pkg.kernel" in json.loads((out / "manifest.json").read_text())["compile_s"]
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["status"] == "ok" and row["kkt_p"] == 3.5 and row["kkt_p_max"] <= 1e-9, row.to_dict()
    bad = _bench(["run", "--problem", "salute", "--solver", "plugin_p", "--set", "mine.q=1", "--out",
                  str(tmp_path / "bad"), *plug], site)
    assert bad.returncode == 2 and "unknown setting 'mine.q' (valid here: p)" in bad.stderr, bad.stderr
    bad = _bench(["run", "--problem", "salute", "--solver", "plugin_p", "--set", "mine.p=9", "--out",
                  str(tmp_path / "bad"), *plug], site)
    assert bad.returncode == 2 and "mine.p" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr

    (tmp_path / "s.toml").write_text('[[methods]]\nmethod = "plugin_p"\n[grid]\n"mine.p" = [2.0, 3.0]\n')
    swept = _bench(["sweep", str(tmp_path / "s.toml"), "--jobs", "1", "--out", str(tmp_path / "sweep"), *plug], site)
    assert swept.returncode == 0, swept.stderr
    rows = pd.read_csv(tmp_path / "sweep" / "summary.csv").sort_values("kkt_p")
    assert list(rows["status"]) == ["ok", "ok"] and list(rows["kkt_p"]) == [2.0, 3.0]
    assert (rows["kkt_p_max"] <= 1e-9).all()
    # at p = 2 the answer is the exact QP's, whatever name the method has
    assert abs(rows["gap_p2_pct"].iloc[0]) < 1e-6

    summary = out / "summary.csv"
    rescored = _bench(["report", str(out), "--rescore", "--no-plots", *plug], site)
    assert rescored.returncode == 0, rescored.stderr
    row = pd.read_csv(summary).iloc[0]
    assert row["kkt_p"] == 3.5 and row["kkt_p_max"] <= 1e-9


def test_bench_all_runs_a_plugin_method_beside_its_own_spec(plugin):
    """``bench all``'s case list is its spec (bench/studies/all.toml) and every plugin method it names nowhere."""
    from bench.harness.cases import all_cases
    from bench.studies.sweep import bench_all_table

    before = all_cases(["salute"], quick=True, table=bench_all_table())
    plugin("all_plugin_methods", PLUGIN.replace("{name}", "all_plugin_qp"))
    after = all_cases(["salute"], quick=True, table=bench_all_table())
    assert [c.id for c in after] == [c.id for c in before] + ["salute/all_plugin_qp[default]/open_loop"]


CLAIMING_PLUGIN = '''
from dataclasses import dataclass

from solvers.kernels.qp import QPSolver
from solvers.method import PerFrameMethod


@dataclass(frozen=True)
class Other:
    tolerance: float = 1.0


METHODS = [PerFrameMethod(name="claiming_qp", description="claims a section of the suite's",
                          factory=lambda backend, settings: QPSolver(bounded=True, backend="dual_newton_numpy"),
                          backend_table={"default": "x"}, sections={"{section}": Other})]
'''


@pytest.mark.parametrize("section, words", [("opensim", "which 'opensim_so' declares as OpenSimSettings"),
                                            ("section", "a name the harness's own settings use"),
                                            ("my.section", "named like a Python identifier")])
def test_a_plugin_cannot_take_a_section_of_the_suite_or_a_name_of_the_settings(tmp_path, section, words):
    """Refused in one line naming the plugin's method, before anything runs; the suite's methods and their
    settings stay as they were (the built-ins are registered before any plugin)."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "claiming_methods.py").write_text(CLAIMING_PLUGIN.replace("{section}", section))
    listed = _bench(["list", "--plugin", "claiming_methods"], site)
    assert listed.returncode == 2 and "method 'claiming_qp'" in listed.stderr and words in listed.stderr, \
        listed.stderr
    assert len(listed.stderr.strip().splitlines()) == 1, listed.stderr


def test_settings_made_before_a_plugin_registered_equal_the_same_settings_after(plugin):
    from bench.harness.settings import Settings

    before = Settings().with_overrides({"pinv.Z": 10.0})
    plugin("late_section_methods", DECLARING_PLUGIN.replace("bench_declaring_pkg.kernel", "late_kernel"))
    after = Settings().with_overrides({"pinv.Z": 10.0})
    assert before == after and before.mine == after.mine  # the late section: its default in both
    assert Settings.from_dict(before.to_dict()) == before and before != Settings()
