"""Joint loads of a problem from OpenSim files, parent side: the reaction map of
:mod:`problems.opensim.reactions` (built by OpenSim in its child process) at a row's states, cached by content;
what the harness scores a row's joint loads with (:class:`JointLoads`, :func:`loads_of`)."""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from problems.joint_loads import ReactionMap
from problems.opensim.reactions import MAP_KEYS, REACTIONS_VERSION


def _files_digest(source) -> str:
    """The content of what the map depends on besides the states: the model, external loads (and their data)
    and actuator files (not the bounds' settings: physiology, min_control, window, filter)."""
    h = hashlib.sha256()
    for key in ("model", "external_loads", "external_loads_data", "actuators"):
        path = getattr(source, key, None)
        h.update(f"{key}:".encode() + (hashlib.sha256(Path(path).read_bytes()).digest() if path else b"-"))
    return h.hexdigest()


def _states_key(source_digest: str, t, q, qd, dofs, joints) -> str:
    h = hashlib.sha256()
    h.update(f"{source_digest}|{REACTIONS_VERSION}|{','.join(dofs)}|{','.join(joints or ())}".encode())
    for a in (t, q, qd):
        h.update(np.ascontiguousarray(np.asarray(a, dtype=float)).tobytes())
    return h.hexdigest()[:24]


def reaction_map(source, t, q, qd, dofs, joints: list[str] | None = None, use_cache: bool = True) -> ReactionMap:
    """The reaction map of a problem from OpenSim files (:class:`~problems.opensim.problem.OsimSource`)
    at given states (t (T,), q, qd (T, n) over ``dofs``), built by OpenSim in a child process, cached by the
    source's digest and the states' bytes (``cache_dir()/osim_reactions``)."""
    from problems.cache import cache_dir
    from problems.errors import UsageError
    from problems.opensim import tool as opensim_tool

    key = _states_key(_files_digest(source), t, q, qd, dofs, joints)
    cached = cache_dir() / "osim_reactions" / f"{key}.npz"
    if use_cache and cached.is_file():
        try:
            with np.load(cached) as d:
                terms = dict(d)
            missing = [k for k in MAP_KEYS if k not in terms]
            if missing:
                raise KeyError(f"missing {', '.join(missing)}")
            return ReactionMap.from_terms(terms)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            print(f"warning: {cached}: damaged reaction-map cache ({type(exc).__name__}); rebuilding it",
                  file=sys.stderr)
            cached.unlink(missing_ok=True)
    if not opensim_tool.available():
        raise UsageError(f"{source.model}: joint loads need OpenSim (pip install opensim)")
    cached.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=cached.parent)
    os.close(fd)
    states = Path(tmp).with_name(Path(tmp).stem + "_states.npz")
    try:
        np.savez(states, t=np.asarray(t, dtype=float), q=np.asarray(q, dtype=float), qd=np.asarray(qd, dtype=float),
                 dofs=np.array(list(dofs), dtype=str))
        args = ["reactions", "--model", source.model, "--states", str(states), "--out", tmp]
        if joints:
            args += ["--joints", ",".join(joints)]
        for flag, path in (("--external-loads", source.external_loads), ("--actuators", source.actuators)):
            if path is not None:
                args += [flag, path]
        opensim_tool.run(*args)
        os.replace(tmp, cached)
    finally:
        Path(tmp).unlink(missing_ok=True)
        states.unlink(missing_ok=True)
    with np.load(cached) as d:
        return ReactionMap.from_terms(dict(d))


class JointLoads:
    """The joint loads a problem from OpenSim files gives its rows: the reaction map at a row's own states
    (``at``), the problem's frames' map reused where the row's frames are the problem's (its times within
    :data:`SAME_TIME_S`, the same q and q'), and the body mass that BW is of."""

    @property
    def model_is_whole_body(self) -> bool:
        """Whether BW defaults to the model's total mass: where the body stands on ground reactions (the problem
        has external loads: a gait model, a whole body).  A limb model without them (arm26) reports N only
        (its few kilograms would make a joint load "11 BW"), unless the problem declares ``body_mass_kg``."""
        return getattr(self.source, "external_loads", None) is not None

    def __init__(self, source, joints: list[str] | None = None, body_mass_kg: float | None = None, contact=None,
                 note: str = ""):
        self.source = source
        self.joints = list(joints) if joints else None
        self.body_mass_kg = body_mass_kg
        self.contact = contact  # problems.opensim.contact.Contact, or None
        self.note = note  # why the problem's measured contact force cannot be read now ("": it can, or has none)

    def joint_moments(self, frames=None) -> tuple[list[str], np.ndarray]:
        """(the free coordinates, the generalized forces the problem's motion needs at its frames (F, f):
        M q'' - bias, what muscles and actuators together produce; for the reserve rule).  ``frames``, a
        row's, is not needed: the problem's own frames are the motion."""
        from problems.opensim.problem import build_terms

        terms = build_terms(self.source)
        tau = np.einsum("fij,fj->fi", terms["M"], terms["qdd"]) - terms["bias"]
        return [str(x) for x in terms["dofs"]], tau

    def _frames_states(self):
        from problems.opensim.problem import build_terms

        terms = build_terms(self.source)
        return terms["t"], terms["q"], terms["qd"], [str(x) for x in terms["dofs"]]

    def at(self, frames, dofs) -> ReactionMap:
        """The map at a row's states (``frames``: :class:`problems.frames.Frames`, its t, q and q'; ``dofs``
        their coordinates); the external loads are the problem's files'."""
        t_s, q, qd = np.asarray(frames.t_s, dtype=float), frames.q_rad, frames.qd_rad_s
        ft, fq, fqd, fdofs = self._frames_states()
        if list(dofs) == fdofs and t_s.size:
            idx = np.clip(np.searchsorted(ft, t_s - SAME_TIME_S), 0, ft.size - 1)
            if (np.abs(ft[idx] - t_s).max() <= SAME_TIME_S and np.array_equal(fq[idx], q)
                    and np.array_equal(fqd[idx], qd)):
                return reaction_map(self.source, ft, fq, fqd, fdofs, self.joints).take(idx)
        return reaction_map(self.source, t_s, q, qd, list(dofs), self.joints)


#: A row's frame at most this far (s) from a problem frame, with its q and q', is that frame (a tool's file
#: prints times to 1e-8 s or so).
SAME_TIME_S = 1e-7


def loads_of(files: dict | None, problem: str) -> JointLoads | None:
    """The joint loads of a problem from OpenSim files (``Settings.problem_files``' entry), or None (the
    built-in problems, a native problem file)."""
    entry = (files or {}).get(problem)
    if entry is None or (entry.get("kind") or "osim") != "osim":
        return None
    from problems.errors import UsageError
    from problems.opensim.contact import DATA_KEYS, contact_of
    from problems.opensim.problem import OsimSource

    fields = {k: v for k, v in entry.items() if k not in (*DATA_KEYS, "kind")}
    try:
        contact, note = contact_of(entry), ""
    except UsageError as exc:  # e.g. a stored run's contact file moved since: the row keeps its other scores
        contact, note = None, str(exc)
    return JointLoads(OsimSource.from_dict(fields), entry.get("joints"), entry.get("body_mass_kg"), contact, note)
