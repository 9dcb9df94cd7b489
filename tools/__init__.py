"""Maintainer tools, not installed with the suite (``pyproject.toml`` lists ``bench``, ``solvers`` and
``problems`` only): they build and document the built-in arm from the published OpenSim models in
``../shared/reference-models`` and need OpenSim.  Run from the project's root:

    python -m tools.build_model --reference ../shared/reference-models --out problems/data/arm30.json
    python -m tools.fit_paths --reference ../shared/reference-models
    python -m tools.model_card --reference ../shared/reference-models

Their outputs stay where the suite reads them: ``problems/data/arm30.json`` and ``docs/model_card.md``.
They may import ``problems``; nothing in ``bench``, ``solvers`` or ``problems`` imports them.
"""
