"""What the harness and the methods may rely on of a problem, whatever its kind: one on a model of our
own format (:class:`problems.arm.problem.Problem`: the built-in arm, or a ``.json`` model from files,
:mod:`problems.files.native_problem`) or one from a user's OpenSim files
(:class:`problems.opensim.problem.OsimProblem`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from problems.frames import FrameSet

#: What a problem may offer beyond its frames, each a name a method can require (``Method.requires``).
EQUATIONS = "equations"
OPENSIM_MODEL = "opensim_model"
OPENSIM_FILES = "opensim_files"
FRAMES_AT = "frames_at"
CAPABILITIES = {
    EQUATIONS: "our equations of its model (a forward simulation, the tracking loop, our collocation on them)",
    OPENSIM_MODEL: "an OpenSim model of it (its own, or ours exported): OpenSim's tools run on it",
    OPENSIM_FILES: "the user's own OpenSim files (the model as it is, its reaction maps, Moco on it)",
    FRAMES_AT: "frame problems at any time of its span (a collocation mesh of the user's own)",
}


def capabilities(problem) -> frozenset[str]:
    """What ``problem`` offers (its ``capabilities``; none declared: none)."""
    return frozenset(getattr(problem, "capabilities", ()) or ())


@runtime_checkable
class Problem(Protocol):
    name: str

    @property
    def description(self) -> str:
        """One line saying what the problem is."""

    @property
    def model(self):
        """Our CasADi model (:class:`problems.arm.equations.ArmModel`), or None for a problem from
        OpenSim files (methods that simulate our model cannot run on it: ``Method.file_modes``)."""

    @property
    def actuators(self) -> tuple[str, ...]:
        """Names of the declared actuators (reserves, residuals), whose columns follow the muscles' in
        the frame problems, in this order."""

    @property
    def frame_only(self) -> bool:
        """Whether a setting changes the frame problems but not the model (modes that simulate the
        model itself cannot honour it)."""

    @property
    def has_lower_bounds(self) -> bool:
        """Whether any variable must carry a stress above zero on some frame (``lb > 0``)."""

    @property
    def capabilities(self) -> frozenset[str]:
        """What it offers beyond its frames (:data:`CAPABILITIES`); a method that requires one it lacks is
        skipped, with the reason, by one rule of the harness."""

    def frames(self) -> FrameSet:
        """The frame problems on the desired motion (built once)."""
