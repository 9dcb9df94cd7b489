"""OpenSim's CoordinateCouplerConstraints as its tools take them (child-process side): each dependent
coordinate from its constraint, q' = G q'_ind, q'' = G q''_ind + G' q'_ind, chains in order; the full state
from the independent coordinates."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from problems.opensim.io import InputError


@dataclass(frozen=True)
class Coupler:
    """A ``CoordinateCouplerConstraint``: ``dependent = scale * function(independent...)``."""

    name: str
    dependent: str
    independent: tuple[str, ...]
    function: object  # the constraint's OpenSim Function
    scale: float

    def terms(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Value, gradient (k,) and Hessian (k, k) of ``scale * function`` at ``x`` (k,)."""
        import opensim as osim

        k = x.size
        vec = osim.Vector(k, 0.0)
        for j, v in enumerate(x):
            vec.set(j, float(v))
        f = self.function
        grad = np.array([f.calcDerivative(osim.StdVectorInt([j]), vec) for j in range(k)])
        hess = np.array([[f.calcDerivative(osim.StdVectorInt([i, j]), vec) for j in range(k)] for i in range(k)])
        return self.scale * f.calcValue(vec), self.scale * grad, self.scale * hess


def couplers(model, state, model_path: Path) -> list[Coupler]:
    """The model's enforced coupler constraints, each after those that define its independent
    coordinates; any other enforced constraint is refused by name, with the reason."""
    import opensim as osim

    found = []
    constraints = model.getConstraintSet()
    for i in range(constraints.getSize()):
        c = constraints.get(i)
        if not c.isEnforced(state):
            continue
        cc = osim.CoordinateCouplerConstraint.safeDownCast(c)
        if cc is None:
            raise InputError(
                f"{model_path}: constraint '{c.getName()}' ({c.getConcreteClassName()}) is not handled by the frame "
                "builder: it takes CoordinateCouplerConstraints (a coordinate as a function of others) and locked "
                "coordinates; a constraint between bodies has no independent coordinates to pose the problem on")
        names = cc.getIndependentCoordinateNames()
        scale = osim.PropertyHelper.getValueDouble(cc.getPropertyByName("scale_factor"))
        found.append(Coupler(cc.getName(), cc.getDependentCoordinateName(),
                             tuple(names.get(j) for j in range(names.getSize())), cc.getFunction(), scale))
    by_dependent: dict[str, Coupler] = {}
    for c in found:
        if c.dependent in by_dependent:
            raise InputError(f"{model_path}: constraints '{by_dependent[c.dependent].name}' and '{c.name}' both "
                             f"define coordinate '{c.dependent}'")
        by_dependent[c.dependent] = c
    ordered: list[Coupler] = []

    def visit(c: Coupler, path: tuple[str, ...]) -> None:
        if any(o.name == c.name for o in ordered):
            return
        if c.dependent in path:
            raise InputError(f"{model_path}: coupler constraints form a cycle through {' -> '.join(path)}")
        for name in c.independent:
            if name in by_dependent:
                visit(by_dependent[name], path + (c.dependent,))
        ordered.append(c)

    for c in found:
        visit(c, ())
    return ordered


def couple(chain: list[Coupler], index: dict[str, int], free_idx: list[int], q: np.ndarray, qd: np.ndarray,
           qdds: tuple[np.ndarray, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """The dependent coordinates of one sample from their constraints, in place: q, qd and each
    acceleration vector of ``qdds`` (all over every coordinate).  Returns G = dq/dq_free (n, f) and
    h = G' q'_free (n,): a consistent q'' is G q''_free + h."""
    G = np.zeros((q.size, len(free_idx)))
    G[free_idx, np.arange(len(free_idx))] = 1.0
    h = np.zeros(q.size)
    for c in chain:
        ks = [index[n] for n in c.independent]
        d = index[c.dependent]
        value, grad, hess = c.terms(q[ks])
        q[d] = value
        qd[d] = grad @ qd[ks]
        G[d] = grad @ G[ks]
        quad = qd[ks] @ hess @ qd[ks]
        h[d] = grad @ h[ks] + quad
        for qdd in qdds:
            qdd[d] = grad @ qdd[ks] + quad
    return G, h


def full_state(coords, chain, pos, free_idx, q_free, qd_free) -> tuple[np.ndarray, np.ndarray]:
    """Every coordinate's value and speed from the free ones' (the others at their defaults, the dependent ones
    from their constraints)."""
    q_all = np.array([c.getDefaultValue() for c in coords])
    qd_all = np.zeros(len(coords))
    q_all[free_idx], qd_all[free_idx] = q_free, qd_free
    couple(chain, pos, free_idx, q_all, qd_all)
    return q_all, qd_all


def set_state(state, coords, chain, pos, free_idx, t, q_free, qd_free) -> None:
    """An OpenSim state at time t with the free coordinates' values and speeds (:func:`full_state`)."""
    q_all, qd_all = full_state(coords, chain, pos, free_idx, q_free, qd_free)
    state.setTime(float(t))
    for c, v, w in zip(coords, q_all, qd_all):
        c.setValue(state, float(v), False)
        c.setSpeedValue(state, float(w))
