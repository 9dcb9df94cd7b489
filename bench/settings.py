"""The harness's default settings: one nested dict, one section per method family.

A case may override any entry by a dotted key (``pinv.Z``, ``collocation.intervals``,
``reserve_weight``); those overrides are part of its case id (``bench.cases``)."""

from __future__ import annotations

import copy
from dataclasses import asdict

from problems.errors import UsageError
from problems.variants import problem_settings
from solvers.collocation_method import collocation_settings
from solvers.static_methods import criterion_settings, pinv_settings
from solvers.tracking import TrackingSettings

MAX_STRESS_NCM2 = 31.39


def default_settings() -> dict:
    return {"tracking": asdict(TrackingSettings()), "active_threshold_Ncm2": 0.01 * MAX_STRESS_NCM2,
            "pinv": pinv_settings(),
            "criterion": criterion_settings(),  # nlp_p's exponent
            # the problem itself (problems.variants): load, speed, noise, strength; part of every case id
            "problem": problem_settings(),
            # problems from OpenSim files, by name (problems.osim_problem.OsimSource as dicts): set by
            # --osim/--motion; a case names the problem, its fingerprint covers the files' content
            "problem_files": {},
            "reserve_weight": None,  # acceleration reserves for the QP solvers (cost w r^2): relaxes the problem
            "case_time_limit_s": 300.0,
            "collocation": collocation_settings(),
            # OpenSim's own default tolerance, so the timing is what a user of SO gets.
            "opensim": {"so_tolerance": 1e-4, "moco_mesh_interval_s": 0.06, "moco_tolerance": 1e-3,
                        # CMC with Thelen muscles (compliant tendons, passive force) takes ~5 min per
                        # simulated second and fails at 0.56 s; with rigid-tendon DGF muscles and no
                        # passive force (our muscle model) it tracks the whole salute in ~40 s.
                        "cmc_muscles": "rigid_muscles", "cmc_reserve_Nm": 1.0, "cmc_duration_s": 3.0,
                        "cmc_time_limit_s": 1200.0}}


class SettingError(UsageError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


def apply_overrides(settings: dict, params: dict) -> dict:
    """A copy of ``settings`` with dotted-key overrides applied; unknown keys are an error
    naming the key and the valid ones at that level."""
    out = copy.deepcopy(settings)
    for key, value in params.items():
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise SettingError(f"unknown setting '{key}' ('{part}' is not a section; sections: "
                               f"{', '.join(k for k, v in node.items() if isinstance(v, dict))})")
            node = node[part]
        if parts[-1] not in node:
            raise SettingError(f"unknown setting '{key}' (valid here: {', '.join(node)})")
        node[parts[-1]] = value
    return out
