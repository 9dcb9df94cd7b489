"""The arm model's data: loading and validating the JSON model description.

The data file (``problems/data/arm30.json``) is the only place where the model's numbers
live; ``problems.arm.equations`` turns it into CasADi expressions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from problems.errors import UsageError

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
DEFAULT_MODEL_FILE = DATA_DIR / "arm30.json"


class ModelDataError(UsageError):
    """The model file is malformed; the message names the file and the entry."""


@dataclass(frozen=True)
class Rotation:
    coordinate: str
    axis: np.ndarray  # (3,) unit vector in the frame after the previous rotations


@dataclass(frozen=True)
class Body:
    name: str
    parent: str
    location_in_parent_m: np.ndarray  # (3,)
    orientation_in_parent: np.ndarray  # (3, 3) rotation matrix (parent <- joint frame)
    orientation_in_parent_xyz_rad: np.ndarray  # (3,) body-fixed X-Y-Z angles of the above
    rotations: tuple[Rotation, ...]
    mass_kg: float
    com_m: np.ndarray  # (3,) in the body frame
    inertia_kgm2: np.ndarray  # (3, 3) about the centre of mass, body frame


@dataclass(frozen=True)
class PathPoint:
    body: str
    location_m: np.ndarray  # (3,) in the body frame


@dataclass(frozen=True)
class Muscle:
    name: str
    pcsa_cm2: float
    optimal_fiber_length_m: float
    tendon_slack_length_m: float
    pennation_rad: float
    points: tuple[PathPoint, ...]


@dataclass(frozen=True)
class ModelData:
    name: str
    coordinates: tuple[str, ...]
    ranges_rad: np.ndarray  # (n, 2)
    bodies: tuple[Body, ...]
    muscles: tuple[Muscle, ...]
    gravity_m_s2: np.ndarray  # (3,)
    max_stress_Ncm2: float
    hand_point: PathPoint
    raw: dict  # the file's content, for provenance

    @property
    def n_dof(self) -> int:
        return len(self.coordinates)

    @property
    def n_muscles(self) -> int:
        return len(self.muscles)

    @property
    def muscle_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.muscles)

    @property
    def pcsa_cm2(self) -> np.ndarray:
        return np.array([m.pcsa_cm2 for m in self.muscles])


def rotation_xyz(angles_rad) -> np.ndarray:
    """Rotation matrix of body-fixed X-Y-Z angles (OpenSim's ``orientation`` convention)."""
    a, b, c = angles_rad
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rx @ ry @ rz


#: The largest magnitude any vector entry of a model may have (m, kg, kg m^2, rad, m/s^2): beyond it the
#: equations overflow (a location of 1e308 m gave frames of NaN) and no body is that large anyway.
MAGNITUDE = 1e6


def _vector(entry: dict, key: str, where: str, size: int = 3) -> np.ndarray:
    try:
        value = np.asarray(entry[key], dtype=float)
    except KeyError:
        raise ModelDataError(f"{where}: missing '{key}'") from None
    except (TypeError, ValueError):
        raise ModelDataError(f"{where}: '{key}' must be {size} finite numbers, got {entry[key]!r}") from None
    if value.shape != (size,) or not np.all(np.isfinite(value)):
        raise ModelDataError(f"{where}: '{key}' must be {size} finite numbers, got {entry[key]!r}")
    if np.abs(value).max() > MAGNITUDE:
        raise ModelDataError(f"{where}: '{key}' = {entry[key]!r} is beyond {MAGNITUDE:g} in magnitude "
                             "(SI units: no body, length, mass or inertia of a model is that large)")
    return value


def _number(entry: dict, key: str, where: str, lo: float = -np.inf, hi: float = np.inf,
            lo_open: bool = False, hi_open: bool = False, wanted: str = "a finite number") -> float:
    """``entry[key]`` as a finite float in [lo, hi] (``lo_open``/``hi_open``: that end
    excluded); else a ModelDataError naming ``where`` and the value."""
    if key not in entry:
        raise ModelDataError(f"{where}: missing '{key}'")
    raw = entry[key]
    try:
        if isinstance(raw, bool):
            raise TypeError
        value = float(raw)
    except (TypeError, ValueError):
        raise ModelDataError(f"{where}: '{key}' must be {wanted}, got {raw!r}") from None
    if (not np.isfinite(value) or value < lo or value > hi or (lo_open and value == lo)
            or (hi_open and value == hi)):
        raise ModelDataError(f"{where}: '{key}' must be {wanted}, got {raw!r}")
    return value


def _entries(raw: dict, key: str, where: str, at_least: int = 0) -> list:
    value = raw.get(key)
    if not isinstance(value, list) or not all(isinstance(e, dict) for e in value):
        raise ModelDataError(f"{where}: '{key}' must be a list of objects")
    if len(value) < at_least:
        raise ModelDataError(f"{where}: '{key}' needs at least {at_least} entr{'y' if at_least == 1 else 'ies'}, "
                             f"got {len(value)}")
    return value


def _unique_names(entries: list, what: str, where: str) -> tuple[str, ...]:
    names = []
    for i, e in enumerate(entries):
        name = e.get("name")
        if not isinstance(name, str) or not name:
            raise ModelDataError(f"{where}: {what} #{i + 1} has no name")
        if name in names:
            raise ModelDataError(f"{where}: two {what}s named '{name}' (#{names.index(name) + 1} and #{i + 1}); "
                                 "names must be unique")
        names.append(name)
    return tuple(names)


def _inertia(values: np.ndarray) -> np.ndarray:
    ixx, iyy, izz, ixy, ixz, iyz = values
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def load_model_data(path: Path | str = DEFAULT_MODEL_FILE) -> ModelData:
    """Read and check a model file; errors name the file and the offending entry (every
    number finite and in its physical range, names unique)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelDataError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise ModelDataError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    try:
        return _model_data(path, raw)
    except (KeyError, TypeError) as exc:  # a missing key or a wrong type deep inside an entry
        raise ModelDataError(f"{path.name}: malformed ({type(exc).__name__}: {exc})") from None


def _model_data(path: Path, raw: dict) -> ModelData:
    where = path.name
    coords = _unique_names(_entries(raw, "coordinates", where, 1), "coordinate", where)
    ranges = []
    for c in raw["coordinates"]:
        r = _vector(c, "range_rad", f"{where}: coordinate '{c['name']}'", 2)
        if r[0] > r[1]:
            raise ModelDataError(f"{where}: coordinate '{c['name']}': range_rad {list(r)} is reversed")
        ranges.append(r)
    ranges = np.array(ranges, dtype=float)
    bodies = []
    known_bodies = {"thorax"}
    _unique_names(_entries(raw, "bodies", where, 1), "body", where)
    for b in raw["bodies"]:
        at = f"{where}: body '{b.get('name')}'"
        if b.get("parent") not in known_bodies:
            raise ModelDataError(f"{at}: parent '{b.get('parent')}' is not defined before it")
        rots = []
        for r in b.get("rotations", []):
            if r.get("coordinate") not in coords:
                raise ModelDataError(f"{at}: unknown coordinate '{r.get('coordinate')}'")
            axis = _vector(r, "axis", at)
            if not np.linalg.norm(axis) > 0:
                raise ModelDataError(f"{at}: rotation axis of '{r['coordinate']}' is zero")
            rots.append(Rotation(r["coordinate"], axis / np.linalg.norm(axis)))
        angles = _vector(b, "orientation_in_parent_xyz_rad", at)
        inertia = _inertia(_vector(b, "inertia_kgm2", at, 6))
        mass = _number(b, "mass_kg", at, 0.0, MAGNITUDE, lo_open=True, wanted=f"a mass > 0 and <= {MAGNITUDE:g} kg")
        if np.any(np.linalg.eigvalsh(inertia) <= 0):
            raise ModelDataError(f"{at}: inertia must be positive definite")
        bodies.append(Body(b["name"], b["parent"], _vector(b, "location_in_parent_m", at),
                           rotation_xyz(angles), angles, tuple(rots), mass,
                           _vector(b, "com_m", at), inertia))
        known_bodies.add(b["name"])
    used = [r.coordinate for body in bodies for r in body.rotations]
    for c in coords:  # each coordinate turns exactly one joint (the equations take q_i from its rotation)
        if used.count(c) != 1:
            raise ModelDataError(f"{where}: coordinate '{c}' is the rotation of {used.count(c)} bodies' joints "
                                 "(each coordinate must turn exactly one)")
    muscles = []
    _unique_names(_entries(raw, "muscles", where, 1), "muscle", where)
    for m in raw["muscles"]:
        at = f"{where}: muscle '{m.get('name')}'"
        points = []
        for p in m.get("points", []):
            if p.get("body") not in known_bodies:
                raise ModelDataError(f"{at}: path point on unknown body '{p.get('body')}'")
            points.append(PathPoint(p["body"], _vector(p, "location_m", at)))
        if len(points) < 2:
            raise ModelDataError(f"{at}: needs >= 2 path points, got {len(points)}")
        muscles.append(Muscle(
            m["name"], _number(m, "pcsa_cm2", at, 0.0, 1e5, lo_open=True, wanted="a PCSA > 0 and <= 1e5 cm²"),
            _number(m, "optimal_fiber_length_m", at, 0.0, 100.0, lo_open=True, wanted="a length > 0 and <= 100 m"),
            _number(m, "tendon_slack_length_m", at, 0.0, 100.0, wanted="a length >= 0 and <= 100 m"),
            _number(m, "pennation_rad", at, 0.0, np.pi / 2, hi_open=True, wanted="an angle in [0, pi/2) rad"),
            tuple(points)))
    hp = raw["hand_point"]
    if not isinstance(hp, dict) or hp.get("body") not in known_bodies:
        raise ModelDataError(f"{where}: hand_point must name a body of the model")
    return ModelData(
        name=str(raw["name"]), coordinates=coords, ranges_rad=ranges, bodies=tuple(bodies),
        muscles=tuple(muscles), gravity_m_s2=_vector(raw, "gravity_m_s2", where),
        max_stress_Ncm2=_number(raw, "max_isometric_stress_Ncm2", where, 0.0, 1e4, lo_open=True,
                                wanted="a stress > 0 and <= 1e4 N/cm²"),
        hand_point=PathPoint(hp["body"], _vector(hp, "location_m", f"{where}: hand_point")),
        raw=raw,
    )
