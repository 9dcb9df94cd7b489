"""What the harness and the methods may rely on of a problem, whatever its kind: one on a model of our
own format (:class:`problems.arm.problem.Problem`: the built-in arm, or a ``.json`` model from files,
:mod:`problems.files.native_problem`) or one from a user's OpenSim files
(:class:`problems.opensim.problem.OsimProblem`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from problems.frames import FrameSet

#: What a problem may offer beyond its frames, each a name a method can require (``Method.requires``).  The
#: first four a problem declares (its ``capabilities``); the others follow from its frames or its source, and a
#: problem is asked for them only when a method requires one (:func:`offers`: a problem's frames may take
#: minutes to build).
EQUATIONS = "equations"
OPENSIM_MODEL = "opensim_model"
OPENSIM_FILES = "opensim_files"
FRAMES_AT = "frames_at"
ZERO_LOWER_BOUNDS = "zero_lower_bounds"
MODEL_FRAMES = "model_frames"
ACTUATORS_IN_MODEL = "actuators_in_model"
FINITE_STRENGTH = "finite_strength"
MODEL_CONTROL_BOUNDS = "model_control_bounds"
PHYSIOLOGY_ON = "physiology_on"
PHYSIOLOGY_OFF = "physiology_off"
CAPABILITIES = {
    EQUATIONS: "our equations of its model (a forward simulation, the tracking loop, our collocation on them)",
    OPENSIM_MODEL: "an OpenSim model of it (its own, or ours exported): OpenSim's tools run on it",
    OPENSIM_FILES: "the user's own OpenSim files (the model as it is, its reaction maps, Moco on it)",
    FRAMES_AT: "frame problems at any time of its span (a collocation mesh of the user's own)",
    ZERO_LOWER_BOUNDS: "lower bounds 0 on every variable of every frame",
    MODEL_FRAMES: "frame problems that are its model's own (a setting such as strength_scale changes the frames, "
                  "not the model that a mode simulating the model works on)",
    ACTUATORS_IN_MODEL: "its declared actuators in the model that the mode works on (none declared, or the user's "
                        "own model and actuator files; our model and its export have none of the declared ones)",
    FINITE_STRENGTH: "every muscle's deliverable stress finite and > 0 on every frame (an activation's scale)",
    MODEL_CONTROL_BOUNDS: "an OpenSim model whose controls' lower bounds are the frames' (the user's model as it "
                          "is, without --min-control; our export gives every muscle min_control 0, so frames whose "
                          "lower bounds are all 0)",
    PHYSIOLOGY_ON: "bounds from the muscles' physiology, force-length-velocity (--physiology, or physiology = true "
                   "in a problem file; without it the method's backend for physiology off runs)",
    PHYSIOLOGY_OFF: "bounds from the muscles' peak isometric force alone (physiology off; with --physiology the "
                    "method's backend for physiology on runs)",
}


def _muscle_strength_finite(problem) -> bool:
    fs = problem.frames()
    ub = fs.ub[:, :fs.n_muscles]
    return bool(((ub > 0) & (ub < float("inf"))).all())


#: How a capability that follows from the problem is decided when the problem does not say (its ``offers``).
DERIVED = {
    ZERO_LOWER_BOUNDS: lambda problem: not problem.has_lower_bounds,
    MODEL_FRAMES: lambda problem: not problem.frame_only,
    ACTUATORS_IN_MODEL: lambda problem: not problem.actuators,
    FINITE_STRENGTH: _muscle_strength_finite,
}


def capabilities(problem) -> frozenset[str]:
    """What ``problem`` declares it offers (its ``capabilities``; none declared: none)."""
    return frozenset(getattr(problem, "capabilities", ()) or ())


def offers(problem, capability: str) -> bool:
    """Whether ``problem`` offers ``capability``: declared (``capabilities``), else said by the problem itself
    (its ``offers(capability)``, True, False or None for "ask the frames"), else decided from its frames
    (:data:`DERIVED`); a capability none of these knows is not offered."""
    said = _said(problem, capability)
    return bool(DERIVED[capability](problem)) if said is None else said


def _said(problem, capability: str) -> bool | None:
    """What ``problem`` declares or says of ``capability`` without its frames (None: only its frames can say)."""
    if capability in capabilities(problem):
        return True
    own = getattr(problem, "offers", None)
    said = own(capability) if callable(own) else None
    if said is not None:
        return bool(said)
    return None if capability in DERIVED else False


def lacking(problem, needs) -> list[str]:
    """The capabilities of ``needs`` that ``problem`` does not offer, sorted.  What it declares or says of itself
    is asked first; its frames (which may take minutes to build, or fail to) only where that lacks nothing."""
    said = {c: _said(problem, c) for c in sorted(needs)}
    missing = [c for c, v in said.items() if v is False]
    if missing:
        return missing
    return [c for c, v in said.items() if v is None and not DERIVED[c](problem)]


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

    # optional: ``offers(capability) -> bool | None``, what it says of a capability it does not declare (None:
    # decide it from its frames, :func:`offers`)

    def frames(self) -> FrameSet:
        """The frame problems on the desired motion (built once)."""
