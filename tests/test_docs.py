"""The docs cannot drift from the code: every ``python -m bench ...`` command quoted in README.md and
docs/ parses with the suite's own argument parser (synopses with their placeholders filled in), and
every relative link or image resolves."""

import re
import shlex
from pathlib import Path

import pytest

from bench.options import build_parser

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: A value for each placeholder a synopsis uses, of the type its option wants.
PLACEHOLDERS = {"N": "2", "S": "1.0", "F": "6.0", "E": "2.0", "A": "0.0", "W": "1.0", "K": "5", "Z": "1000",
                "XI": "-0.01", "P": "salute", "B": "numba", "M": "open_loop", "DIR": "/tmp/x", "SPEC": "z_and_load",
                "ADDRESS": "tcp://localhost:8786", "KEY=VALUE": "pinv.Z=10", "MODULE": "my_methods",
                "STUDY": "p_criterion", "M.osim": "m.osim", "ik.mot": "ik.mot", "F.npz": "f.npz", "T": "tiny.toml",
                "P.toml": "p.toml", "FILE": "f.sto"}


def _quoted_commands(text: str) -> list[str]:
    """``python -m bench ...`` in inline code and in code blocks (one per line, comments and
    shell chains cut)."""
    found, prose, shell = [], [], None
    for line in re.sub(r"\\\n\s*", " ", text).splitlines():  # shell continuation lines joined
        fence = re.match(r"\s*```(\w*)", line)
        if fence:
            shell = None if shell is not None else fence.group(1) in ("", "bash", "sh", "console")
            continue
        if shell is None:
            prose.append(line)
        elif shell:
            for part in re.split(r"&&|;|\|\|", line.split(" #")[0]):
                part = part.strip()
                if "python -m bench" in part:
                    found.append(part[part.index("python -m bench"):])
    found += re.findall(r"`(python -m bench[^`]*)`", "\n".join(prose))
    return found


def _tokens(command: str) -> list[str]:
    """A command as the parser gets it: brackets of a synopsis opened, the first of alternatives
    taken, ``...`` dropped, placeholders filled in."""
    text = command.replace("\\|", "|")
    text = re.sub(r"\[([^\[\]]*?)\s*\|[^\[\]]*\]", r"\1", text)  # [a | b] -> a
    text = text.replace("[", " ").replace("]", " ").replace("...", " ")
    text = re.sub(r"\s\|\s.*$", "", text)
    tokens = shlex.split(text)[3:]  # after "python -m bench"
    return [PLACEHOLDERS.get(t, t) for t in tokens]


def _commands():
    out = []
    for page in PAGES:
        for command in _quoted_commands(page.read_text()):
            out.append(pytest.param(command, id=f"{page.name}: {command[16:60]}"))
    return out


def test_the_docs_quote_commands():
    assert len(_commands()) >= 30


@pytest.mark.parametrize("command", _commands())
def test_every_quoted_command_parses(command):
    parser = build_parser()
    tokens = _tokens(command)
    subcommands = parser._subparsers._group_actions[0].choices
    if len(tokens) == 1:  # the command's name in prose (`python -m bench sweep`)
        assert tokens[0] in subcommands, command
        return
    if re.search(r"(^|\s)\.\.\.(\s|$)", command.split("[")[0]):  # elided (`run ... --set X`): its options exist
        known = {o for a in subcommands[tokens[0]]._actions for o in a.option_strings}
        assert all(t.split("=")[0] in known for t in tokens[1:] if t.startswith("--")), command
        return
    try:
        parser.parse_args(tokens)
    except SystemExit as exc:
        raise AssertionError(f"{command!r} does not parse as {tokens}") from exc


def _links():
    out = []
    for page in PAGES:
        text = re.sub(r"^\s*```.*?^\s*```", "", page.read_text(), flags=re.S | re.M)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://|#|mailto:", target):
                continue
            out.append(pytest.param(page, target, id=f"{page.name}: {target}"))
    return out


@pytest.mark.parametrize("page, target", _links())
def test_every_relative_link_resolves(page, target):
    assert (page.parent / target.split("#")[0]).exists(), f"{page.name} links to {target}, which is not there"


def test_every_option_has_help():
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    missing = [f"{name} {a.option_strings or a.dest}" for name, sub in commands.items()
               for a in sub._actions if a.help is None and a.dest != "help"]
    assert not missing, missing


def test_the_front_page_is_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250


def test_the_results_table_is_computed_from_the_reference_run():
    import pandas as pd

    from bench.report import glance_table

    summary = pd.read_csv(ROOT / "results" / "reference" / "summary.csv")
    assert glance_table(summary) in (ROOT / "README.md").read_text()


def _run_figures():
    import importlib.util

    spec = importlib.util.spec_from_file_location("run_figures", ROOT / "scripts" / "run_figures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_run_figure_in_the_pages_is_what_the_reference_runs_records_give():
    """A number from a run (its time, its size, where SO's frames fail, CMC's instants, ...) is written by
    scripts/run_figures.py from results/reference/'s records; a page that says otherwise is named."""
    figures = _run_figures()
    assert figures.disagreements() == []


def test_every_run_figure_is_used_and_every_marked_span_is_a_figure():
    figures = _run_figures()
    used = {name for page in PAGES for name, _ in figures.spans(page.read_text())}
    assert used == set(figures.FIGURES), (sorted(used - set(figures.FIGURES)), sorted(set(figures.FIGURES) - used))


def test_a_page_that_disagrees_with_the_records_is_named(tmp_path, monkeypatch):
    figures = _run_figures()
    page = tmp_path / "page.md"
    page.write_text("took <!-- run:reference_run -->a week<!-- /run -->\n")
    monkeypatch.setattr(figures, "PAGES", [page])
    monkeypatch.setattr(figures, "ROOT", tmp_path)
    records = figures.Records()
    (bad,) = figures.disagreements(records)
    assert "page.md: run:reference_run says 'a week'" in bad and figures.reference_run(records) in bad
    page.write_text(figures.rewrite(page.read_text(), records))
    assert figures.disagreements(records) == []


#: Pages whose timings must all come from records: a time or a ratio outside a marked span is a goal or a size.
TIMED_PAGES = ("docs/performance.md", "docs/paper.md")
_TIMED = re.compile(r"(?<![\w.])(\d+(?:\.\d+)?(?:e[-+]?\d+)?)\s?(µs|ms|min|s|×)(?!\w)")
#: What may precede a typed time or ratio: a goal's comparison, a threshold, a size (n × m), a setting.
_ALLOWED_BEFORE = re.compile(r"(≤|≥|more than|held over|frames at|\d\s×)\s*$")


def _typed_timings(text: str) -> list[str]:
    text = re.sub(r"<!-- run:[a-z0-9_]+ -->.*?<!-- /run -->", "", text, flags=re.S)
    text = re.sub(r"`[^`]*`", "", text)
    found = []
    for m in _TIMED.finditer(text):
        before = text[max(0, m.start() - 12):m.start()]
        after = text[m.end():m.end() + 3]
        if _ALLOWED_BEFORE.search(before) or after.lstrip().startswith(("1", "2", "3", "4", "5", "6", "7", "8", "9")):
            continue
        found.append(f"line {text[:m.start()].count(chr(10)) + 1}: ...{before}{m.group(0)}")
    return found


@pytest.mark.parametrize("page", TIMED_PAGES)
def test_a_timing_on_a_timed_page_comes_from_a_record(page):
    """docs/performance.md and docs/paper.md quote no timing typed by hand: each is a run figure
    (scripts/run_figures.py, from results/perf/, results/scale/, results/reference/, results/paper/),
    a goal or a size."""
    assert _typed_timings((ROOT / page).read_text()) == []


def test_the_typed_timing_check_finds_one():
    assert _typed_timings("the kernel takes 1.25 µs a frame") == ["line 1: ...ernel takes 1.25 µs"]
    assert _typed_timings("goal ≤ 0.3× DAQP; 23 × 121 frames; <!-- run:x -->4.2 ms<!-- /run -->") == []
