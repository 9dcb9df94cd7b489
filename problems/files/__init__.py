"""Problems from files beyond OpenSim's own: the problem-file reader (``[[problem]]`` tables in TOML, each
routed by its model's suffix to a problem source of ``problems.registry``), a model of the suite's own
format with a motion (``native_problem``), frame problems in a ``.npz`` and their writer (``frame_file``),
and paths under the shared reference data (``shared_data``).  It may import ``problems.arm`` and
``problems.opensim`` (whose motion files it reads), never ``solvers`` nor ``bench``."""
