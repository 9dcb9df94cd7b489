"""Where the reference data beside the project lives: OpenSim's example models and motions
(``opensim-models/``: arm26, gait10dof18musc, walk3d) and the published arm models the built-in
arm was built from (``reference-models/``: MoBL-ARMS, arm26).  None of it is copied into the
project; the tests and studies that need it skip, or leave its problems out, saying so.

The folder is ``$REDUNDANCY_BENCH_SHARED`` when that is set, else ``../shared`` beside the
project's root.  To get the data elsewhere: OpenSim's example models are in the repository
opensim-org/opensim-models (``Models/Arm26``, ``Models/Gait10dof18musc``); OpenSim Moco's 3-D
walking example is in opensim-org/opensim-core (``OpenSim/Examples/Moco/example3DWalking``);
MoBL-ARMS is on SimTK (simtk.org/projects/upexdyn).  docs/opensim-data.md lays out the folder.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The environment variable that names the folder.
ENV = "REDUNDANCY_BENCH_SHARED"
#: What a skip reason adds: how to give the suite the data.
WHERE = f"(reference data: put it there or set {ENV}; docs/opensim-data.md says where to get it)"


def shared_root() -> Path:
    """The reference-data folder (it may not exist)."""
    value = os.environ.get(ENV)
    return Path(value).expanduser() if value else Path(__file__).resolve().parents[3] / "shared"


def expand(text: str) -> str:
    """A path from a problem file with ``${REDUNDANCY_BENCH_SHARED}`` standing for that folder."""
    return text.replace("${" + ENV + "}", str(shared_root()))
