"""The harness proper: what a case is (:mod:`~bench.harness.cases`), running cases one at a time or on
Dask (:mod:`~bench.harness.run`, :mod:`~bench.harness.engine`, :mod:`~bench.harness.worker`,
:mod:`~bench.harness.execute`), scoring every answer with one code (:mod:`~bench.harness.scoring`,
:mod:`~bench.harness.metrics`), the settings, and the results store (:mod:`~bench.harness.store`,
:mod:`~bench.harness.runs`, :mod:`~bench.harness.output`, :mod:`~bench.harness.rescore`).

It may import ``solvers`` and ``problems``; never a front end (:mod:`bench.cli`, :mod:`bench.report`,
:mod:`bench.plots`) nor a study (:mod:`bench.studies`) (``tests/test_layout.py``).
"""
