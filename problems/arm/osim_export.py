"""Write the arm model as an OpenSim 4 model file (plain XML; no OpenSim needed to write it).

The thorax is OpenSim's ground.  Each of our rotations becomes one single-axis
``CustomJoint``; a body with several rotations (the Y-X-Y shoulder) is reached through
massless intermediate bodies (``<body>_r1``, ``<body>_r2``), as MoBL-ARMS does, because
one OpenSim ``SpatialTransform`` cannot repeat an axis.  Massless bodies add nothing to the
mass matrix, so the dynamics are ours exactly.  Muscles are ``Thelen2003Muscle`` with our
optimal fibre length, tendon slack length, pennation, F_max = 31.39 N/cm^2 * PCSA and the
same fixed path points, so lengths and moment arms are ours exactly.
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from problems.arm.model_data import ModelData


def _v(x) -> str:
    return " ".join(repr(float(a)) for a in np.ravel(x))


def _spare_axes(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``axis`` to an orthonormal basis."""
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    a = np.cross(axis, helper)
    a /= np.linalg.norm(a)
    return a, np.cross(axis, a)


def _offset(name: str, parent_path: str, translation, orientation) -> str:
    return (f'<PhysicalOffsetFrame name="{name}"><socket_parent>{parent_path}</socket_parent>'
            f"<translation>{_v(translation)}</translation>"
            f"<orientation>{_v(orientation)}</orientation></PhysicalOffsetFrame>")


def _axis(name: str, axis, coordinate: str | None) -> str:
    fn = ('<LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction>'
          if coordinate else '<Constant name="function"><value>0</value></Constant>')
    return (f'<TransformAxis name="{name}"><coordinates>{coordinate or ""}</coordinates>'
            f"<axis>{_v(axis)}</axis>{fn}</TransformAxis>")


def _joint(name, parent_path, child_path, translation, orientation, axis, coordinate, rng) -> str:
    s1, s2 = _spare_axes(axis)
    axes = [_axis("rotation1", axis, coordinate), _axis("rotation2", s1, None),
            _axis("rotation3", s2, None)]
    axes += [_axis(f"translation{k + 1}", np.eye(3)[k], None) for k in range(3)]
    return (f'<CustomJoint name="{name}"><socket_parent_frame>{name}_parent</socket_parent_frame>'
            f"<socket_child_frame>{name}_child</socket_child_frame>"
            f'<coordinates><Coordinate name="{coordinate}"><default_value>0</default_value>'
            f"<range>{_v(rng)}</range><clamped>false</clamped><locked>false</locked></Coordinate>"
            f"</coordinates><frames>{_offset(name + '_parent', parent_path, translation, orientation)}"
            f"{_offset(name + '_child', child_path, np.zeros(3), np.zeros(3))}</frames>"
            f"<SpatialTransform>{''.join(axes)}</SpatialTransform></CustomJoint>")


def _body(name: str, mass: float, com, inertia) -> str:
    i = np.asarray(inertia)
    six = [i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]
    return (f'<Body name="{name}"><mass>{float(mass)!r}</mass><mass_center>{_v(com)}</mass_center>'
            f"<inertia>{_v(six)}</inertia></Body>")


ACTUATORS = ("muscles", "path_actuators", "rigid_muscles")


def osim_xml(data: ModelData, actuators: str = "muscles", reserves_Nm: float = 0.0) -> str:
    """The model as an OpenSim 4 (``Version="40000"``) document.

    ``actuators``: ``"muscles"`` (Thelen2003Muscle, the default; Thelen's minimum activation is
    0.01) or ``"path_actuators"`` (PathActuator with optimal force F_max and controls in
    [0, 1]: what Static Optimization with muscle physiology off optimises, without Thelen's
    0.01 activation floor, which would put a 0.31 N/cm^2 floor under every stress), or
    ``"rigid_muscles"`` (DeGrooteFregly2016Muscle with rigid tendons and no passive fibre
    force: the closest OpenSim muscle to ours, for forward simulations such as CMC).
    ``reserves_Nm`` > 0 adds a CoordinateActuator of that optimal force on every coordinate
    (reserve actuators, as OpenSim's CMC usually needs).
    """
    if actuators not in ACTUATORS:
        raise ValueError(f"unknown actuators '{actuators}' (valid: {', '.join(ACTUATORS)})")
    ranges = dict(zip(data.coordinates, data.ranges_rad))
    path_of = {"thorax": "/ground"}
    bodies, joints = [], []
    for body in data.bodies:
        parent_path = path_of[body.parent]
        translation, orientation = body.location_in_parent_m, body.orientation_in_parent_xyz_rad
        for k, rot in enumerate(body.rotations):
            last = k == len(body.rotations) - 1
            child = body.name if last else f"{body.name}_r{k + 1}"
            if last:
                bodies.append(_body(child, body.mass_kg, body.com_m, body.inertia_kgm2))
            else:
                bodies.append(_body(child, 0.0, np.zeros(3), np.zeros((3, 3))))
            joints.append(_joint(f"{child}_joint", parent_path, f"/bodyset/{child}", translation,
                                 orientation, rot.axis, rot.coordinate, ranges[rot.coordinate]))
            parent_path = f"/bodyset/{child}"
            translation, orientation = np.zeros(3), np.zeros(3)
        path_of[body.name] = f"/bodyset/{body.name}"
    forces = []
    for mus in data.muscles:
        points = "".join(
            f'<PathPoint name="{mus.name}-P{k + 1}"><socket_parent_frame>{path_of[p.body]}'
            f"</socket_parent_frame><location>{_v(p.location_m)}</location></PathPoint>"
            for k, p in enumerate(mus.points))
        path = (f'<GeometryPath name="path"><PathPointSet><objects>{points}</objects></PathPointSet>'
                "</GeometryPath>")
        f_max = data.max_stress_Ncm2 * mus.pcsa_cm2
        if actuators == "path_actuators":
            forces.append(f'<PathActuator name="{mus.name}"><min_control>0</min_control>'
                          f"<max_control>1</max_control><optimal_force>{f_max!r}</optimal_force>"
                          f"{path}</PathActuator>")
            continue
        if actuators == "rigid_muscles":
            forces.append(
                f'<DeGrooteFregly2016Muscle name="{mus.name}">{path}'
                f"<max_isometric_force>{f_max!r}</max_isometric_force>"
                f"<optimal_fiber_length>{mus.optimal_fiber_length_m!r}</optimal_fiber_length>"
                f"<tendon_slack_length>{mus.tendon_slack_length_m!r}</tendon_slack_length>"
                f"<pennation_angle_at_optimal>{mus.pennation_rad!r}</pennation_angle_at_optimal>"
                "<ignore_tendon_compliance>true</ignore_tendon_compliance>"
                "<ignore_passive_fiber_force>true</ignore_passive_fiber_force>"
                "</DeGrooteFregly2016Muscle>")
            continue
        forces.append(
            f'<Thelen2003Muscle name="{mus.name}">{path}'
            f"<max_isometric_force>{f_max!r}</max_isometric_force>"
            f"<optimal_fiber_length>{mus.optimal_fiber_length_m!r}</optimal_fiber_length>"
            f"<tendon_slack_length>{mus.tendon_slack_length_m!r}</tendon_slack_length>"
            f"<pennation_angle_at_optimal>{mus.pennation_rad!r}</pennation_angle_at_optimal>"
            f"</Thelen2003Muscle>")
    if reserves_Nm > 0:
        for c in data.coordinates:
            forces.append(f'<CoordinateActuator name="reserve_{c}"><min_control>-inf</min_control>'
                          f"<max_control>inf</max_control><optimal_force>{float(reserves_Nm)!r}</optimal_force>"
                          f"<coordinate>{c}</coordinate></CoordinateActuator>")
    credits = escape(data.raw.get("citation", ""))
    return ('<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40000">'
            f'<Model name="{data.name}"><credits>{credits}</credits>'
            f"<gravity>{_v(data.gravity_m_s2)}</gravity><Ground name=\"ground\" />"
            f'<BodySet name="bodyset"><objects>{"".join(bodies)}</objects></BodySet>'
            f'<JointSet name="jointset"><objects>{"".join(joints)}</objects></JointSet>'
            f'<ForceSet name="forceset"><objects>{"".join(forces)}</objects></ForceSet>'
            "</Model></OpenSimDocument>\n")


def write_osim(data: ModelData, path: Path, actuators: str = "muscles", reserves_Nm: float = 0.0) -> None:
    """Write the model to ``path`` (.osim); see :func:`osim_xml` for the options."""
    Path(path).write_text(osim_xml(data, actuators, reserves_Nm))
