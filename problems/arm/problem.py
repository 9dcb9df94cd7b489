"""A problem on a model of this suite's own format: a model, a desired motion, declared
actuators and problem settings, and its frame problems (built once).  The registry
(:mod:`problems.registry`) names the built-in ones; :mod:`problems.files.native_problem` builds one from
a ``.json`` model and a motion file."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from problems.actuators import Actuator, with_actuators
from problems.arm.equations import ArmModel
from problems.arm.motions import Motion
from problems.arm.variants import vary_frames
from problems.protocol import EQUATIONS, MODEL_CONTROL_BOUNDS, OPENSIM_MODEL, PHYSIOLOGY_OFF, PHYSIOLOGY_ON


@dataclass(frozen=True, eq=False)
class Problem:
    name: str
    model: ArmModel
    motion: Motion
    #: Declared actuators (:mod:`problems.actuators`), columns after the muscles'; their names:
    #: :attr:`actuators` (:class:`problems.protocol.Problem`).
    declared_actuators: tuple[Actuator, ...] = ()
    description_text: str = ""
    params: tuple = ()  # (key, value) problem settings applied (problems.arm.variants), sorted
    #: our equations of the model; OpenSim's tools run on the model exported (problems.arm.osim_export)
    #: (its export can be made with muscle physiology or without: OpenSim's SO runs either on it)
    capabilities = frozenset({EQUATIONS, OPENSIM_MODEL, PHYSIOLOGY_ON, PHYSIOLOGY_OFF})

    def offers(self, capability: str) -> bool | None:
        """What follows from its frames (``problems.protocol.offers``): our export gives every muscle
        min_control 0, so its controls' bounds are the frames' where every lower bound is 0."""
        if capability == MODEL_CONTROL_BOUNDS:
            return not self.has_lower_bounds
        return None

    @property
    def frame_only(self) -> bool:
        """Whether a parameter changes the frame problems but not the model (strength): modes
        that simulate the model itself cannot honour it."""
        return dict(self.params).get("strength_scale", 1.0) != 1.0

    @property
    def actuators(self) -> tuple[str, ...]:
        """Names of the declared actuators, in the order of their columns."""
        return tuple(a.name for a in self.declared_actuators)

    @property
    def description(self) -> str:
        return self.description_text or self.motion.description

    @cached_property
    def _frames(self):
        from problems.frames import motion_frames

        frames = motion_frames(self.model, self.motion)
        frames = vary_frames(frames, dict(self.params))
        return with_actuators(frames, self.declared_actuators, self.model.data.max_stress_Ncm2)

    def frames(self):
        """The frame problems on the desired motion (built once per Problem object)."""
        return self._frames

    @property
    def has_lower_bounds(self) -> bool:
        """Whether any muscle must carry a stress above zero (``lb != 0`` somewhere)."""
        return bool((self.frames().lb != 0).any())
