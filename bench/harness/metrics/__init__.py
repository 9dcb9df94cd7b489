"""Metrics: registered functions, each declaring the summary columns it writes (:mod:`.registry`: the
registry, the glossary and what a metric sees, :class:`Scoring`), and the suite's own metrics, registered here
in the summary's column order: those of every row (:mod:`.core`), then what a row's forces mean physically
(:mod:`.physical`: actuators, EMG, joint loads, contact force, ...).  They import the registry, never the
package; nothing below ``bench.harness`` imports them.

Adding a metric: one function in any module imported before scoring, e.g.::

    @metric("peak_stress", columns={"stress_peak_Ncm2": "largest muscle stress over solved frames (N/cm²)"})
    def peak_stress(ctx):
        return {"stress_peak_Ncm2": ctx.worst_of(np.nanmax(ctx.sigma[:, :ctx.run.n_muscles], axis=1))}

``bench report DIR --rescore`` recomputes every metric from the runs stored in DIR.
"""

from bench.harness.metrics import core, physical  # noqa: F401  (registers the metrics, in this order)
from bench.harness.metrics.core import activation_scale, own_criterion_p
from bench.harness.metrics.registry import (
    DuplicateColumnError,
    Metric,
    Scoring,
    UndeclaredColumnError,
    check_row,
    criterion,
    glossary,
    metric,
    metrics,
    report_columns,
    summary_columns,
)

__all__ = ["DuplicateColumnError", "Metric", "Scoring", "UndeclaredColumnError", "activation_scale", "check_row",
           "criterion", "glossary", "metric", "metrics", "own_criterion_p", "report_columns", "summary_columns"]
