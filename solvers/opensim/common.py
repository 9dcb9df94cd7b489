"""What the OpenSim methods share: writing our model, motion and hand load for OpenSim's
tools (which run in a child process, :mod:`problems.opensim.tool`), reading OpenSim's own
kinematics back, and rebuilding our frames there so that the harness certifies OpenSim's
answer on the motion OpenSim itself differentiated."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from problems.arm.osim_export import write_osim
from problems.frames import build_frames
from problems.opensim import tool as opensim_tool
from problems.opensim.io import write_external_loads, write_motion
from problems.protocol import MODEL_CONTROL_BOUNDS, OPENSIM_MODEL
from problems.schema import within
from solvers.method import BaseMethod


@dataclass(frozen=True)
class OpenSimSettings:
    """The harness's ``opensim`` section.  SO's tolerance is OpenSim's own default, so that the
    timing is what a user of SO gets.  CMC with Thelen muscles (compliant tendons, passive force)
    takes ~5 min per simulated second and fails at 0.56 s; with rigid-tendon DeGroote-Fregly
    muscles and no passive force (our muscle model) it tracks the whole salute in ~40 s."""

    so_tolerance: float = field(default=1e-4, metadata=within(0.0, 1.0, low_open=True))
    moco_mesh_interval_s: float = field(default=0.06, metadata=within(1e-4, 10.0))
    moco_tolerance: float = field(default=1e-3, metadata=within(0.0, 1.0, low_open=True))
    #: On problems from OpenSim files: Moco's constraint tolerance (its own default, 1e-3, cannot meet
    #: our 1e-6 certificate), and reserves it adds on every coordinate (0: none; then declared actuators)
    moco_constraint_tolerance: float = field(default=1e-8, metadata=within(0.0, 1.0, low_open=True))
    moco_reserves_Nm: float = field(default=0.0, metadata=within(0.0, 1e6))
    #: On problems from OpenSim files: MocoInverse's tendons, "rigid" or "compliant" (its implicit form, the
    #: tendon force's derivative minimised with weight 0.01), compared with solvers.trajectory.tendon_collocation
    moco_tendon: str = "rigid"
    cmc_muscles: str = "rigid_muscles"
    cmc_reserve_Nm: float = field(default=1.0, metadata=within(0.0, 1e6))
    cmc_duration_s: float = field(default=3.0, metadata=within(0.0, 3600.0, low_open=True))
    cmc_time_limit_s: float = field(default=1200.0, metadata=within(0.0, 1e7, low_open=True))
    #: CMC's look-ahead window (s), its integrator's error tolerance and its optimizer's convergence tolerance
    cmc_window_s: float = field(default=0.01, metadata=within(0.0, 1.0, low_open=True))
    cmc_integrator_tolerance: float = field(default=1e-5, metadata=within(0.0, 1.0, low_open=True))
    cmc_optimizer_tolerance: float = field(default=1e-5, metadata=within(0.0, 1.0, low_open=True))
    #: MocoInverse's own limit: a gait cycle of an 80-muscle model takes minutes (the knee patient's: 196 s
    #: alone on 2 CPUs, past the harness's default 300 s on a busy machine)
    moco_time_limit_s: float = field(default=1200.0, metadata=within(0.0, 1e7, low_open=True))

    def __post_init__(self) -> None:
        reserves = self.moco_reserves_Nm
        if isinstance(reserves, bool) or not isinstance(reserves, (int, float)) or not reserves >= 0:
            raise ValueError(f"opensim.moco_reserves_Nm must be a number >= 0, got {reserves!r}")
        if self.moco_tendon not in ("rigid", "compliant"):
            raise ValueError(f"opensim.moco_tendon must be 'rigid' or 'compliant', got {self.moco_tendon!r}")
        for name in ("so_tolerance", "moco_mesh_interval_s", "moco_tolerance", "moco_constraint_tolerance",
                     "cmc_duration_s", "cmc_time_limit_s", "moco_time_limit_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"opensim.{name} must be a number > 0, got {value!r}")


#: Why every OpenSim method cannot run where OpenSim is absent (``unavailable``).
NOT_INSTALLED = "OpenSim is not installed (pip install opensim, or the project's [opensim] extra)"


class OpenSimMethod(BaseMethod):
    """Base of the OpenSim methods: skipped (with the reason) where OpenSim is not installed."""

    settings_sections = ("opensim",)
    sections = {"opensim": OpenSimSettings}

    #: its work is an external program's (OpenSim's tool, single-threaded, in a process of its own): the harness
    #: runs such cases in a lane beside ours (bench.harness.run.lanes)
    runs_beside = True
    #: entries of the opensim section only CMC reads (left out of the other tools' case ids)
    CMC_ONLY = ("cmc_window_s", "cmc_integrator_tolerance", "cmc_optimizer_tolerance")

    def requires(self, mode: str, backend: str) -> frozenset[str]:
        # OpenSim's tools run on an OpenSim model (ours exported, or the user's) as it is: its controls' bounds
        # must be the frames'
        return frozenset({OPENSIM_MODEL, MODEL_CONTROL_BOUNDS})

    def unavailable(self, backend: str) -> str | None:
        return None if opensim_tool.available() else NOT_INSTALLED

    def parameters(self, backend: str, mode: str, settings) -> dict:
        own = {s: settings.section(s) for s in self.settings_sections}
        own["opensim"] = settings.section("opensim", without=() if self.reads_cmc else self.CMC_ONLY)
        return own

    reads_cmc = False

    @staticmethod
    def work_folder(workdir: Path) -> Path:
        """The case's own folder (``workdir``: the harness gives each case one, keyed like its case
        file), made here; a folder reached through a link is refused (the suite writes nothing outside
        the run folder, and what is behind a link is the user's)."""
        import shutil

        work = Path(workdir)
        for place in (work.parent, work):
            if place.is_symlink():
                raise RuntimeError(f"{place} is a link (to {os.path.realpath(place)}): the suite writes nothing "
                                   f"outside the run folder; remove the link, or run into another --out")
        if work.exists():  # an earlier run's, or one left by a crash: made anew, so that nothing in it (a link
            shutil.rmtree(work)  # to a file elsewhere) is written through; rmtree unlinks links, never follows them
        work.mkdir(parents=True)
        return work

    @classmethod
    def prepare(cls, name: str, problem, backend: str, workdir: Path, actuators: str, reserves_Nm: float = 0.0
                ) -> tuple[Path, float, list[str]]:
        """Write the model, the desired motion and (for a loaded problem) the hand load as
        ExternalLoads; returns (work dir, seconds taken, extra tool arguments)."""
        if not opensim_tool.available():  # unavailable() says so first: reaching here is a bug
            raise RuntimeError(NOT_INSTALLED)
        work = cls.work_folder(workdir)
        t0 = time.perf_counter()
        data, motion = problem.model.data, problem.motion
        write_osim(data, work / "arm30.osim", actuators, reserves_Nm)
        write_motion(work / "motion.mot", motion.t_s, motion.q_rad, list(data.coordinates))
        extra = []
        if np.any(motion.f_hand_N != 0):
            write_external_loads(work / "hand_load.xml", motion.t_s, motion.f_hand_N, data.hand_point.body,
                                 data.hand_point.location_m)
            extra = ["--external-loads", str(work / "hand_load.xml")]
        return work, time.perf_counter() - t0, extra


def opensim_frames(problem, work: Path, t_s: np.ndarray):
    """Our frame problems at OpenSim's own kinematics (the quintic GCV spline of the motion
    file it was given: q, q', q'' at ``t_s``), with the hand load at those times."""
    np.save(work / "times.npy", np.asarray(t_s, dtype=float))
    opensim_tool.run("kinematics", "--model", str(work / "arm30.osim"), "--motion", str(work / "motion.mot"),
                     "--times", str(work / "times.npy"), "--out", str(work / "kinematics.npz"))
    kin = np.load(work / "kinematics.npz")
    motion = problem.motion
    idx = nearest_frames(motion.t_s, t_s)
    return build_frames(problem.model, t_s, kin["q"], kin["qd"], kin["qdd"], motion.f_hand_N[idx]), idx


def nearest_frames(t_frames: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Index of the frame at (or just after, within 1e-9 s) each time."""
    return np.clip(np.searchsorted(t_frames, np.asarray(t_s) - 1e-9), 0, t_frames.size - 1)
