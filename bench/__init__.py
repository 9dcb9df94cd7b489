"""The benchmark: ``bench.harness`` (cases, running them serially or on Dask, scoring, the store), the
studies and speed checks built on it (``bench.studies``), and the front ends here: the command line
(:mod:`bench.cli`, ``python -m bench``), the report (:mod:`bench.report`) and the plots (:mod:`bench.plots`).

It may import ``solvers`` and ``problems``; nothing below it imports ``bench``; the harness never imports
a front end or a study (``tests/test_layout.py``)."""

import problems  # noqa: F401  (thread caps before numpy loads)
