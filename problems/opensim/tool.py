"""OpenSim work in a process of its own.

OpenSim's wheel bundles its own CasADi library, which cannot share a process with the
``casadi`` package, so everything that touches OpenSim runs here, in a child process that
never imports casadi (``python -m problems.opensim.tool ...``), and talks through files.

    python -m problems.opensim.tool evaluate --model M.osim --postures Q.npy --out R.npz
    python -m problems.opensim.tool reference --reference-dir DIR --postures Q.npy \
        --muscles DELT1,... --out R.npz

OpenSim's own tools for their methods (SO, CMC, MocoInverse) run the same way from
:mod:`solvers.opensim.tool_runs`, which uses the helpers here.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np


@functools.cache
def available() -> bool:
    """Whether ``import opensim`` works in a fresh interpreter (asked once per process)."""
    from problems.environment import no_opensim

    if no_opensim():  # the test suite as a machine without OpenSim sees it
        return False
    proc = subprocess.run([sys.executable, "-c", "import opensim"], capture_output=True)
    return proc.returncode == 0


#: The exit status of a mistake in the user's files (the message is the last line of stderr).
INPUT_ERROR = 3


def run(*args: str, cwd: Path | None = None, module: str = __name__) -> None:
    """Run this tool (or ``module``, another entry of the same kind: OpenSim's own tools, next to their methods
    in :mod:`solvers.opensim.tool_runs`) in a child process (in ``cwd``: Moco writes its stop file, and leaves it
    when killed, in its working folder: the case's own, never the user's); a mistake in the user's files raises
    UsageError with its one-line message, anything else RuntimeError with OpenSim's output."""
    from problems.lifeline import preexec

    here = str(Path(__file__).resolve().parents[2])  # the suite's root: importable from any working folder
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH", "")) if p)}
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, preexec_fn=preexec)  # ends with its parent
    if proc.returncode == INPUT_ERROR:
        from problems.errors import UsageError

        raise UsageError(proc.stderr.strip().splitlines()[-1])
    if proc.returncode < 0:  # OpenSim itself died (its parser or model building can abort on a hostile file)
        import signal

        from problems.errors import UsageError

        try:
            name = signal.Signals(-proc.returncode).name
        except ValueError:
            name = f"signal {-proc.returncode}"
        files = [a for a in args if isinstance(a, str) and a.lower().endswith((".osim", ".xml", ".mot", ".sto"))]
        raise UsageError(f"OpenSim crashed ({name}) in '{args[0]}' on {', '.join(files) or 'its input'}: "
                         "a file OpenSim cannot read (damaged, or not an OpenSim file)")
    if proc.returncode != 0:
        raise RuntimeError(f"opensim_tool {' '.join(args)} failed:\n{proc.stderr[-2000:]}")


def evaluate(model_path: Path, postures: np.ndarray) -> dict[str, np.ndarray]:
    """OpenSim's numbers at postures (P, n) or states (P, 2n) = [q, qd].

    Returns mass matrix ``M`` (P, n, n), gravity torques ``G`` (P, n), velocity plus gravity
    torques ``VG`` (P, n) (from inverse dynamics at zero acceleration, muscles off), muscle
    lengths ``L`` (P, m) and moment arms ``R`` (P, n, m).
    """
    import opensim as osim

    osim.Logger.setLevelString("error")
    model = osim.Model(str(model_path))
    state = model.initSystem()
    coords = [model.getCoordinateSet().get(i) for i in range(model.getCoordinateSet().getSize())]
    muscles = [model.getMuscles().get(i) for i in range(model.getMuscles().getSize())]
    n = len(coords)
    out = {k: [] for k in ("M", "G", "VG", "L", "R")}
    solver = osim.InverseDynamicsSolver(model)
    for mu in muscles:  # gravity alone: no passive muscle force in the inverse dynamics
        mu.setAppliesForce(state, False)
    for row in postures:
        q, qd = row[:n], (row[n:] if row.size == 2 * n else np.zeros(n))
        for c, v in zip(coords, q):
            c.setValue(state, float(v), False)
        for c, v in zip(coords, qd):
            c.setSpeedValue(state, float(v))
        model.realizeDynamics(state)
        tau_vg = solver.solve(state, osim.Vector(n, 0.0))
        out["VG"].append([-tau_vg.get(i) for i in range(n)])
        for c in coords:
            c.setSpeedValue(state, 0.0)
        model.realizeDynamics(state)
        mat = osim.Matrix()
        model.getMatterSubsystem().calcM(state, mat)
        out["M"].append([[mat.get(i, j) for j in range(n)] for i in range(n)])
        tau = solver.solve(state, osim.Vector(n, 0.0))  # = -G at rest with no muscle force
        out["G"].append([-tau.get(i) for i in range(n)])
        out["L"].append([mu.getLength(state) for mu in muscles])
        out["R"].append([[mu.computeMomentArm(state, c) for mu in muscles] for c in coords])
    return {k: np.array(v) for k, v in out.items()}


REFERENCE_FILE = "MoBL_ARMS_tutorial_33/MoBL_ARMS_module6_7_CMC.osim"


def reference_geometry(reference_dir: Path, postures: np.ndarray, muscles: list[str],
                       step_rad: float = 1e-4) -> dict[str, np.ndarray]:
    """The wrapped MoBL-ARMS reference at our postures (P, 5): lengths (P, m) and moment
    arms (P, 5, m) as -dL/dq by central differences (coupled girdle coordinates assembled).

    Our shoulder is a pure Y-X-Y sequence; MoBL's third rotation is ``shoulder_rot`` plus the
    coupled ``shoulder1_r2``, so MoBL's ``shoulder_rot`` is set to ours minus that coupling.
    """
    import opensim as osim

    osim.Logger.setLevelString("error")
    model = osim.Model(str(reference_dir / REFERENCE_FILE))
    state = model.initSystem()
    cs = model.getCoordinateSet()
    names = ["elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion", "pro_sup"]
    coords = [cs.get(n) for n in names]
    coupled = cs.get("shoulder1_r2")
    muscle_objs = [model.getMuscles().get(n) for n in muscles]

    def lengths(q: np.ndarray) -> np.ndarray:
        for c, v in zip(coords, q):
            c.setValue(state, float(v), False)
        model.assemble(state)
        coords[2].setValue(state, float(q[2] - coupled.getValue(state)), False)
        model.assemble(state)
        model.realizePosition(state)
        return np.array([mu.getLength(state) for mu in muscle_objs])

    out_l, out_r = [], []
    for q in postures:
        out_l.append(lengths(q))
        arms = []
        for j in range(5):
            dq = np.zeros(5)
            dq[j] = step_rad
            arms.append(-(lengths(q + dq) - lengths(q - dq)) / (2 * step_rad))
        out_r.append(arms)
    return {"L": np.array(out_l), "R": np.array(out_r), "q": np.asarray(postures)}


# The part of a tool setup file that every tool here shares: model, output, time range.
TOOL_COMMON = """<model_file>{model}</model_file><replace_force_set>false</replace_force_set>{force_set}
<results_directory>{out}</results_directory><output_precision>12</output_precision>
<initial_time>{t0}</initial_time><final_time>{t1}</final_time>
"""

def spline_kinematics(model_path: Path, motion_path: Path, times: np.ndarray) -> dict[str, np.ndarray]:
    """The kinematics OpenSim's Static Optimization uses: the coordinates file in radians,
    a quintic ``GCVSplineSet`` of it, and its first and second derivatives at ``times``
    (speeds and target accelerations).  ``q`` is the spline's value there (the data at
    sample times).  Returns ``t``, ``q``, ``qd``, ``qdd`` (T,), (T, n) in the order of the
    model's coordinates."""
    import opensim as osim

    osim.Logger.setLevelString("error")
    model = osim.Model(str(model_path))
    model.initSystem()
    store = osim.Storage(str(motion_path))
    if store.isInDegrees():
        model.getSimbodyEngine().convertDegreesToRadians(store)
    splines = osim.GCVSplineSet(5, store)
    cs = model.getCoordinateSet()
    names = [cs.get(i).getName() for i in range(cs.getSize())]
    index = [splines.getIndex(name) for name in names]
    missing = [n for n, i in zip(names, index) if i < 0]
    if missing:
        raise ValueError(f"{motion_path}: no column for coordinate(s) {', '.join(missing)}")
    out = {"t": np.asarray(times, dtype=float)}
    for key, order in (("q", 0), ("qd", 1), ("qdd", 2)):
        out[key] = np.array([[splines.evaluate(i, order, float(t)) for i in index] for t in out["t"]])
    return out


def inverse_dynamics(model_path: Path, motion_path: Path, out_dir: Path, t0: float, t1: float,
                     lowpass_hz: float | None = None, external_loads: Path | None = None) -> dict:
    """OpenSim's InverseDynamicsTool with the muscles excluded: the generalized forces the
    motion needs (N m, N), one column per coordinate."""
    import opensim as osim

    from problems.opensim.motion import consistent_motion

    osim.Logger.setLevelString("error")
    out_dir.mkdir(parents=True, exist_ok=True)
    # a model with coupler constraints: on a copy whose dependent columns follow them
    motion_path = consistent_motion(model_path, motion_path, out_dir / "motion_consistent.sto")
    model = osim.Model(str(model_path))  # kept alive while the tool uses it
    model.initSystem()
    tool = osim.InverseDynamicsTool()
    tool.setModel(model)
    tool.setCoordinatesFileName(str(motion_path))
    tool.setLowpassCutoffFrequency(-1.0 if lowpass_hz is None else float(lowpass_hz))
    if external_loads is not None:
        tool.setExternalLoadsFileName(str(external_loads))
    tool.setStartTime(t0)
    tool.setEndTime(t1)
    excluded = osim.ArrayStr()
    excluded.append("Muscles")
    tool.setExcludedForces(excluded)
    tool.setResultsDir(str(out_dir))
    tool.setOutputGenForceFileName("inverse_dynamics.sto")
    if not tool.run():
        raise RuntimeError("InverseDynamicsTool failed")
    return {"file": str(out_dir / "inverse_dynamics.sto"), "motion_file": str(motion_path)}


def log_to(folder: Path | None) -> None:
    """OpenSim's log into ``folder/opensim.log`` (a tool's own work folder), never into the
    current directory (OpenSim's default file sink)."""
    import opensim as osim

    osim.Logger.removeFileSink()
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        osim.Logger.addFileSink(str(folder / "opensim.log"))


def force_set_entry(path: Path | None) -> str:
    """A ``<force_set_files>`` entry: actuators added to the model's own (not replacing them)."""
    return "<force_set_files />" if path is None else f"<force_set_files>{Path(path).resolve()}</force_set_files>"


def external_entry(path: Path | None) -> str:
    """An ``<external_loads_file>`` entry: the absolute path, or empty for no loads."""
    return "" if path is None else str(Path(path).resolve())


def tool_parser(sub, name: str):
    """A subcommand running one OpenSim tool on a model and a motion over [t0, t1]."""
    p = sub.add_parser(name)
    p.add_argument("--model", required=True)
    p.add_argument("--motion", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--t0", type=float, required=True)
    p.add_argument("--t1", type=float, required=True)
    p.add_argument("--external-loads", type=Path, default=None, help="ExternalLoads .xml (the hand load)")
    p.add_argument("--name", default="model", help="the tool's name: its result files are <name>_*.sto")
    return p


def file_stem(name: str) -> str:
    """A problem's name as the start of OpenSim's result file names (letters, digits, _ . - only)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(name)) or "model"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    v = sub.add_parser("evaluate")
    v.add_argument("--model", required=True)
    v.add_argument("--postures", required=True)
    v.add_argument("--out", required=True)
    r = sub.add_parser("reference")
    r.add_argument("--reference-dir", required=True)
    r.add_argument("--postures", required=True)
    r.add_argument("--muscles", required=True, help="comma-separated names")
    r.add_argument("--out", required=True)
    fr = sub.add_parser("frames", help="frame terms of a model along a motion (problems.opensim.builder)")
    fr.add_argument("--model", required=True)
    fr.add_argument("--motion")
    fr.add_argument("--states", help=".npz of t, q, qd, qdd over the free coordinates (instead of --motion)")
    fr.add_argument("--lowpass-hz", type=float)
    fr.add_argument("--start", type=float)
    fr.add_argument("--end", type=float)
    fr.add_argument("--frame-step", type=int, help="frames at every k-th sample of the window")
    fr.add_argument("--times", help=".npy of times: frames there (on the motion's own curves), not at its samples")
    fr.add_argument("--capacity", choices=("inextensible", "tendon_force"), default="inextensible",
                    help="a muscle's force at full activation: SO's, or its own tendon force's")
    fr.add_argument("--external-loads", help="an OpenSim ExternalLoads .xml")
    fr.add_argument("--actuators", help="an OpenSim ForceSet .xml of Coordinate/Point/TorqueActuators")
    fr.add_argument("--out", required=True, help="output .npz")
    dm = sub.add_parser("dgf_model", help="a model with its muscles DeGrooteFregly2016 as Moco processes them")
    dm.add_argument("--model", required=True)
    dm.add_argument("--tendon", choices=("rigid", "compliant"), default="rigid")
    dm.add_argument("--passive", type=int, default=0)
    dm.add_argument("--out", required=True, help="output .osim")
    dg = sub.add_parser("dgf_residual", help="OpenSim's DeGrooteFregly2016 equilibrium residual at given states")
    dg.add_argument("--model", required=True)
    dg.add_argument("--states", required=True, help=".npz of lmt, vmt, a, ft, dft, each (samples, muscles)")
    dg.add_argument("--out", required=True, help="output .npz")
    fa = sub.add_parser("accelerations", help="OpenSim's forward dynamics at given states and actuator forces")
    fa.add_argument("--model", required=True)
    fa.add_argument("--states", required=True, help=".npz of t, q, qd (free coordinates), names, forces")
    fa.add_argument("--external-loads")
    fa.add_argument("--actuators")
    fa.add_argument("--out", required=True, help="output .npz (qdd)")
    rx = sub.add_parser("reactions", help="the joint reactions' affine map at given states")
    rx.add_argument("--model", required=True)
    rx.add_argument("--states", required=True, help=".npz of t, q, qd over the free coordinates, dofs (their names)")
    rx.add_argument("--joints", help="comma-separated joint names (default: every joint)")
    rx.add_argument("--external-loads")
    rx.add_argument("--actuators")
    rx.add_argument("--out", required=True, help="output .npz")
    jr = sub.add_parser("joint_reaction", help="OpenSim's AnalyzeTool + JointReaction on a states and a forces file")
    jr.add_argument("--model", required=True)
    jr.add_argument("--states", required=True, help=".npz of t, q, qd over the free coordinates, dofs")
    jr.add_argument("--forces", required=True, help="a forces .sto (StaticOptimization_force.sto layout)")
    jr.add_argument("--joints")
    jr.add_argument("--external-loads")
    jr.add_argument("--actuators")
    jr.add_argument("--out", required=True, help="output folder")
    idt = tool_parser(sub, "id")
    idt.add_argument("--lowpass-hz", type=float, default=None)
    k = sub.add_parser("kinematics")
    k.add_argument("--model", required=True)
    k.add_argument("--motion", required=True)
    k.add_argument("--times", required=True, help=".npy of times (s)")
    k.add_argument("--out", required=True, help="output .npz")
    args = parser.parse_args(argv)
    log_to(Path(args.out) if args.cmd == "id" else None)
    if args.cmd == "id":
        res = inverse_dynamics(Path(args.model), Path(args.motion), Path(args.out), args.t0, args.t1,
                               args.lowpass_hz, args.external_loads)
        (Path(args.out) / "id_run.json").write_text(json.dumps(res))
    elif args.cmd == "frames":
        from problems.opensim.builder import build
        from problems.opensim.io import InputError

        try:
            res = build(Path(args.model), Path(args.motion) if args.motion else None, args.lowpass_hz,
                        args.start, args.end, dict(np.load(args.states)) if args.states else None,
                        Path(args.external_loads) if args.external_loads else None,
                        Path(args.actuators) if args.actuators else None, args.frame_step, args.capacity,
                        np.load(args.times) if args.times else None)
        except InputError as exc:
            print(exc, file=sys.stderr)
            return INPUT_ERROR
        np.savez(args.out, **res)
    elif args.cmd in ("reactions", "joint_reaction"):
        from problems.opensim.io import InputError
        from problems.opensim.reactions import joint_reaction_analysis, reaction_terms, write_states

        d = np.load(args.states)
        joints = args.joints.split(",") if args.joints else None
        loads = Path(args.external_loads) if args.external_loads else None
        acts = Path(args.actuators) if args.actuators else None
        dofs = [str(n) for n in d["dofs"]] if "dofs" in d else None
        try:
            if args.cmd == "reactions":
                terms = reaction_terms(Path(args.model), d["t"], d["q"], d["qd"], joints, loads, acts, dofs)
                np.savez(args.out, **terms)
            else:
                out = Path(args.out)
                out.mkdir(parents=True, exist_ok=True)
                states = write_states(out / "states.sto", Path(args.model), d["t"], d["q"], d["qd"], dofs)
                joint_reaction_analysis(Path(args.model), states, Path(args.forces), out, float(d["t"][0]),
                                        float(d["t"][-1]), joints, loads, acts)
        except InputError as exc:
            print(exc, file=sys.stderr)
            return INPUT_ERROR
    elif args.cmd == "dgf_model":
        import opensim as osim

        from problems.opensim.dgf import NotAllMuscles
        from problems.opensim.dgf import processed as dgf_processed

        osim.Logger.setLevelString("error")
        try:
            processed = dgf_processed(osim.Model(args.model), args.tendon == "compliant", bool(args.passive))
        except NotAllMuscles as exc:
            print(f"{args.model}: {exc}", file=sys.stderr)
            return INPUT_ERROR
        processed.initSystem()
        processed.printToXML(args.out)
    elif args.cmd == "dgf_residual":
        from problems.opensim.dgf import opensim_residuals

        d = np.load(args.states)
        np.savez(args.out, **opensim_residuals(Path(args.model), d["lmt"], d["vmt"], d["a"], d["ft"], d["dft"]))
    elif args.cmd == "accelerations":
        from problems.opensim.builder import forward_accelerations

        d = np.load(args.states)
        qdd = forward_accelerations(Path(args.model), d["t"], d["q"], d["qd"], [str(n) for n in d["names"]],
                                    d["forces"], Path(args.external_loads) if args.external_loads else None,
                                    Path(args.actuators) if args.actuators else None)
        np.savez(args.out, qdd=qdd)
    elif args.cmd == "kinematics":
        np.savez(args.out, **spline_kinematics(Path(args.model), Path(args.motion), np.load(args.times)))
    elif args.cmd == "reference":
        res = reference_geometry(Path(args.reference_dir), np.load(args.postures),
                                 args.muscles.split(","))
        np.savez(args.out, **res)
    else:
        np.savez(args.out, **evaluate(Path(args.model), np.load(args.postures)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
