"""What the harness and the methods may rely on of a problem, whatever its kind: one on a model of our
own format (:class:`problems.arm.problem.Problem`: the built-in arm, or a ``.json`` model from files,
:mod:`problems.native_problem`) or one from a user's OpenSim files
(:class:`problems.opensim.problem.OsimProblem`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from problems.frames import FrameSet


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

    def frames(self) -> FrameSet:
        """The frame problems on the desired motion (built once)."""
