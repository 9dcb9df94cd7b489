"""Joint loads of a problem on a model of our own format (the built-in arm, a ``.json`` model): the
reaction map of :attr:`problems.arm.equations.ArmModel.joint_reactions` at a row's states, in the
:class:`problems.joint_loads.ReactionMap` every source gives the harness."""

from __future__ import annotations

import numpy as np

from problems.arm.equations import ArmModel, evaluate_batched
from problems.errors import UsageError
from problems.joint_loads import ReactionMap


class ArmJointLoads:
    """What a problem on our model gives its rows' joint-loads metric: the map at a row's own states (its q,
    q' and hand force: the frames it faced), over the muscles and the problem's declared actuators.

    ``strength_scale`` is the problem's (:mod:`problems.arm.variants`): a muscle's force is its stress times
    its PCSA times that scale.  A model of ours is a limb, not a body: its loads are in N, with no body weight.
    The hand load is the problem's motion's at the row's times."""

    contact = None  # no measured contact force on these models
    note = ""
    #: a limb, not a body: BW only where the problem gives a body mass
    model_is_whole_body = False

    body_mass_kg = None  # a limb: no body weight to express its loads in
    joints = None  # every joint

    def __init__(self, model: ArmModel, motion, actuators=(), strength_scale: float = 1.0):
        self.model = model
        self.motion = motion  # the problem's (problems.arm.motions.Motion): its hand load, at any time
        self.actuators = tuple(actuators)  # problems.actuators.Actuator
        self.strength_scale = float(strength_scale)

    def hand_force_N(self, t_s) -> np.ndarray:
        """The problem's hand load (T, 3) N at the times ``t_s``: the motion's, linear between its samples (a row
        of another tool faces frames built without it)."""
        t = np.asarray(t_s, dtype=float).reshape(-1)
        mt, f = np.asarray(self.motion.t_s, dtype=float), np.asarray(self.motion.f_hand_N, dtype=float)
        return np.column_stack([np.interp(t, mt, f[:, k]) for k in range(3)])

    def at(self, frames, dofs) -> ReactionMap:
        """The map at the states of ``frames`` (:class:`problems.frames.Frames`: t, q, q', hand force)."""
        data = self.model.data
        if tuple(dofs) not in ((), tuple(data.coordinates)):
            raise UsageError(f"the row's coordinates ({', '.join(dofs)}) are not the model's")
        q = np.atleast_2d(np.asarray(frames.q_rad, dtype=float))
        qd = np.atleast_2d(np.asarray(frames.qd_rad_s, dtype=float))
        f_hand = self.hand_force_N(frames.t_s)
        c_f, c_tau, d = evaluate_batched(self.model.joint_reactions, q, qd, f_hand)
        n_joint = len(self.model.joints)
        index = {c: i for i, c in enumerate(data.coordinates)}
        columns = [c_f] + [c_tau[:, :, index[a.coordinate]][:, :, None] for a in self.actuators]
        C = np.concatenate(columns, axis=2).reshape(q.shape[0], n_joint, 6, -1)
        d = d.reshape(q.shape[0], n_joint, 6)
        keep = list(range(n_joint))
        bodies = tuple(b.name for b in data.bodies if b.rotations)
        f_max = np.asarray(data.pcsa_cm2, dtype=float) * self.strength_scale * data.max_stress_Ncm2
        com = self._com(q)
        return ReactionMap(
            t_s=np.asarray(frames.t_s, dtype=float), C=C[:, keep], d=d[:, keep],
            point=np.zeros((q.shape[0], len(keep), 3)), joints=tuple(self.model.joints[i] for i in keep),
            bodies=tuple(bodies[i] for i in keep),
            actuators=tuple(data.muscle_names) + tuple(a.name for a in self.actuators),
            force_per_unit_control=np.concatenate([f_max, [a.optimal_force_Nm for a in self.actuators]]),
            mass_kg=float(sum(b.mass_kg for b in data.bodies)),
            actuator_coordinate=("",) * data.n_muscles + tuple(a.coordinate for a in self.actuators),
            root_coordinates=(),  # the thorax is ground: no residual actuators
            com_m=com, up=_up(data.gravity_m_s2), external_force_N=f_hand, sigma_max_Ncm2=float(data.max_stress_Ncm2))

    def _com(self, q: np.ndarray) -> np.ndarray | None:
        """The moving bodies' centre of mass (T, 3) m, in the thorax frame (None for a massless model)."""
        if not sum(b.mass_kg for b in self.model.data.bodies) > 0:
            return None
        return np.asarray(evaluate_batched(self.model.center_of_mass, q)[0])

    def joint_moments(self, frames) -> tuple[list[str], np.ndarray]:
        """(the coordinates, the generalized forces the row's motion needs at its frames (F, n): M q'' - bias)."""
        q, qd, qdd = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (frames.q_rad, frames.qd_rad_s,
                                                                           frames.qdd_rad_s2))
        mass, bias = evaluate_batched(self.model.frame_terms, q, qd, self.hand_force_N(frames.t_s))[:2]
        return list(self.model.data.coordinates), np.einsum("fij,fj->fi", mass, qdd) - bias


def _up(gravity_m_s2) -> np.ndarray:
    """The unit vector against gravity (the thorax's +Y without gravity)."""
    g = np.asarray(gravity_m_s2, dtype=float)
    norm = float(np.linalg.norm(g))
    return -g / norm if norm > 0 else np.array([0.0, 1.0, 0.0])
