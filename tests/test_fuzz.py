"""Property-based tests (Hypothesis) of every reader and every setting: a file someone sends you,
truncated, mutated or of the wrong types, and any value of any setting, is either read (and then
means what it says) or refused with one line naming what is wrong (a UsageError, exit 2 at the
command line) -- never a traceback.

The inputs are drawn from a fixed seed with a budget that fits CI (the ``ci`` profile, the default);
``pytest tests/test_fuzz.py --hypothesis-profile=long`` tries 20 times as many (docs/commands.md),
and ``--hypothesis-show-statistics`` prints how many each test tried."""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis (the test extra) is not installed")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from problems.errors import UsageError  # noqa: E402

DATA = Path(__file__).parent / "data"
BUDGET = {"ci": 300, "long": 6000}


def budget(share: float = 1.0) -> int:
    """Inputs for one test: the profile's budget (tests/conftest.py registers the profiles) times ``share``."""
    name = settings.get_current_profile_name()
    return max(5, int(BUDGET.get(name, BUDGET["ci"]) * share))


# --- mutations of a valid file ---------------------------------------------------------------------

NUMBERS = ["nan", "inf", "-inf", "1e308", "-1e308", "0", "-0", "1e-320", "-1", "3.5", "1e400", "x", "", "[]", "{}",
           "true", '"a"', "9" * 40]


def mutated(data: bytes) -> st.SearchStrategy[bytes]:
    """Truncations, byte changes, insertions, deletions, a line repeated or dropped, a number replaced."""
    n = len(data)
    lines = data.split(b"\n")

    def flip(changes):
        b = bytearray(data)
        for at, value in changes:
            b[at % n] = value
        return bytes(b)

    def insert(args):
        at, junk = args
        return data[:at] + junk + data[at:]

    def delete(args):
        at, k = args
        return data[:at] + data[at + k:]

    def line_op(args):
        i, op = args
        i %= len(lines)
        out = list(lines)
        if op == 0:
            out.insert(i, lines[i])
        elif op == 1:
            del out[i]
        else:
            out[i], out[-1 - i] = out[-1 - i], out[i]
        return b"\n".join(out)

    def number(args):
        i, word = args
        import re

        spans = [m.span() for m in re.finditer(rb"-?\d+(\.\d+)?([eE][-+]?\d+)?", data)]
        if not spans:
            return data
        a, b = spans[i % len(spans)]
        return data[:a] + word.encode() + data[b:]

    return st.one_of(
        st.integers(0, n).map(lambda k: data[:k]),
        st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, 255)), min_size=1, max_size=6).map(flip),
        st.tuples(st.integers(0, n), st.binary(min_size=1, max_size=40)).map(insert),
        st.tuples(st.integers(0, n), st.integers(1, 200)).map(delete),
        st.tuples(st.integers(0, 10_000), st.integers(0, 2)).map(line_op),
        st.tuples(st.integers(0, 10_000), st.sampled_from(NUMBERS)).map(number),
    )


def one_line_or_ok(call):
    """``call()`` works, or raises a UsageError of one line (what the command line prints, exit 2)."""
    from problems.errors import one_line

    try:
        return call()
    except UsageError as exc:  # anything else (a bug) fails the test with its traceback
        text = one_line(exc)  # as the command line prints it
        assert text.strip() and "Traceback" not in text, repr(exc)
        return None


def _tiny_folder(tmp: Path) -> Path:
    for name in ("tiny2dof.json", "tiny2dof_reach.mot", "tiny2dof.toml"):
        shutil.copy(DATA / name, tmp / name)
    return tmp


def _build(toml: Path):
    from problems.files import problem_file
    from problems.registry import build_file_problems, get_problem

    files = problem_file.read(toml)
    build_file_problems(files)
    for name in files:
        fs = get_problem(name, files=files).frames()
        assert fs.A.shape[0] == fs.t_s.shape[0] and all(map(math.isfinite, fs.A.ravel()[:50]))
    return files


# --- the readers -------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["tiny2dof.toml", "tiny2dof.json", "tiny2dof_reach.mot"],
                         ids=["problem_file", "model_json", "motion"])
def test_a_mutated_problem_model_or_motion_is_read_or_refused_in_one_line(name):
    """The problem file, its .json model and its motion, each mutated (the others as shipped), built to frames."""
    @settings(max_examples=budget())
    @given(data=mutated((DATA / name).read_bytes()))
    def check(data):
        with tempfile.TemporaryDirectory() as tmp:
            folder = _tiny_folder(Path(tmp))
            (folder / name).write_bytes(data)
            one_line_or_ok(lambda: _build(folder / "tiny2dof.toml"))

    check()


SPEC = b'''[sweep]
problems = ["salute"]
modes = ["open_loop"]
plots = [["gap_p2_pct", "pinv.Z"]]
[[methods]]
method = "pinv"
backends = ["numba"]
[[methods]]
method = "qp_bounded"
[grid]
"pinv.Z" = [10.0, 1000.0]
"problem.load_kg" = [0.0, 2.0]
'''


@settings(max_examples=budget())
@given(data=mutated(SPEC))
def test_a_mutated_sweep_spec_is_read_or_refused_in_one_line(data):
    from bench.harness.settings import default_settings
    from bench.studies.sweep import expand, load_spec

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s.toml"
        path.write_bytes(data)

        def check():
            spec = load_spec(path)
            cases = expand(spec, default_settings())
            assert cases

        one_line_or_ok(check)


@pytest.fixture(scope="module")
def stored_run(tmp_path_factory):
    """A run folder of one pinv case (its manifest and case file are what the mutations start from)."""
    from bench.cli import main

    out = tmp_path_factory.mktemp("fuzz") / "run"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out), "--no-plots"]) == 0
    return out


def test_a_mutated_manifest_is_read_or_refused_in_one_line(stored_run):
    from bench.harness.output import check_run_folder, read_manifest

    original = (stored_run / "manifest.json").read_bytes()

    @settings(max_examples=budget())
    @given(data=mutated(original))
    def check(data):
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            shutil.copytree(stored_run, folder / "run")
            (folder / "run" / "manifest.json").write_bytes(data)
            one_line_or_ok(lambda: (check_run_folder(folder / "run"), read_manifest(folder / "run")))

    check()


def test_a_changed_case_file_is_read_as_it_was_or_named_as_damaged(stored_run):
    """Every damage is seen: a case file with bytes changed is either named (left out, rerun by --resume),
    or reads back exactly as it was written (the change fell where nothing is read)."""
    import pandas as pd

    from bench.harness.store import Store

    path = next((stored_run / "cases").glob("*.parquet"))
    original = path.read_bytes()
    row, table = Store.read_row(path), Store.read_table(path).to_pandas()

    @settings(max_examples=budget(2.0))
    @given(data=mutated(original))
    def check(data):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            (out / "cases").mkdir()
            victim = out / "cases" / path.name
            victim.write_bytes(data)
            store = Store(out)
            problem = store.check(victim)  # never raises
            if problem is None:
                assert Store.read_row(victim) == row
                pd.testing.assert_frame_equal(Store.read_table(victim).to_pandas(), table)

    check()


# --- every setting, any value ------------------------------------------------------------------------

def _setting_keys() -> list[str]:
    from dataclasses import fields, is_dataclass

    from bench.harness.settings import Settings, set_by_method

    keys = []
    base = Settings()
    for name in base.names():  # the harness's own, then every registered method's section
        value = getattr(base, name)
        if is_dataclass(value):
            keys += [f"{name}.{g.name}" for g in fields(value) if g.name not in set_by_method(value)]
        else:
            keys.append(name)
    return keys


JSONISH = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30), st.floats(allow_nan=True, allow_infinity=True),
              st.text(max_size=20), st.sampled_from([10**400, -10**400, 2**64, -(2**63) - 1])),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=8)


@pytest.mark.parametrize("key", _setting_keys())
def test_any_value_of_any_setting_is_taken_or_refused_in_one_line(key):
    """Each setting (``--set KEY=VALUE``, a sweep grid, a manifest) with any JSON value: refused in one
    line naming the key, or taken -- and then it round-trips through the manifest's form."""
    from bench.harness.settings import Settings

    @settings(max_examples=budget(0.5))
    @given(value=JSONISH)
    def check(value):
        try:
            s = Settings().with_overrides({key: value})
        except UsageError as exc:
            from problems.errors import one_line

            text = one_line(exc)
            assert "\n" not in text and key.split(".")[-1] in text, text
            return
        assert Settings.from_dict(s.to_dict()) == s

    check()


@settings(max_examples=budget())
@given(options=st.dictionaries(st.sampled_from(
    ["ipopt.tol", "ipopt.max_iter", "ipopt.print_level", "ipopt.output_file", "ipopt.linear_solver", "jit",
     "compiler", "jit_options", "print_time", "ipopt.mu_strategy", "ipopt.hsllib", "ipopt.option_file_name",
     "ipopt", "expand", "ipopt.bound_frac"]), JSONISH, max_size=4))
def test_casadi_options_are_taken_only_as_data_of_the_schema(options):
    """Whatever the table, ``collocation.casadi_options`` either passes the schema (and then holds no
    option that names a file, a compiler or a library) or is refused in one line; nothing is built."""
    from bench.harness.settings import Settings
    from solvers.trajectory.ipopt_options import REFUSED

    try:
        Settings().with_overrides({"collocation.casadi_options": options})
    except UsageError as exc:
        assert "\n" not in str(exc)
        return
    assert not set(options) & set(REFUSED)


OPTIONS = [("pinv", "open_loop", "--Z"), ("pinv", "open_loop", "--xi"), ("pinv", "open_loop", "--time-limit"),
           ("qp_bounded", "open_loop", "--reserves"), ("dc_p2", "trajectory", "--intervals"),
           ("dc_p2", "trajectory", "--max-iter"), ("pinv", "tracking", "--set")]


@pytest.mark.parametrize("solver, mode, option", OPTIONS)
def test_any_value_of_a_run_option_is_taken_or_refused_in_one_line(solver, mode, option, capsys):
    """``bench run`` options with any text: argparse's one-line refusal (exit 2), the settings' own (a
    UsageError), or a case that validates -- everything ``bench run`` checks before it makes a folder."""
    from bench.cli import _harness_settings, case_params
    from bench.harness.cases import Case, validate_case
    from bench.options import build_parser

    words = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**12, 10**12).map(str),
                      st.text(max_size=12), st.sampled_from(["1e10", "1e400", "-0", "nan", "inf", "0x10", "1_000"]))
    if option == "--set":
        keys = st.sampled_from(_setting_keys())
        words = st.tuples(keys, words).map(lambda kv: f"{kv[0]}={kv[1]}")

    @settings(max_examples=budget(0.5))
    @given(value=words)
    def check(value):
        argv = ["run", "--problem", "salute", "--solver", solver, "--mode", mode, f"{option}={value}"]
        if option == "--set":
            argv = argv[:-1] + ["--set", value]
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert err and "Traceback" not in "\n".join(err)
            return

        def validate():
            case = Case.make("salute", solver, args.backend or next(iter(__import__("solvers.registry").registry
                                                                              .get_method(solver).backends)),
                             mode, case_params(args))
            validate_case(case, _harness_settings(args))

        one_line_or_ok(validate)

    check()


@pytest.mark.parametrize("name", ["BENCH_THREADS", "REDUNDANCY_BENCH_CACHE", "REDUNDANCY_BENCH_SHARED",
                                  "REDUNDANCY_BENCH_NO_OPENSIM"])
def test_any_value_of_an_environment_variable_is_taken_or_refused_in_one_line(name, monkeypatch):
    """Every environment variable the suite reads (problems/environment.py) is checked like an option."""
    from problems.environment import check_environment

    @settings(max_examples=budget(0.2))
    @given(value=st.one_of(st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
                                   max_size=12), st.integers(-5, 500).map(str), st.sampled_from(["/etc/passwd", ""])))
    def check(value):
        monkeypatch.setenv(name, value)
        try:
            check_environment()
        except UsageError as exc:
            assert "\n" not in str(exc) and name in str(exc)

    check()


# --- OpenSim's own files: read in the child process, a crash mapped to one line ------------------------

def _osim_case():
    from problems.files.shared_data import shared_root
    from problems.opensim import tool

    if not tool.available():
        pytest.skip("OpenSim is not installed: its .osim and external-loads readers are not fuzzed here")
    arm = shared_root() / "opensim-models" / "arm26"
    if not (arm / "arm26.osim").is_file():
        pytest.skip(f"OpenSim's arm26 example is not in {shared_root()} (see docs/opensim-data.md)")
    motion = next(iter(sorted(arm.glob("*.mot"))), None)
    if motion is None:
        pytest.skip(f"{arm} has no motion")
    return arm / "arm26.osim", motion


@pytest.mark.opensim_fuzz
def test_a_mutated_osim_model_is_read_or_refused_in_one_line():
    """Budgeted apart (each input runs OpenSim's parser in a child process, seconds each)."""
    model, motion = _osim_case()
    original = model.read_bytes()

    @settings(max_examples=budget(0.1))
    @given(data=mutated(original))
    def check(data):
        from problems.opensim.problem import OsimProblem, OsimSource

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.osim"
            path.write_bytes(data)
            one_line_or_ok(lambda: OsimProblem("fuzzed", OsimSource.make(path, motion)).frames())

    check()


@pytest.mark.opensim_fuzz
def test_mutated_external_loads_are_read_or_refused_in_one_line(tmp_path, monkeypatch):
    """OpenSim's external-loads .xml (gait10dof18musc's ground reactions), mutated, for a short window of
    the gait (7 frames, about 1.5 s an input: budgeted apart, as the .osim models)."""
    from problems.files.shared_data import shared_root
    from problems.opensim import tool

    if not tool.available():
        pytest.skip("OpenSim is not installed: its external-loads reader is not fuzzed here")
    gait = shared_root() / "opensim-models" / "gait10dof18musc"
    if not (gait / "subject01_walk_grf.xml").is_file():
        pytest.skip(f"OpenSim's gait10dof18musc example is not in {shared_root()} (see docs/opensim-data.md)")
    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(tmp_path / "cache"))  # every input built, none cached
    original = (gait / "subject01_walk_grf.xml").read_bytes()

    @settings(max_examples=budget(0.03))
    @given(data=mutated(original))
    def check(data):
        from problems.opensim.problem import OsimProblem, OsimSource

        with tempfile.TemporaryDirectory() as tmp:
            shutil.copy(gait / "subject01_walk_grf.mot", tmp)
            loads = Path(tmp) / "loads.xml"
            loads.write_bytes(data)
            one_line_or_ok(lambda: OsimProblem("fuzzed", OsimSource.make(
                gait / "subject01.osim", gait / "subject01_walk_IK.mot", lowpass_hz=6.0, start_s=0.6, end_s=0.7,
                external_loads=loads, actuators=gait / "gait10dof_Reserve_Actuators.xml")).frames())

    check()


def test_the_budgets_are_what_the_docs_say():
    """The ci profile's budget (inputs per reader and per setting) as docs/commands.md states it."""
    text = (Path(__file__).parents[1] / "docs" / "commands.md").read_text()
    assert f"{BUDGET['ci']} inputs" in text and f"{BUDGET['long']} inputs" in text
