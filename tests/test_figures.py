"""Every figure type rendered on a small run and checked for what can be checked without eyes:
text sizes at a journal's printed width, one line per backend in the pinv-gap plot, failed rows
present and named, failed cases' plots titled so, sweep axes labelled with units."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
from matplotlib.text import Text  # noqa: E402

from bench import plots  # noqa: E402
from bench.harness.cases import Case  # noqa: E402
from bench.harness.run import run_cases  # noqa: E402
from bench.harness.settings import default_settings  # noqa: E402
from bench.report import build  # noqa: E402


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("figures")
    cases = [Case("salute", "pinv", "numba", "open_loop"), Case("salute", "pinv", "numba", "tracking"),
             Case("salute", "pinv", "numpy", "open_loop"), Case("salute", "qp_bounded", "dual_newton", "open_loop"),
             Case.make("salute", "qp_nonneg", "dual_newton", "open_loop", {"reserve_weight": 0.001})]  # fails
    run_cases(cases, out, default_settings(), resume=False, write_stresses=True, progress=False)
    return out, cases


@pytest.fixture
def captured(monkeypatch):
    """Every figure save_all writes, kept (name -> figure) before it is closed."""
    seen = {}
    real = plots.save

    def keep(fig, out, name, pdf="report", **kw):
        seen[name] = fig
        fig.canvas.draw()  # lay out the text as it is printed
        seen[name + ":texts"] = [(t.get_text(), t.get_fontsize()) for t in fig.findobj(Text)
                                 if t.get_visible() and t.get_text().strip()]
        seen[name + ":width"] = fig.get_size_inches()[0]
        return real(fig, out, name, pdf, **kw)

    monkeypatch.setattr(plots, "save", keep)
    return seen


def test_every_figure_is_legible_at_its_printed_width(small_run, captured):
    out, _ = small_run
    build(out, with_plots=True)
    names = [k for k in captured if ":" not in k]
    assert {"cost_vs_runtime_salute", "pinv_gap_salute", "active_counts_salute", "tracking_error_salute",
            "trajectories_salute", "stresses_salute_pinv_open_loop"} <= set(names)
    import matplotlib.image as mpimg

    for name in names:
        width = captured[name + ":width"]
        assert width <= plots.DOUBLE_COLUMN_IN + 1e-9, (name, width)
        # as saved (cropped to what it draws, 0.1 in padding each side): no legend beyond the printed width
        saved_in = mpimg.imread(out / f"{name}.png").shape[1] / 110
        assert saved_in <= width + 0.25, (name, saved_in, width)
        small = [(text, size) for text, size in captured[name + ":texts"] if size < 7]
        assert not small, (name, small[:5])


def test_pinv_gap_draws_one_line_per_backend_and_mode_in_time_order(small_run):
    from bench.harness.store import Store

    out, _ = small_run
    frames = Store(out).frames()
    fig, ax = plots.figure()
    plots.pinv_gap(ax, frames)
    pairs = frames[frames["solver"] == "pinv"].groupby(["backend", "mode"]).ngroups
    assert pairs == 3 and len(ax.lines) == pairs
    for line in ax.lines:
        assert np.all(np.diff(line.get_xdata()) > 0), f"{line.get_label()} jumps back in time"
    assert sorted(line.get_label() for line in ax.lines) == ["numba, open loop", "numba, tracking",
                                                             "numpy, open loop"]


def test_cost_vs_runtime_shows_failed_rows_as_failed(small_run):
    out, cases = small_run
    summary = pd.read_csv(out / "summary.csv")
    failed = summary[summary["status"] == "failed"]
    assert len(failed) == 1
    fig, axes = plots.plt.subplots(1, 2, sharey=True)
    plots.cost_vs_runtime(axes, summary)
    labels = [t.get_text() for t in axes[0].get_yticklabels()]
    assert len(labels) == summary["time_solve_s"].notna().sum()
    assert any("qp_nonneg" in lb and "(failed)" in lb for lb in labels)
    markers = {c.get_paths()[0].vertices.shape[0] for c in axes[0].collections if len(c.get_offsets())}
    assert len(markers) >= 2  # circles and the failed rows' crosses differ
    legend = [t.get_text() for t in axes[1].get_legend().get_texts()]
    assert legend == ["open loop", "tracking", "trajectory", "failed (no gap)"]


def test_a_failed_case_plot_says_failed(small_run, captured):
    out, _ = small_run
    build(out, with_plots=True)
    titles = [text for text, _ in captured["stresses_salute_qp_nonneg_open_loop:texts"]]
    assert any("qp_nonneg" in t and "failed" in t for t in titles)
    assert not any("failed" in t for t, _ in captured["stresses_salute_qp_bounded_open_loop:texts"])


def test_stress_plot_names_the_muscles_that_matter_and_greys_the_rest(small_run):
    from bench.harness.store import Store, stresses_long

    out, cases = small_run
    frames = Store(out).frames()
    muscles = [c[len("stress_"):-len("_Ncm2")] for c in frames.columns if c.startswith("stress_")]
    long = stresses_long(frames[frames["case_id"] == cases[3].id], muscles)
    fig, ax = plots.figure(width_in=plots.DOUBLE_COLUMN_IN)
    plots.stresses(ax, long, None, 31.39)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert len(labels) == plots.NAMED_MUSCLES + 1 and labels[-1] == f"{30 - plots.NAMED_MUSCLES} others"
    peak = long.groupby("muscle")["stress_Ncm2"].max().sort_values(ascending=False)
    assert labels[:plots.NAMED_MUSCLES] == list(peak.index[:plots.NAMED_MUSCLES])


def test_sweep_plot_axes_carry_units_and_the_band_is_named():
    from bench.harness.metrics import glossary
    from bench.studies.sweep import axis_label, metric_label, plot_metric

    assert axis_label("pinv.xi_Ncm2") == "pinv.xi (N/cm²)" and axis_label("problem.load_kg") == "problem.load (kg)"
    assert axis_label("pinv.Z") == "pinv.Z"
    words = glossary([])
    assert metric_label("gap_p2_pct", words) == "gap_p2_pct (%)"
    rows = [{"problem": "salute", "solver": "pinv", "backend": "numba", "status": "ok", "param_pinv.Z": z,
             "param_problem.load_kg": load, "gap_p2_pct": 0.1 * load + 1 / z}
            for z in (10.0, 1000.0) for load in (0.0, 2.0)]
    fig, ax = plots.figure()
    plot_metric(ax, pd.DataFrame(rows), "gap_p2_pct", "pinv.Z", words)
    assert ax.get_xlabel() == "pinv.Z" and ax.get_ylabel() == "gap_p2_pct (%)" and ax.get_title()
    assert "band: range over the other parameters" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_sweep_report_table_shows_the_parameters(tmp_path):
    cases = [Case.make("salute", "pinv", "numpy", "open_loop", {"pinv.Z": z}) for z in (10.0, 1000.0)]
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    text = build(tmp_path, with_plots=False).read_text()
    header = next(line for line in text.splitlines() if line.startswith("| method"))
    assert "pinv.Z" in header
    rows = [line for line in text.splitlines() if line.startswith("| pinv [numpy]")]
    assert len(rows) == 2 and {rows[0].split(" | ")[2], rows[1].split(" | ")[2]} == {"10", "1000"}
    details = (tmp_path / "details.md").read_text()
    assert "param_pinv.Z" in next(line for line in details.splitlines() if line.startswith("| problem"))


def test_report_md_is_one_short_page_and_details_md_holds_every_column(tmp_path):
    """report.md: per problem the backends standing for their methods in a table of the columns with a value
    there (an all-empty column, as tracking error on open-loop rows, is left out), the other backends in one
    line each saying how far their gap is from the first backend's, skipped cases one line per reason (the
    method's own name taken out, so that methods skipped for one reason share it); details.md: every report
    column of every case."""
    import pandas as pd

    cases = [Case("salute", "pinv", "numba", "open_loop"), Case("salute", "pinv", "numpy", "open_loop"),
             Case("salute", "qp_bounded", "dual_newton", "open_loop"),
             Case("salute", "qp_bounded", "daqp", "open_loop"), Case("salute", "qp_nonneg", "dual_newton", "open_loop")]
    out = tmp_path / "o"
    run_cases(cases, out, default_settings(), resume=False, write_stresses=False, progress=False)
    summary = pd.read_csv(out / "summary.csv")
    # two skipped rows for one reason (their messages name their own methods), as OpenSim-file problems give
    for solver in ("dc_p2", "dc_p3"):
        summary.loc[len(summary)] = {**summary.iloc[0].to_dict(), "solver": solver,
                                     "case_id": f"salute/{solver}[trapezoidal]/trajectory", "backend": "trapezoidal",
                                     "mode": "trajectory",
                                     "status": "skipped", "message": f"{solver} in mode trajectory needs our model"}
    summary.to_csv(out / "summary.csv", index=False)
    from bench.harness.store import Store

    for path in Store(out).files():  # the summary alone, so that the report reads the rows above
        path.unlink()
    text = build(out, with_plots=False).read_text()
    table = [line for line in text.splitlines() if line.startswith("| ")]
    header = table[0]
    assert "tracking RMS" not in header  # open loop only: no value, no column
    assert [line.split(" | ")[0] for line in table[1:]] == ["| pinv [numba]", "| qp_bounded [dual_newton]",
                                                              "| qp_nonneg [dual_newton]"]
    assert "gap to optimum (%)" in header and "gap Σσ² (%)" not in header  # the same numbers here: shown once
    agree = [line for line in text.splitlines() if line.startswith("- qp_bounded open_loop: 1 other backend (daqp)")]
    assert len(agree) == 1 and "percentage points of [dual_newton]'s" in agree[0]
    skipped = [line for line in text.splitlines() if line.startswith("- not run")]
    assert skipped == ["- not run (2 cases): dc_p2 trajectory [trapezoidal], dc_p3 trajectory [trapezoidal]: "
                       "the method needs our model"]  # the mode is on the line already
    details = (out / "details.md").read_text()
    assert "| problem | solver | backend | mode | status |" in details
    assert sum(line.startswith("| salute |") for line in details.splitlines()) >= len(summary) - 2


def test_report_figures_are_drawn_as_pdf_too_and_every_figure_with_pdf_all(tmp_path):
    out = tmp_path / "o"
    run_cases([Case("salute", "pinv", "numba", "open_loop")], out, default_settings(), resume=False,
              write_stresses=True, progress=False)
    build(out)
    pdfs = {p.stem for p in out.glob("*.pdf")}
    assert pdfs == {"cost_vs_runtime_salute", "pinv_gap_salute"}  # report.md's figures
    assert {p.stem for p in out.glob("*.png")} > pdfs  # every figure as PNG
    build(out, pdf="all")
    assert {p.stem for p in out.glob("*.pdf")} == {p.stem for p in out.glob("*.png")}
    build(out)  # back to the default: the other PDFs, which would not match a later run, are gone
    assert {p.stem for p in out.glob("*.pdf")} == pdfs


def test_figures_drawn_by_worker_processes_are_the_figures_drawn_here(small_run, tmp_path, monkeypatch):
    """save_all draws the main job's ~60 figures in forked workers; the files (names, sizes in pixels) and
    the stems it returns are those of drawing them one after another in this process."""
    import json
    import shutil

    import matplotlib.image as mpimg

    from bench.report import _frames

    out, _ = small_run
    man = json.loads((out / "manifest.json").read_text())
    summary = pd.read_csv(out / "summary.csv")
    frames, stresses = _frames(out, man["muscles"])
    drawn = {}
    for workers in (1, 2):
        folder = tmp_path / f"w{workers}"
        shutil.copytree(out, folder)
        for png in folder.glob("*.png"):
            png.unlink()
        stems = plots.save_all(folder, summary, frames, stresses, man["dofs"], man["pcsa_cm2"], workers=workers)
        drawn[workers] = (stems, {p.name: mpimg.imread(p).shape for p in sorted(folder.glob("*.png"))})
    assert drawn[1][0] == drawn[2][0] and len(drawn[1][0]) >= 6
    assert drawn[1][1] == drawn[2][1]
