"""The reliability pass's reproductions (``../shared/repro/``), each as a test of the wanted
behaviour: nothing of the user's deleted, a damaged or misplaced file named and rerun, every bad
value refused in one line (exit status 2, no output folder made)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cases import Case
from bench.cli import main, run_cases
from bench.settings import default_settings
from bench.store import Store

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
