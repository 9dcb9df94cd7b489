"""The arm model's equations, written once as CasADi expressions.

Everything numeric in the suite (frame problems, forward simulation, collocation) calls the
CasADi ``Function`` objects built here; numpy evaluation is the same functions mapped over
frames (:func:`evaluate_batched`), never a second hand-written copy.

Conventions (eq. 2 of the note): ``M(q) qdd = T + V + G + E`` with ``T = R F``,
``F = diag(pcsa) sigma`` (sigma in N/cm^2, pcsa in cm^2, F in N), ``R = -dL/dq`` (m), and
``E = J_hand(q)^T f_hand`` for a force ``f_hand`` (N, thorax frame) applied at the hand point.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from problems.arm.model_data import ModelData, PathPoint, load_model_data


def _axis_rotation(axis: np.ndarray, angle) -> ca.SX:
    """Rodrigues rotation matrix about a unit ``axis`` by a symbolic ``angle``."""
    k = ca.DM(axis)
    kx = ca.skew(k)
    return ca.DM.eye(3) + ca.sin(angle) * kx + (1 - ca.cos(angle)) * (kx @ kx)


@dataclass(frozen=True)
class BodyPose:
    rotation: ca.SX  # (3, 3) body -> thorax
    origin_m: ca.SX  # (3,)
    omega_rad_s: ca.SX  # (3,) angular velocity in the thorax frame (linear in qd)


class ArmModel:
    """CasADi functions of one arm model.  Build with :func:`load_model`.

    Shapes: ``q``, ``qd`` (n,) rad and rad/s; ``f_hand`` (3,) N; ``sigma`` (m,) N/cm^2.
    """

    def __init__(self, data: ModelData):
        self.data = data
        n = data.n_dof
        self._q = ca.SX.sym("q_rad", n)
        self._qd = ca.SX.sym("qd_rad_s", n)
        self._f_hand = ca.SX.sym("f_hand_N", 3)
        self._poses = self._kinematics()

    # ---- symbolic building blocks -------------------------------------------------
    def _kinematics(self) -> dict[str, BodyPose]:
        index = {c: i for i, c in enumerate(self.data.coordinates)}
        poses = {"thorax": BodyPose(ca.SX.eye(3), ca.SX.zeros(3), ca.SX.zeros(3))}
        for body in self.data.bodies:
            parent = poses[body.parent]
            rot = parent.rotation @ ca.DM(body.orientation_in_parent)
            omega = parent.omega_rad_s
            for r in body.rotations:
                i = index[r.coordinate]
                omega = omega + rot @ ca.DM(r.axis) * self._qd[i]
                rot = rot @ _axis_rotation(r.axis, self._q[i])
            origin = parent.origin_m + parent.rotation @ ca.DM(body.location_in_parent_m)
            poses[body.name] = BodyPose(rot, origin, omega)
        return poses

    def _inverse_dynamics_expr(self, q, qd, qdd) -> ca.SX:
        """Recursive Newton-Euler: ``M(q) qdd - V(q, qd) - G(q)`` (n,), in O(n) operations."""
        return self._newton_euler(q, qd, qdd)[0]

    def _newton_euler(self, q, qd, qdd, wrenches: dict | None = None) -> tuple[ca.SX, dict]:
        """Recursive Newton-Euler with external wrenches: ``(tau (n,), {body: (force, moment)})``.

        ``wrenches`` maps a body to the external force (3,) N and its moment (3,) N m about the body's
        origin, both in the body's frame.  ``tau`` is the generalized force each joint must supply for
        the motion ``qdd`` (``M qdd - V - G`` less the wrenches' generalized force); per body, the force and
        moment its joint exerts on it (in the body's frame, at its origin): what the parent transmits,
        applied mobility forces included, as Simbody reports a mobilizer's reaction.

        Every rotation is a joint of its own (a body with several rotations is reached through
        massless intermediate links, which transmit their child's wrench unchanged); quantities are in
        each link's frame.  Gravity enters as an upward acceleration of the thorax.  Same bodies and
        axes as :meth:`_kinematics`; tests check it against the Lagrangian M, V and G, and the
        reactions against a Newton-Euler sum over each body's subtree.
        """
        wrenches = wrenches or {}
        index = {c: i for i, c in enumerate(self.data.coordinates)}
        links = []  # (parent link index or -1, R_parent_link, p_in_parent, axis, coord, mass, com, inertia)
        last_link = {"thorax": -1}
        for body in self.data.bodies:
            parent = last_link[body.parent]
            for k, rot in enumerate(body.rotations):
                first, last = k == 0, k == len(body.rotations) - 1
                links.append((parent, body.orientation_in_parent if first else np.eye(3),
                              body.location_in_parent_m if first else np.zeros(3), rot.axis,
                              index[rot.coordinate], body.mass_kg if last else 0.0,
                              body.com_m if last else np.zeros(3),
                              body.inertia_kgm2 if last else np.zeros((3, 3))))
                parent = len(links) - 1
            last_link[body.name] = parent
        omega, alpha, acc, rots = [], [], [], []
        base_acc = -ca.DM(self.data.gravity_m_s2)
        for parent, r_off, p_loc, axis, j, _, _, _ in links:
            r = ca.DM(r_off) @ _axis_rotation(axis, q[j])  # child -> parent
            a = ca.DM(axis)
            w_p = omega[parent] if parent >= 0 else ca.SX.zeros(3)
            al_p = alpha[parent] if parent >= 0 else ca.SX.zeros(3)
            ac_p = acc[parent] if parent >= 0 else base_acc
            p = ca.DM(p_loc)
            w_in = r.T @ w_p
            omega.append(w_in + a * qd[j])
            alpha.append(r.T @ al_p + a * qdd[j] + ca.cross(w_in, a * qd[j]))
            acc.append(r.T @ (ac_p + ca.cross(al_p, p) + ca.cross(w_p, ca.cross(w_p, p))))
            rots.append(r)
        force = [ca.SX.zeros(3) for _ in links]
        moment = [ca.SX.zeros(3) for _ in links]
        for name, (f_ext, m_ext) in wrenches.items():
            force[last_link[name]] -= f_ext
            moment[last_link[name]] -= m_ext
        tau = [None] * len(links)
        for i in reversed(range(len(links))):
            parent, _, p_loc, axis, j, mass, com, inertia = links[i]
            if mass > 0:
                c, inert = ca.DM(com), ca.DM(inertia)
                a_com = acc[i] + ca.cross(alpha[i], c) + ca.cross(omega[i], ca.cross(omega[i], c))
                f_com = mass * a_com
                force[i] += f_com
                moment[i] += inert @ alpha[i] + ca.cross(omega[i], inert @ omega[i]) + ca.cross(c, f_com)
            tau[i] = (ca.dot(ca.DM(axis), moment[i]), j)
            if parent >= 0:
                f_up = rots[i] @ force[i]
                force[parent] += f_up
                moment[parent] += rots[i] @ moment[i] + ca.cross(ca.DM(p_loc), f_up)
        out = [None] * self.data.n_dof
        for value, j in tau:
            out[j] = value
        reactions = {b.name: (force[last_link[b.name]], moment[last_link[b.name]])
                     for b in self.data.bodies if b.rotations}
        return ca.vertcat(*out), reactions

    def _point(self, point: PathPoint) -> ca.SX:
        pose = self._poses[point.body]
        return pose.origin_m + pose.rotation @ ca.DM(point.location_m)

    def _mass_matrix_expr(self) -> ca.SX:
        n = self.data.n_dof
        mass_matrix = ca.SX.zeros(n, n)
        for body in self.data.bodies:
            pose = self._poses[body.name]
            com = pose.origin_m + pose.rotation @ ca.DM(body.com_m)
            jv = ca.jacobian(com, self._q)
            jw = ca.jacobian(pose.omega_rad_s, self._qd)
            inertia = pose.rotation @ ca.DM(body.inertia_kgm2) @ pose.rotation.T
            mass_matrix += body.mass_kg * (jv.T @ jv) + jw.T @ inertia @ jw
        return ca.simplify(mass_matrix) if n < 3 else mass_matrix

    def _potential_expr(self) -> ca.SX:
        g = ca.DM(self.data.gravity_m_s2)
        potential = ca.SX(0)
        for body in self.data.bodies:
            pose = self._poses[body.name]
            com = pose.origin_m + pose.rotation @ ca.DM(body.com_m)
            potential -= body.mass_kg * ca.dot(g, com)
        return potential

    def _muscle_lengths_expr(self) -> ca.SX:
        lengths = []
        for muscle in self.data.muscles:
            pts = [self._point(p) for p in muscle.points]
            lengths.append(sum(ca.norm_2(b - a) for a, b in zip(pts[:-1], pts[1:])))
        return ca.vertcat(*lengths)

    # ---- public CasADi functions ---------------------------------------------------
    @cached_property
    def mass_matrix(self) -> ca.Function:
        """``M(q)`` (n, n) kg m^2."""
        return ca.Function("mass_matrix", [self._q], [self._mass_matrix_expr()],
                           ["q_rad"], ["M_kgm2"])

    @cached_property
    def generalized_forces(self) -> ca.Function:
        """``V(q, qd)``, ``G(q)``, ``E(q, f_hand)`` of eq. (2), each (n,) N m."""
        q, qd = self._q, self._qd
        mass_matrix = self.mass_matrix(q)
        kinetic = 0.5 * ca.dot(qd, mass_matrix @ qd)
        v = ca.gradient(kinetic, q) - ca.jtimes(mass_matrix @ qd, q, qd)
        g = -ca.gradient(self._potential_expr(), q)
        j_hand = ca.jacobian(self._point(self.data.hand_point), q)
        e = j_hand.T @ self._f_hand
        return ca.Function("generalized_forces", [q, qd, self._f_hand], [v, g, e],
                           ["q_rad", "qd_rad_s", "f_hand_N"], ["V_Nm", "G_Nm", "E_Nm"])

    @cached_property
    def energy(self) -> ca.Function:
        """Kinetic and potential energy (J) at ``(q, qd)``."""
        kinetic = 0.5 * ca.dot(self._qd, self.mass_matrix(self._q) @ self._qd)
        return ca.Function("energy", [self._q, self._qd], [kinetic, self._potential_expr()],
                           ["q_rad", "qd_rad_s"], ["kinetic_J", "potential_J"])

    @cached_property
    def muscle_geometry(self) -> ca.Function:
        """Lengths ``L`` (m,) m, lengthening velocities (m,) m/s, moment arms ``R`` (n, m) m."""
        lengths = self._muscle_lengths_expr()
        dl_dq = ca.jacobian(lengths, self._q)
        return ca.Function("muscle_geometry", [self._q, self._qd],
                           [lengths, dl_dq @ self._qd, -dl_dq.T],
                           ["q_rad", "qd_rad_s"], ["L_m", "Ldot_m_s", "R_m"])

    @cached_property
    def center_of_mass(self) -> ca.Function:
        """Centre of mass (3,) m of the moving bodies, in the thorax frame."""
        total = sum(b.mass_kg for b in self.data.bodies)
        com = sum(b.mass_kg * (self._poses[b.name].origin_m + self._poses[b.name].rotation @ ca.DM(b.com_m))
                  for b in self.data.bodies)
        return ca.Function("center_of_mass", [self._q], [com / total], ["q_rad"], ["com_m"])

    @cached_property
    def hand_position(self) -> ca.Function:
        """Hand point (3,) m in the thorax frame."""
        return ca.Function("hand_position", [self._q], [self._point(self.data.hand_point)])

    @cached_property
    def frame_terms(self) -> ca.Function:
        """Everything a frame problem needs: ``M``, ``V+G+E``, ``R``, ``L``, ``Ldot``."""
        q, qd, f = self._q, self._qd, self._f_hand
        bias = -self._inverse_dynamics_expr(q, qd, ca.SX.zeros(self.data.n_dof)) + self._external_expr()
        lengths, ldot, moment_arms = self.muscle_geometry(q, qd)
        return ca.Function("frame_terms", [q, qd, f],
                           [self.mass_matrix(q), bias, moment_arms, lengths, ldot],
                           ["q_rad", "qd_rad_s", "f_hand_N"],
                           ["M_kgm2", "bias_Nm", "R_m", "L_m", "Ldot_m_s"])

    @cached_property
    def capacity(self) -> ca.Function:
        """Muscle curves: ``(L, Ldot) -> (ub_Ncm2, f_L, f_V, cos_alpha)`` (see problems.arm.muscles)."""
        from problems.arm.muscles import capacity_function

        return capacity_function(self.data)

    @cached_property
    def forward_dynamics(self) -> ca.Function:
        """``qdd`` (n,) rad/s^2 from ``(q, qd, sigma, f_hand)``: eq. (2) solved for qdd."""
        q, qd, f = self._q, self._qd, self._f_hand
        sigma = ca.SX.sym("sigma_Ncm2", self.data.n_muscles)
        # T = R F = -(dL/dq)^T F: one reverse sweep instead of the full moment-arm matrix;
        # V + G = -ID(q, qd, 0) by recursive Newton-Euler.
        force = ca.DM(self.data.pcsa_cm2) * sigma
        torque = -ca.jtimes(self._muscle_lengths_expr(), q, force, True)
        bias = -self._inverse_dynamics_expr(q, qd, ca.SX.zeros(self.data.n_dof)) + self._external_expr()
        qdd = ca.solve(self.mass_matrix(q), torque + bias)
        return ca.Function("forward_dynamics", [q, qd, sigma, f], [qdd],
                           ["q_rad", "qd_rad_s", "sigma_Ncm2", "f_hand_N"], ["qdd_rad_s2"])

    def _external_expr(self) -> ca.SX:
        """``E = J_hand(q)^T f_hand`` (n,)."""
        return ca.jtimes(self._point(self.data.hand_point), self._q, self._f_hand, True)

    @cached_property
    def dynamics_residual(self) -> ca.Function:
        """Implicit eq. (2): ``M(q) qdd - R diag(pcsa) sigma - (V + G + E)`` (n,) N m."""
        q, qd, f = self._q, self._qd, self._f_hand
        qdd = ca.SX.sym("qdd_rad_s2", self.data.n_dof)
        sigma = ca.SX.sym("sigma_Ncm2", self.data.n_muscles)
        force = ca.DM(self.data.pcsa_cm2) * sigma
        torque = -ca.jtimes(self._muscle_lengths_expr(), q, force, True)
        residual = self._inverse_dynamics_expr(q, qd, qdd) - torque - self._external_expr()
        return ca.Function("dynamics_residual", [q, qd, qdd, sigma, f], [residual],
                           ["q_rad", "qd_rad_s", "qdd_rad_s2", "sigma_Ncm2", "f_hand_N"], ["residual_Nm"])

    @property
    def joints(self) -> tuple[str, ...]:
        """The joints whose reactions :attr:`joint_reactions` gives: ``<child body>_joint`` for every body
        that has a joint (the names the OpenSim export gives the joint into that body)."""
        return tuple(f"{b.name}_joint" for b in self.data.bodies if b.rotations)

    @cached_property
    def joint_reactions(self) -> ca.Function:
        """Joint reactions, affine in the forces: ``(q, qd, f_hand) -> (C_F, C_tau, d)``.

        For muscle forces ``F`` (m,) N along their paths and generalized forces ``tau`` (n,) N m of
        actuators on the coordinates, the reactions are ``C_F F + C_tau tau + d`` (6 J,): per joint of
        :attr:`joints`, the force (N) then the moment (N m) the joint exerts on its child, in the child's
        frame, at the child's origin (OpenSim JointReaction's "on child, in child"), with ``qdd`` from
        forward dynamics under those forces (for forces that satisfy eq. (2), the prescribed motion).
        The muscles act as their path's straight segments pull on the bodies; the hand force at the
        hand point; the actuators' torques pass through their joints, so they are in the reaction.
        """
        bad = [b.name for b in self.data.bodies if not b.rotations]
        if bad:
            raise ValueError(f"joint reactions need every body to have a joint (welded: {', '.join(bad)})")
        q, qd, f_hand = self._q, self._qd, self._f_hand
        n, m = self.data.n_dof, self.data.n_muscles
        force = ca.SX.sym("F_N", m)
        tau = ca.SX.sym("tau_Nm", n)
        torque = -ca.jtimes(self._muscle_lengths_expr(), q, force, True)
        bias = -self._inverse_dynamics_expr(q, qd, ca.SX.zeros(n)) + self._external_expr()
        qdd = ca.solve(self.mass_matrix(q), torque + tau + bias)
        wrenches: dict[str, list] = {b.name: [ca.SX.zeros(3), ca.SX.zeros(3)] for b in self.data.bodies}

        def push(point: PathPoint, f_thorax):
            if point.body not in wrenches:  # the thorax (ground) takes its pull itself
                return
            rot = self._poses[point.body].rotation
            f_body = rot.T @ f_thorax
            wrenches[point.body][0] += f_body
            wrenches[point.body][1] += ca.cross(ca.DM(point.location_m), f_body)

        for k, muscle in enumerate(self.data.muscles):
            for a, b in zip(muscle.points[:-1], muscle.points[1:]):
                if a.body == b.body:  # a segment within one body pulls it both ways: nothing
                    continue
                pa, pb = self._point(a), self._point(b)
                pull = force[k] * (pb - pa) / ca.norm_2(pb - pa)
                push(a, pull)
                push(b, -pull)
        push(self.data.hand_point, f_hand)
        _, reactions = self._newton_euler(q, qd, qdd, {k: tuple(v) for k, v in wrenches.items()})
        out = ca.vertcat(*[ca.vertcat(f, mo) for f, mo in reactions.values()])
        c_f, c_tau = ca.jacobian(out, force), ca.jacobian(out, tau)
        d = ca.substitute(out, ca.vertcat(force, tau), ca.SX.zeros(m + n))
        return ca.Function("joint_reactions", [q, qd, f_hand], [c_f, c_tau, d],
                           ["q_rad", "qd_rad_s", "f_hand_N"], ["C_F", "C_tau", "d"])

    @cached_property
    def deliverable_stress(self) -> ca.Function:
        """``ub`` (m,) N/cm^2 as a function of the state (q, qd): geometry then muscle curves."""
        # Lengthening velocity as one forward directional derivative (not the full moment arms):
        # this function sits inside every collocation node's constraints and their derivatives.
        lengths = self._muscle_lengths_expr()
        ldot = ca.jtimes(lengths, self._q, self._qd)
        ub = self.capacity(lengths, ldot)[0]
        return ca.Function("deliverable_stress", [self._q, self._qd], [ub], ["q_rad", "qd_rad_s"], ["ub_Ncm2"])

    @cached_property
    def state_derivative(self) -> ca.Function:
        """``d/dt [q; qd]`` (2n,) for state ``x = [q; qd]`` (2n,)."""
        n = self.data.n_dof
        x = ca.SX.sym("x", 2 * n)
        sigma = ca.SX.sym("sigma_Ncm2", self.data.n_muscles)
        f = ca.SX.sym("f_hand_N", 3)
        qdd = self.forward_dynamics(x[:n], x[n:], sigma, f)
        return ca.Function("state_derivative", [x, sigma, f], [ca.vertcat(x[n:], qdd)])


_MAP_CACHE: dict[tuple[int, int], ca.Function] = {}


def evaluate_batched(fn: ca.Function, *args: np.ndarray) -> list[np.ndarray]:
    """Evaluate ``fn`` on stacked frames.

    Each argument is (F, k) (one row per frame); each output comes back as (F, rows) for a
    column output or (F, rows, cols) for a matrix output.
    """
    frames = args[0].shape[0]
    key = (id(fn), frames)
    mapped = _MAP_CACHE.get(key)
    if mapped is None:
        # Two threads for wider batches (this machine class has 2 cores); serial otherwise.
        mapped = fn.map(frames, "thread", 2) if frames >= 16 else fn.map(frames, "serial")
        _MAP_CACHE[key] = mapped
    outs = mapped(*[np.ascontiguousarray(a, dtype=float).T for a in args])
    outs = outs if isinstance(outs, tuple) else (outs,)
    result = []
    for k, out in enumerate(outs):
        rows, cols = fn.size1_out(k), fn.size2_out(k)
        arr = np.asarray(out)
        if cols == 1:
            result.append(arr.reshape(rows, frames).T.copy())
        else:
            result.append(arr.reshape(rows, frames, cols).transpose(1, 0, 2).copy())
    return result


_MODEL_CACHE: dict[str, ArmModel] = {}


def load_model(path=None) -> ArmModel:
    """The project's arm model (cached per file)."""
    import hashlib
    from pathlib import Path

    from problems.arm.model_data import DEFAULT_MODEL_FILE

    file = Path(path or DEFAULT_MODEL_FILE)
    key = hashlib.sha256(file.read_bytes()).hexdigest()  # by content: an edited file is another model
    if key not in _MODEL_CACHE:
        _MODEL_CACHE[key] = ArmModel(load_model_data(file))
    return _MODEL_CACHE[key]
