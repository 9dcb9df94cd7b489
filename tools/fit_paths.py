"""Fit fixed via points so that our moment arms follow the wrapped MoBL-ARMS reference.

The reference wraps most muscles around surfaces; our paths are piecewise straight through
fixed points.  For each muscle the intermediate path points (origin and insertion stay)
are moved, within ``BOUND_M`` of their start in their own body frame, to minimise

    sum_postures sum_dof (r - r_ref)^2  +  W_L sum_postures (L - L_ref)^2  +  W_P |dp|^2

over salute postures and perturbations around them (the reference is evaluated by OpenSim
in a child process; see ``problems.opensim.tool.reference_geometry``).  Maintainers run it
after ``tools.build_model``; it rewrites the model file in place:

    python -m tools.fit_paths --reference ../shared/reference-models
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from problems.arm.equations import ArmModel
from problems.arm.model_data import DEFAULT_MODEL_FILE, load_model_data
from problems.arm.motions import salute_kinematics
from problems.opensim import tool as opensim_tool

BOUND_M = 0.04
W_LENGTH = 0.1
W_POINTS = 1e-4
SEED = 20261213


def fit_postures(samples: int = 60) -> np.ndarray:
    """Salute postures every 0.1 s plus seeded perturbations of them (rad), (P, 5)."""
    t = np.linspace(0.0, 3.0, 31)
    base = salute_kinematics(t)[0]
    rng = np.random.default_rng(SEED)
    extra = base[rng.integers(0, len(base), samples)] + rng.uniform(-0.25, 0.25, (samples, 5))
    extra[:, 1] = np.maximum(extra[:, 1], 0.2)
    extra[:, 3] = np.clip(extra[:, 3], 0.05, 2.2)
    return np.vstack([base, extra])


def reference(reference_dir: Path, postures: np.ndarray, muscles: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        np.save(Path(tmp) / "q.npy", postures)
        opensim_tool.run("reference", "--reference-dir", str(reference_dir), "--postures",
                         str(Path(tmp) / "q.npy"), "--muscles", ",".join(muscles),
                         "--out", str(Path(tmp) / "ref.npz"))
        return dict(np.load(Path(tmp) / "ref.npz"))


def fit_muscle(model: ArmModel, index: int, postures: np.ndarray, ref_l: np.ndarray,
               ref_r: np.ndarray) -> tuple[list[np.ndarray], float, float]:
    """Fitted intermediate point locations, and RMS moment-arm error before and after (m)."""
    muscle = model.data.muscles[index]
    inner = list(range(1, len(muscle.points) - 1))
    offsets = ca.SX.sym("dp", 3 * len(inner))
    pts = []
    for k, p in enumerate(muscle.points):
        pose = model._poses[p.body]
        loc = ca.DM(p.location_m)
        if k in inner:
            j = inner.index(k)
            loc = loc + offsets[3 * j:3 * j + 3]
        pts.append(pose.origin_m + pose.rotation @ loc)
    length = sum(ca.norm_2(b - a) for a, b in zip(pts[:-1], pts[1:]))
    arms = -ca.jacobian(length, model._q).T
    geo = ca.Function("geo", [model._q, offsets], [length, arms])
    mapped = geo.map(len(postures))
    lengths, moment_arms = mapped(postures.T, ca.repmat(offsets, 1, len(postures)))
    err_r = moment_arms - ca.DM(ref_r.T)
    err_l = lengths.T - ca.DM(ref_l)
    cost = ca.sumsqr(err_r) + W_LENGTH * ca.sumsqr(err_l) + W_POINTS * ca.sumsqr(offsets)
    rms = ca.Function("rms", [offsets], [ca.sqrt(ca.sumsqr(err_r) / err_r.numel())])
    if not inner:
        zero = np.zeros(0)
        before = float(rms(zero))
        return [], before, before
    solver = ca.nlpsol("fit", "ipopt", {"x": offsets, "f": cost},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                        "ipopt.max_iter": 500})
    x0 = np.zeros(3 * len(inner))
    res = solver(x0=x0, lbx=-BOUND_M, ubx=BOUND_M)
    x = np.asarray(res["x"]).ravel()
    fitted = [muscle.points[k].location_m + x[3 * j:3 * j + 3] for j, k in enumerate(inner)]
    return fitted, float(rms(x0)), float(rms(x))


def _with_points(data, index: int, fitted: list[np.ndarray]) -> ArmModel:
    """The model with muscle ``index``'s intermediate points replaced by ``fitted``."""
    from dataclasses import replace

    mus = data.muscles[index]
    points = list(mus.points)
    for k, loc in zip(range(1, len(points) - 1), fitted):
        points[k] = replace(points[k], location_m=np.asarray(loc))
    muscles = list(data.muscles)
    muscles[index] = replace(mus, points=tuple(points))
    return ArmModel(replace(data, muscles=tuple(muscles)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=Path, default=Path("../shared/reference-models"))
    parser.add_argument("--model-file", type=Path, default=DEFAULT_MODEL_FILE)
    args = parser.parse_args()
    data = load_model_data(args.model_file)
    model = ArmModel(data)
    postures = fit_postures()
    ref = reference(args.reference, postures, list(data.muscle_names))
    raw = json.loads(args.model_file.read_text())
    for i, entry in enumerate(raw["muscles"]):
        fitted, before, after = fit_muscle(model, i, postures, ref["L"][:, i], ref["R"][:, :, i])
        inner = range(1, len(entry["points"]) - 1)
        for k, loc in zip(inner, fitted):
            pt = entry["points"][k]
            pt["source"] = (f"{pt['source'].split(';')[0]}; via point fitted by tools/fit_paths.py "
                            f"to the wrapped reference's moment arms (was {pt['location_m']})")
            pt["location_m"] = np.round(loc, 6).tolist()
        entry["fit_rms_moment_arm_mm"] = {"before": round(before * 1e3, 3), "after": round(after * 1e3, 3)}
        # Rigid tendon: fibre length is L - l_ts.  Shift l_ts by the mean path-length
        # difference so that fibre lengths (and so force-length) follow the reference's.
        fitted_model = _with_points(data, i, fitted)
        lengths = np.asarray(ca.Function("L", [fitted_model._q], [fitted_model._muscle_lengths_expr()[i]])
                             .map(len(postures))(postures.T)).ravel()
        shift = float(np.mean(lengths - ref["L"][:, i]))
        l_ts_ref = entry.get("tendon_slack_length_reference_m", entry["tendon_slack_length_m"])
        entry["tendon_slack_length_reference_m"] = l_ts_ref
        entry["tendon_slack_length_m"] = round(l_ts_ref + shift, 6)
        print(f"{entry['name']:9s} RMS moment-arm error {before * 1e3:6.2f} -> {after * 1e3:6.2f} mm")
    raw["via_point_fit"] = {"postures": int(len(postures)), "seed": SEED, "bound_m": BOUND_M,
                            "weight_length": W_LENGTH, "weight_points": W_POINTS}
    args.model_file.write_text(json.dumps(raw, indent=1) + "\n")
    print(f"wrote {args.model_file}")


if __name__ == "__main__":
    main()
