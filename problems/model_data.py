"""The arm model's data: loading and validating the JSON model description.

The data file (``problems/data/arm30.json``) is the only place where the model's numbers
live; ``problems.equations`` turns it into CasADi expressions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from problems.errors import UsageError

DATA_DIR = Path(__file__).parent / "data"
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


def _vector(entry: dict, key: str, where: str, size: int = 3) -> np.ndarray:
    try:
        value = np.asarray(entry[key], dtype=float)
    except KeyError:
        raise ModelDataError(f"{where}: missing '{key}'") from None
    if value.shape != (size,) or not np.all(np.isfinite(value)):
        raise ModelDataError(f"{where}: '{key}' must be {size} finite numbers, got {entry[key]!r}")
    return value


def _inertia(values: np.ndarray) -> np.ndarray:
    ixx, iyy, izz, ixy, ixz, iyz = values
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def load_model_data(path: Path | str = DEFAULT_MODEL_FILE) -> ModelData:
    """Read and check a model file; errors name the file and the offending entry."""
    path = Path(path)
    raw = json.loads(path.read_text())
    coords = tuple(c["name"] for c in raw["coordinates"])
    ranges = np.array([c["range_rad"] for c in raw["coordinates"]], dtype=float)
    bodies = []
    known_bodies = {"thorax"}
    for b in raw["bodies"]:
        where = f"{path.name}: body '{b.get('name')}'"
        if b["parent"] not in known_bodies:
            raise ModelDataError(f"{where}: parent '{b['parent']}' is not defined before it")
        rots = []
        for r in b["rotations"]:
            if r["coordinate"] not in coords:
                raise ModelDataError(f"{where}: unknown coordinate '{r['coordinate']}'")
            axis = _vector(r, "axis", where)
            rots.append(Rotation(r["coordinate"], axis / np.linalg.norm(axis)))
        angles = _vector(b, "orientation_in_parent_xyz_rad", where)
        inertia = _inertia(_vector(b, "inertia_kgm2", where, 6))
        if b["mass_kg"] <= 0 or np.any(np.linalg.eigvalsh(inertia) <= 0):
            raise ModelDataError(f"{where}: mass and inertia must be positive definite")
        bodies.append(Body(b["name"], b["parent"], _vector(b, "location_in_parent_m", where),
                           rotation_xyz(angles), angles, tuple(rots), float(b["mass_kg"]),
                           _vector(b, "com_m", where), inertia))
        known_bodies.add(b["name"])
    muscles = []
    for m in raw["muscles"]:
        where = f"{path.name}: muscle '{m.get('name')}'"
        points = []
        for p in m["points"]:
            if p["body"] not in known_bodies:
                raise ModelDataError(f"{where}: path point on unknown body '{p['body']}'")
            points.append(PathPoint(p["body"], _vector(p, "location_m", where)))
        if len(points) < 2 or m["pcsa_cm2"] <= 0:
            raise ModelDataError(f"{where}: needs >= 2 path points and a positive PCSA")
        muscles.append(Muscle(m["name"], float(m["pcsa_cm2"]), float(m["optimal_fiber_length_m"]),
                              float(m["tendon_slack_length_m"]), float(m["pennation_rad"]),
                              tuple(points)))
    hp = raw["hand_point"]
    return ModelData(
        name=raw["name"], coordinates=coords, ranges_rad=ranges, bodies=tuple(bodies),
        muscles=tuple(muscles), gravity_m_s2=np.asarray(raw["gravity_m_s2"], dtype=float),
        max_stress_Ncm2=float(raw["max_isometric_stress_Ncm2"]),
        hand_point=PathPoint(hp["body"], _vector(hp, "location_m", f"{path.name}: hand_point")),
        raw=raw,
    )
