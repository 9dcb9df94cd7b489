"""Joint loads, whatever the problem's kind: the affine map from a row's forces to its joint reactions
(:class:`ReactionMap`), built by our own equations for a problem on a model of our format
(:mod:`problems.arm.loads`) and by OpenSim for one from OpenSim files (:mod:`problems.opensim.loads`);
:func:`problems.registry.joint_loads_of` gives a problem's."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True, eq=False)
class ReactionMap:
    """Joint reactions ``C @ F + d`` at T states, each the force then the moment a joint exerts on its child
    with the row's forces in place of the actuators' (OpenSim JointReaction's definition: forward dynamics
    under those forces; for forces that satisfy the frame's equations, the prescribed motion): in the
    child's body frame, at the child frame's origin (``point``, m, in the body); F (T, k) the forces of
    ``actuators`` in their order (N along a muscle's path; N or N m for the other actuators)."""

    t_s: np.ndarray  # (T,)
    C: np.ndarray  # (T, J, 6, k)
    d: np.ndarray  # (T, J, 6)
    point: np.ndarray  # (T, J, 3)
    joints: tuple[str, ...]
    bodies: tuple[str, ...]
    actuators: tuple[str, ...]
    #: a muscle's F_max, another actuator's optimal force (N, N m): what its control 1 is
    force_per_unit_control: np.ndarray
    mass_kg: float  # the model's total mass
    #: each column's coordinate (a CoordinateActuator's; "" for the others), the coordinates of the joints to
    #: ground (a floating base's: residual actuators act on them), the COM (T, 3) m, the up direction (against
    #: gravity) and the sum of the external forces (T, 3) N, in ground
    actuator_coordinate: tuple[str, ...] = ()
    root_coordinates: tuple[str, ...] = ()
    com_m: np.ndarray | None = None
    up: np.ndarray | None = None
    external_force_N: np.ndarray | None = None
    #: the stress (N/cm^2) of a muscle at control 1: its force is sigma / sigma_max x force_per_unit_control
    #: (None: the suite's, 31.39, as on OpenSim models; a model of our format carries its own)
    sigma_max_Ncm2: float | None = None

    @classmethod
    def from_terms(cls, d: dict) -> "ReactionMap":
        return cls(t_s=np.asarray(d["t"], dtype=float), C=d["C"], d=d["d"], point=d["point"],
                   joints=tuple(str(x) for x in d["joints"]), bodies=tuple(str(x) for x in d["bodies"]),
                   actuators=tuple(str(x) for x in d["actuators"]),
                   force_per_unit_control=np.asarray(d["force_per_unit_control"], dtype=float),
                   mass_kg=float(d["mass_kg"]), actuator_coordinate=tuple(str(x) for x in d["actuator_coordinate"]),
                   root_coordinates=tuple(str(x) for x in d["root_coordinates"]), com_m=d["com_m"], up=d["up"],
                   external_force_N=d["external_force_N"])

    def take(self, idx) -> "ReactionMap":
        """The map at some of its states."""
        return replace(self, t_s=self.t_s[idx], C=self.C[idx], d=self.d[idx], point=self.point[idx],
                       com_m=self.com_m[idx], external_force_N=self.external_force_N[idx])

    def loads(self, forces: np.ndarray) -> np.ndarray:
        """Reactions (T, J, 6) of forces (T, k): force (N) then moment (N m), :data:`COMPONENTS` order."""
        forces = np.asarray(forces, dtype=float)
        if forces.shape != (self.t_s.size, len(self.actuators)):
            raise ValueError(f"forces of shape {forces.shape} for a map of {self.t_s.size} states and "
                             f"{len(self.actuators)} actuators")
        return np.einsum("tjck,tk->tjc", self.C, forces) + self.d
