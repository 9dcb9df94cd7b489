"""Studies and speed checks on top of the harness: the paper's figures (:mod:`~bench.studies.paper`),
sweeps from TOML specs on Dask (:mod:`~bench.studies.sweep`; the specs are this folder's ``*.toml``, the
problem files they name in ``problems/``), the studies (:mod:`~bench.studies.study`) and their readings
(:mod:`~bench.studies.readings`),
and the timed benchmarks (:mod:`~bench.studies.perf`, :mod:`~bench.studies.scale`,
:mod:`~bench.studies.regress`).

They may import the harness, the plots and the report; never the command line (``tests/test_layout.py``).
"""
