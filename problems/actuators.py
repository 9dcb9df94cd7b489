"""Actuators a problem declares beside its muscles (reserve actuators, as OpenSim's pipelines use).

An actuator is OpenSim's ``CoordinateActuator``: a torque ``tau = control * optimal_force_Nm``
about one coordinate, ``min_control <= control <= max_control``.  Static Optimization costs
it like a muscle at that activation (``control^p`` beside ``activation^p``).  In our frame
problems the variable of every column is a stress in N/cm^2 and a muscle's activation is
``sigma / sigma_max``; so an actuator's variable is ``x = control * sigma_max`` (N/cm^2
equivalent), its column of ``A`` is ``M^-1 e_j * optimal_force_Nm / sigma_max`` (rad/s^2 per
N/cm^2) and its bounds are ``[min_control, max_control] * sigma_max``.  Every solver then
sees one ordinary problem (the actuator columns after the muscle columns) and the certificate
covers them; the harness reports them in their own columns, in N m.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from problems.errors import UsageError


class ActuatorError(UsageError):
    """A malformed actuator declaration; the message names the actuator."""


@dataclass(frozen=True)
class Actuator:
    name: str
    coordinate: str
    optimal_force_Nm: float = 1.0
    min_control: float = -100.0
    max_control: float = 100.0

    def check(self, coordinates: tuple[str, ...]) -> None:
        if self.coordinate not in coordinates:
            raise ActuatorError(f"actuator '{self.name}': no coordinate '{self.coordinate}' "
                                f"(the model has {', '.join(coordinates)})")
        if not (np.isfinite(self.optimal_force_Nm) and self.optimal_force_Nm > 0):
            raise ActuatorError(f"actuator '{self.name}': optimal_force_Nm must be > 0, "
                                f"got {self.optimal_force_Nm}")
        if not (np.isfinite(self.min_control) and np.isfinite(self.max_control)
                and self.min_control <= self.max_control):
            raise ActuatorError(f"actuator '{self.name}': needs finite min_control <= max_control, "
                                f"got [{self.min_control}, {self.max_control}]")


def reserves(coordinates: tuple[str, ...], optimal_force_Nm: float = 1.0,
             max_control: float = 100.0) -> tuple[Actuator, ...]:
    """One reserve actuator per coordinate (``reserve_<coordinate>``), controls in ±max_control."""
    return tuple(Actuator(f"reserve_{c}", c, optimal_force_Nm, -max_control, max_control)
                 for c in coordinates)


def with_actuators(frames, actuators: tuple[Actuator, ...], max_stress_Ncm2: float):
    """The frame set with the actuators' columns appended to ``A``, ``lb`` and ``ub``."""
    if not actuators:
        return frames
    names = [a.name for a in actuators]
    if len(set(names)) != len(names):
        raise ActuatorError(f"actuator names repeat: {', '.join(names)}")
    for a in actuators:
        a.check(frames.dofs)
    n, k = len(frames.dofs), len(actuators)
    select = np.zeros((n, k))
    for j, a in enumerate(actuators):
        select[frames.dofs.index(a.coordinate), j] = a.optimal_force_Nm
    return append_actuator_columns(
        frames, names, np.broadcast_to(select, (frames.n_frames, n, k)),
        np.array([a.min_control for a in actuators]), np.array([a.max_control for a in actuators]),
        np.array([a.optimal_force_Nm for a in actuators]), ("Nm",) * k, max_stress_Ncm2)


def append_actuator_columns(frames, names, per_control, min_control, max_control, optimal_force, units,
                            max_stress_Ncm2: float):
    """The frame set with actuator columns appended, for any actuator whose generalized force
    at control 1 is known per frame: ``per_control`` (F, n, k) (e.g. OpenSim's PointActuators,
    whose generalized force depends on the posture).  The variable is ``x = control * sigma_max``;
    the column is ``M^-1 per_control / sigma_max``; bounds ``[min, max]_control * sigma_max``
    (infinite where the control is unbounded, as in OpenSim's reserve files)."""
    k = len(names)
    if k == 0:
        return frames
    cols = np.linalg.solve(frames.M_kgm2, np.asarray(per_control, dtype=float) / max_stress_Ncm2)
    lo = np.asarray(min_control, dtype=float) * max_stress_Ncm2
    hi = np.asarray(max_control, dtype=float) * max_stress_Ncm2
    f = frames.n_frames
    return replace(frames, A=np.concatenate([frames.A, cols], axis=2),
                   lb=np.concatenate([frames.lb, np.broadcast_to(lo, (f, k))], axis=1),
                   ub=np.concatenate([frames.ub, np.broadcast_to(hi, (f, k))], axis=1),
                   actuators=tuple(names), actuator_force_per_unit=np.asarray(optimal_force, float) / max_stress_Ncm2,
                   actuator_units=tuple(units))
