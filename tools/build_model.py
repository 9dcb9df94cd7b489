"""Build the project's arm model data file from the MoBL-ARMS reference (maintainers only).

This script is how ``problems/data/arm30.json`` was made.  It reads the published
MoBL-ARMS OpenSim model (Holzbaur et al. 2005; Saul et al. 2015) with OpenSim, freezes the
shoulder girdle at the posture named below, and writes our own model description: bodies,
joint axes, inertias and 30 muscles with fixed path points, each quantity with a note on
where it came from.  Users never need to run it; it needs ``opensim`` and ``../shared``.

    python -m tools.build_model --reference ../shared/reference-models --out problems/data/arm30.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

MUSCLES = (
    "DELT1 DELT2 DELT3 SUPSP INFSP SUBSC TMIN TMAJ PECM1 PECM2 PECM3 LAT1 LAT2 LAT3 CORB "
    "TRIlong TRIlat TRImed ANC BIClong BICshort BRA BRD SUP PT PQ ECRL ECRB FCR FCU"
).split()
MAX_STRESS_NCM2 = 31.39
#: Posture at which the girdle (clavicle, scapula) and every moving path point are frozen.
FREEZE_POSTURE_RAD = {
    "elv_angle": 0.0,
    "shoulder_elv": 0.0,
    "shoulder_rot": 0.0,
    "elbow_flexion": 1.0,
    "pro_sup": 0.0,
}
REFERENCE_FILE = "MoBL_ARMS_tutorial_33/MoBL_ARMS_module6_7_CMC.osim"
#: Thorax-side bodies are frozen into the thorax; hand-side bodies are welded to the radius.
BODY_MAP = {
    "thorax": "thorax",
    "clavicle": "thorax",
    "scapula": "thorax",
    "humerus": "humerus",
    "ulna": "ulna",
    "radius": "radius",
    "proximal_row": "radius",
    "hand": "radius",
}


def _transform(osim, body, state) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (3, 3) and origin (3,) of ``body`` in ground."""
    tf = body.getTransformInGround(state)
    rot = np.array([[tf.R().get(i, j) for j in range(3)] for i in range(3)])
    pos = np.array([tf.p().get(i) for i in range(3)])
    return rot, pos


def _vec(v) -> list[float]:
    return [float(v.get(i)) for i in range(3)]


def _inertia_about_com(body) -> np.ndarray:
    inertia = body.getInertia()
    mom, prod = inertia.getMoments(), inertia.getProducts()
    ixx, iyy, izz = (mom.get(i) for i in range(3))
    ixy, ixz, iyz = (prod.get(i) for i in range(3))
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def _lump(parts: list[tuple[float, np.ndarray, np.ndarray]]) -> tuple[float, np.ndarray, np.ndarray]:
    """Combine (mass, com (3,), inertia about com (3, 3)) given in one frame."""
    mass = sum(m for m, _, _ in parts)
    com = sum(m * c for m, c, _ in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, i_c in parts:
        d = c - com
        inertia += i_c + m * (d @ d * np.eye(3) - np.outer(d, d))
    return mass, com, inertia


def _euler_xyz(rot: np.ndarray) -> list[float]:
    """Body-fixed X-Y-Z angles (OpenSim's orientation convention) of a rotation matrix."""
    beta = np.arcsin(np.clip(rot[0, 2], -1.0, 1.0))
    alpha = np.arctan2(-rot[1, 2], rot[2, 2])
    gamma = np.arctan2(-rot[0, 1], rot[0, 0])
    return [float(alpha), float(beta), float(gamma)]


def _rounded(a, nd: int = 8) -> list:
    return np.round(np.asarray(a, dtype=float), nd).tolist()


def build(reference_dir: Path) -> dict:
    """Return the model description as a JSON-ready dict."""
    import opensim as osim

    osim.Logger.setLevelString("error")
    model = osim.Model(str(reference_dir / REFERENCE_FILE))
    state = model.initSystem()
    coords = model.getCoordinateSet()
    for name, value in FREEZE_POSTURE_RAD.items():
        coords.get(name).setValue(state, value, False)
    model.assemble(state)
    model.realizePosition(state)
    bodies = {b.getName(): b for b in model.getBodySet()}
    r_th, p_th = _transform(osim, bodies["thorax"], state)

    def in_thorax(name: str) -> tuple[np.ndarray, np.ndarray]:
        rot, pos = _transform(osim, bodies[name], state)
        return r_th.T @ rot, r_th.T @ (pos - p_th)

    def rel(child: str, parent: str) -> tuple[np.ndarray, np.ndarray]:
        rc, pc = _transform(osim, bodies[child], state)
        rp, pp = _transform(osim, bodies[parent], state)
        return rp.T @ rc, rp.T @ (pc - pp)

    def axis(joint_name: str, k: int = 0) -> np.ndarray:
        joint = osim.CustomJoint.safeDownCast(model.getJointSet().get(joint_name))
        a = np.array(_vec(joint.getSpatialTransform().getTransformAxis(k).getAxis()))
        return a / np.linalg.norm(a)

    def joint_location(joint_name: str) -> np.ndarray:
        joint = model.getJointSet().get(joint_name)
        return np.array(_vec(joint.getParentFrame().findTransformInBaseFrame().p()))

    ref = f"MoBL-ARMS ({REFERENCE_FILE})"
    r_sh, p_gh = in_thorax("scapphant")
    elv_axis, shelv_axis = axis("shoulder0"), axis("shoulder1")
    # Radius pro/sup axis of the note: through the proximal radius (the radius origin, at the
    # radial head) and the midpoint of the wrist (the radiocarpal joint centre).
    wrist_in_radius = joint_location("radiocarpal")
    prosup_axis = -wrist_in_radius / np.linalg.norm(wrist_in_radius)
    mobl_prosup = axis("radioulnar")

    # The hand (and the massless proximal row) are welded to the radius at zero wrist angles.
    hand_parts = [(bodies["radius"].getMass(), np.array(_vec(bodies["radius"].getMassCenter())),
                   _inertia_about_com(bodies["radius"]))]
    for name in ("proximal_row", "hand"):
        rot, pos = rel(name, "radius")
        b = bodies[name]
        hand_parts.append((b.getMass(), pos + rot @ np.array(_vec(b.getMassCenter())),
                           rot @ _inertia_about_com(b) @ rot.T))
    r_mass, r_com, r_inertia = _lump(hand_parts)
    rot_hand, pos_hand = rel("hand", "radius")
    hand_point = pos_hand + rot_hand @ np.array(_vec(bodies["hand"].getMassCenter()))

    def body_entry(name, parent, loc, orient, rotations, mass, com, inertia, note):
        return {
            "name": name, "parent": parent,
            "location_in_parent_m": _rounded(loc), "orientation_in_parent_xyz_rad": _rounded(orient),
            "rotations": rotations, "mass_kg": round(float(mass), 8), "com_m": _rounded(com),
            "inertia_kgm2": _rounded([inertia[0, 0], inertia[1, 1], inertia[2, 2],
                                      inertia[0, 1], inertia[0, 2], inertia[1, 2]], 10),
            "source": note,
        }

    hum, uln = bodies["humerus"], bodies["ulna"]
    body_list = [
        body_entry("humerus", "thorax", p_gh, _euler_xyz(r_sh),
                   [{"coordinate": "elv_angle", "axis": _rounded(elv_axis)},
                    {"coordinate": "shoulder_elv", "axis": _rounded(shelv_axis)},
                    {"coordinate": "shoulder_rot", "axis": _rounded(elv_axis)}],
                   hum.getMass(), _vec(hum.getMassCenter()), _inertia_about_com(hum),
                   {"frame": f"{ref}: glenohumeral centre and scapphant orientation in the thorax "
                             f"at the freeze posture {FREEZE_POSTURE_RAD}",
                    "axes": f"{ref}: joints shoulder0 (elv_angle) and shoulder1 (shoulder_elv); "
                            "shoulder_rot about the humerus' own Y axis as shoulder2",
                    "inertia": f"{ref}: body humerus"}),
        body_entry("ulna", "humerus", joint_location("elbow"), [0.0, 0.0, 0.0],
                   [{"coordinate": "elbow_flexion", "axis": _rounded(axis("elbow"))}],
                   uln.getMass(), _vec(uln.getMassCenter()), _inertia_about_com(uln),
                   {"frame": f"{ref}: joint elbow", "axes": f"{ref}: joint elbow",
                    "inertia": f"{ref}: body ulna"}),
        body_entry("radius", "ulna", joint_location("radioulnar"), [0.0, 0.0, 0.0],
                   [{"coordinate": "pro_sup", "axis": _rounded(prosup_axis)}],
                   r_mass, r_com, r_inertia,
                   {"frame": f"{ref}: joint radioulnar (location)",
                    "axes": "the note's axis: from the radiocarpal joint centre (wrist midpoint) "
                            f"to the radius origin (proximal radius), {ref}; MoBL's own axis is "
                            f"{_rounded(mobl_prosup, 6)}",
                    "inertia": f"{ref}: bodies radius + proximal_row + hand lumped (hand welded "
                               "at deviation = flexion = 0)"}),
    ]

    muscles = []
    for name in MUSCLES:
        mus = model.getMuscles().get(name)
        pps = mus.getGeometryPath().getPathPointSet()
        points = []
        for i in range(pps.getSize()):
            pp = pps.get(i)
            if pp.getConcreteClassName() == "ConditionalPathPoint":
                continue  # active only over part of the range: the via-point fit replaces it
            frame = pp.getParentFrame().getName()
            loc = np.array(_vec(pp.getLocation(state)))
            target = BODY_MAP[frame]
            if target == "thorax":
                rot, pos = in_thorax(frame)
            elif frame != target:
                rot, pos = rel(frame, target)
            else:
                rot, pos = np.eye(3), np.zeros(3)
            points.append({"body": target, "location_m": _rounded(pos + rot @ loc),
                           "source": f"{pp.getName()} ({pp.getConcreteClassName()} on {frame})"})
        if len(points) == 2:
            # A straight line cannot follow a wrap: add one via point, on the first point's
            # body, at the segment's midpoint at the freeze posture (tools.fit_paths moves it).
            ends = []
            for p in points:
                rot, pos = (np.eye(3), np.zeros(3)) if p["body"] == "thorax" else in_thorax(p["body"])
                ends.append(pos + rot @ np.array(p["location_m"]))
            rot, pos = (np.eye(3), np.zeros(3)) if points[0]["body"] == "thorax" else in_thorax(points[0]["body"])
            mid = rot.T @ (0.5 * (ends[0] + ends[1]) - pos)
            points.insert(1, {"body": points[0]["body"], "location_m": _rounded(mid),
                              "source": "added via point (segment midpoint at the freeze posture)"})
        f_max = mus.getMaxIsometricForce()
        muscles.append({
            "name": name,
            "pcsa_cm2": round(f_max / MAX_STRESS_NCM2, 6),
            "optimal_fiber_length_m": mus.getOptimalFiberLength(),
            "tendon_slack_length_m": mus.getTendonSlackLength(),
            "pennation_rad": mus.getPennationAngleAtOptimalFiberLength(),
            "points": points,
            "source": f"{ref}: muscle {name}; PCSA = max_isometric_force {f_max} N / "
                      f"{MAX_STRESS_NCM2} N/cm2; wrapping surfaces and conditional points dropped; "
                      "moving points frozen at the freeze posture; via points fitted (fit_paths)",
        })

    ranges = {}
    for name in FREEZE_POSTURE_RAD:
        c = coords.get(name)
        ranges[name] = [c.getRangeMin(), c.getRangeMax()]
    return {
        "name": "arm30",
        "description": "5-DOF, 30-muscle right arm with a dual-body forearm (Yamaguchi, Moran and "
                       "Si 1995), built from MoBL-ARMS",
        "citation": "Holzbaur, Murray, Delp (2005) Ann Biomed Eng 33:829-840; Saul et al. (2015) "
                    "CMBE 18:1445-58; McFarland et al. (2019) J Biomech Eng 141:051006. "
                    "MoBL-ARMS data: non-commercial use only.",
        "gravity_m_s2": [0.0, -9.80665, 0.0],
        "max_isometric_stress_Ncm2": MAX_STRESS_NCM2,
        "freeze_posture_rad": FREEZE_POSTURE_RAD,
        "coordinates": [{"name": n, "range_rad": _rounded(r), "source": f"{ref}: coordinate {n}"}
                        for n, r in ranges.items()],
        "bodies": body_list,
        "hand_point": {"body": "radius", "location_m": _rounded(hand_point),
                       "source": f"{ref}: centre of mass of body hand at zero wrist angles"},
        "reference_prosup_axis_in_ulna": _rounded(mobl_prosup),
        "muscles": muscles,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=Path, default=Path("../shared/reference-models"))
    parser.add_argument("--out", type=Path, default=Path("problems/data/arm30.json"))
    args = parser.parse_args()
    data = build(args.reference)
    args.out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
