"""OpenSim work in a process of its own.

OpenSim's wheel bundles its own CasADi library, which cannot share a process with the
``casadi`` package, so everything that touches OpenSim runs here, in a child process that
never imports casadi (``python -m problems.opensim.tool ...``), and talks through files.

    python -m problems.opensim.tool evaluate --model M.osim --postures Q.npy --out R.npz
    python -m problems.opensim.tool reference --reference-dir DIR --postures Q.npy \
        --muscles DELT1,... --out R.npz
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


def run(*args: str, cwd: Path | None = None) -> None:
    """Run this tool in a child process (in ``cwd``: Moco writes its stop file, and leaves it when killed, in
    its working folder: the case's own, never the user's); a mistake in the user's files raises UsageError
    with its one-line message, anything else RuntimeError with OpenSim's output."""
    from problems.lifeline import preexec

    here = str(Path(__file__).resolve().parents[2])  # the suite's root: importable from any working folder
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH", "")) if p)}
    proc = subprocess.run([sys.executable, "-m", "problems.opensim.tool", *args], cwd=cwd, env=env,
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
_TOOL_COMMON = """<model_file>{model}</model_file><replace_force_set>false</replace_force_set>{force_set}
<results_directory>{out}</results_directory><output_precision>12</output_precision>
<initial_time>{t0}</initial_time><final_time>{t1}</final_time>
"""

SO_SETUP = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><AnalyzeTool name="{name}">
""" + _TOOL_COMMON + """<solve_for_equilibrium_for_auxiliary_states>false</solve_for_equilibrium_for_auxiliary_states>
<AnalysisSet name="Analyses"><objects><StaticOptimization name="StaticOptimization">
<on>true</on><start_time>{t0}</start_time><end_time>{t1}</end_time><step_interval>{step}</step_interval>
<in_degrees>true</in_degrees><use_model_force_set>true</use_model_force_set>
<activation_exponent>2</activation_exponent><use_muscle_physiology>{physiology}</use_muscle_physiology>
<optimizer_convergence_criterion>{tolerance}</optimizer_convergence_criterion>
<optimizer_max_iterations>200</optimizer_max_iterations>
</StaticOptimization></objects><groups /></AnalysisSet>
<ControllerSet name="Controllers"><objects /><groups /></ControllerSet>
<external_loads_file>{external}</external_loads_file><states_file />
<coordinates_file>{motion}</coordinates_file><speeds_file />
<lowpass_cutoff_frequency_for_coordinates>{lowpass}</lowpass_cutoff_frequency_for_coordinates>
</AnalyzeTool></OpenSimDocument>
"""


def static_optimization(model_path: Path, motion_path: Path, out_dir: Path, physiology: bool,
                        tolerance: float, t0: float, t1: float, external_loads: Path | None = None,
                        lowpass_hz: float | None = None, actuators: Path | None = None, step: int = 1,
                        name: str = "model") -> dict:
    """OpenSim's Static Optimization (AnalyzeTool + StaticOptimization, exponent 2; the
    coordinates low-passed at ``lowpass_hz`` or, by default, not filtered) on a model and
    motion (plus the actuators of a ForceSet file, e.g. reserves), from a setup file written to
    ``out_dir``; OpenSim's result files land there too.
    Returns the tool's wall time and the result paths."""
    import time

    import opensim as osim

    from problems.opensim.builder import consistent_motion

    osim.Logger.setLevelString("error")
    out_dir.mkdir(parents=True, exist_ok=True)
    # a model with coupler constraints: SO on a copy whose dependent columns follow them
    motion_path = consistent_motion(model_path, motion_path, out_dir / "motion_consistent.sto")
    setup = out_dir / "so_setup.xml"
    name = file_stem(name)
    setup.write_text(SO_SETUP.format(name=name, model=model_path.resolve(), out=out_dir.resolve(), t0=t0, t1=t1,
                                     force_set=_force_set(actuators),
                                     physiology="true" if physiology else "false",
                                     tolerance=tolerance, motion=motion_path.resolve(),
                                     external=_external(external_loads),
                                     lowpass=-1 if lowpass_hz is None else lowpass_hz, step=int(step)))
    tool = osim.AnalyzeTool(str(setup))
    start = time.perf_counter()
    tool.run()
    return {"wall_s": time.perf_counter() - start, "setup_file": str(setup), "motion_file": str(motion_path),
            "activation_file": str(out_dir / f"{name}_StaticOptimization_activation.sto"),
            "force_file": str(out_dir / f"{name}_StaticOptimization_force.sto")}


def _solve_inverse(name: str, processor, table, out_dir: Path, t0: float, t1: float, mesh_interval_s: float,
                   tolerance: float, constraint_tolerance: float | None = None):
    """MocoInverse of a processed model and kinematics over [t0, t1]; its solution written (unsealed
    when it failed).  Returns (the tool, its MocoInverseSolution, wall time s, success, the solution
    file); the caller keeps the MocoInverseSolution alive while it uses ``getMocoSolution()``."""
    import time

    import opensim as osim

    inverse = osim.MocoInverse()
    inverse.setName(name)
    inverse.setModel(processor)
    inverse.setKinematics(table)
    inverse.set_initial_time(t0)
    inverse.set_final_time(t1)
    inverse.set_mesh_interval(mesh_interval_s)
    inverse.set_convergence_tolerance(tolerance)
    if constraint_tolerance is not None:
        inverse.set_constraint_tolerance(constraint_tolerance)
    inverse.set_kinematics_allow_extra_columns(True)
    start = time.perf_counter()
    solution = inverse.solve()
    wall = time.perf_counter() - start
    sol = solution.getMocoSolution()
    success = bool(sol.success())
    if not success:
        sol.unseal()
    path = out_dir / "moco_inverse_solution.sto"
    sol.write(str(path))
    return inverse, solution, wall, success, path


def weld_locked(model) -> list[str]:
    """Each joint whose coordinates are all locked replaced by a WeldJoint holding its child where the lock
    holds it (in the default state: the locked values), as Moco's own message suggests (Moco does not support
    locked coordinates); returns the welded joints' coordinates.  A joint with a locked coordinate beside a
    free one cannot be welded: an InputError naming it.  The poses are taken from ground transforms, so the
    weld is exact whatever the joint's kind (a CustomJoint's translations as functions of its angle too)."""
    from problems.opensim.builder import InputError

    state = model.initSystem()
    model.realizePosition(state)
    coords = model.getCoordinateSet()
    by_joint: dict[str, list[str]] = {}
    for i in range(coords.getSize()):
        c = coords.get(i)
        if c.get_locked():
            by_joint.setdefault(c.getJoint().getName(), []).append(c.getName())
    plan = []
    for name, locked in by_joint.items():
        joint = model.getJointSet().get(name)
        if joint.numCoordinates() != len(locked):
            free = [joint.get_coordinates(k).getName() for k in range(joint.numCoordinates())
                    if joint.get_coordinates(k).getName() not in locked]
            raise InputError(f"MocoInverse: joint '{name}' has the locked coordinate(s) {', '.join(locked)} beside "
                             f"the free {', '.join(free)}; Moco supports no locked coordinate and only a joint "
                             "whose coordinates are all locked can be welded: unlock it, or make it a joint of its own")
        child = joint.getChildFrame()
        parent_body, child_body = joint.getParentFrame().findBaseFrame(), child.findBaseFrame()
        at = _pose(child.getTransformInGround(state))
        in_parent = _relative(_pose(parent_body.getTransformInGround(state)), at)
        in_child = _relative(_pose(child_body.getTransformInGround(state)), at)
        plan.append((name, parent_body.getAbsolutePathString(), in_parent,
                     child_body.getAbsolutePathString(), in_child))
    import opensim as osim

    for name, parent_path, (p_loc, p_xyz), child_path, (c_loc, c_xyz) in plan:
        model.updJointSet().remove(model.getJointSet().getIndex(name))
        parent = osim.PhysicalFrame.safeDownCast(model.getComponent(parent_path))
        child = osim.PhysicalFrame.safeDownCast(model.getComponent(child_path))
        model.addJoint(osim.WeldJoint(name, parent, osim.Vec3(*p_loc), osim.Vec3(*p_xyz), child, osim.Vec3(*c_loc),
                                      osim.Vec3(*c_xyz)))
    welded = [c for name, _, _, _, _ in plan for c in by_joint[name]]
    if plan:
        try:
            model.finalizeConnections()
            model.initSystem()
        except Exception as exc:  # e.g. an actuator or a constraint on a welded coordinate
            raise InputError(f"MocoInverse: welding the joints of the locked coordinates {', '.join(welded)} leaves "
                             f"the model broken ({str(exc).strip().splitlines()[0][:200]}): something refers to "
                             "them (an actuator, a constraint, a path point); unlock them or remove what refers to "
                             "them") from None
    return welded


def _pose(transform) -> tuple[np.ndarray, np.ndarray]:
    """(R, p) of a SimTK Transform, as numpy."""
    rot, pos = transform.R(), transform.p()
    return (np.array([[rot.get(i, k) for k in range(3)] for i in range(3)]), np.array([pos.get(i) for i in range(3)]))


def _relative(base, frame) -> tuple[list[float], list[float]]:
    """``frame`` in ``base`` (both in ground): its location and body-fixed X-Y-Z angles, as a joint's offset
    frame is given."""
    (rb, pb), (rf, pf) = base, frame
    rot, loc = rb.T @ rf, rb.T @ (pf - pb)
    xyz = [np.arctan2(-rot[1, 2], rot[2, 2]), np.arctan2(rot[0, 2], np.hypot(rot[0, 0], rot[0, 1])),
           np.arctan2(-rot[0, 1], rot[0, 0])]  # atan2 for the middle angle too: exact near +-90 deg
    return [float(v) for v in loc], [float(v) for v in xyz]


def _dgf_activation(model) -> dict:
    """The activation dynamics of a processed model's DeGrooteFregly2016 muscles: each parameter's distinct
    values (``tau_activation_s``, ``tau_deactivation_s``, ``smoothing``) and whether any muscle ignores them."""
    import opensim as osim

    muscles = model.getMuscles()
    found = {"tau_activation_s": set(), "tau_deactivation_s": set(), "smoothing": set(), "ignored": False}
    for i in range(muscles.getSize()):
        dgf = osim.DeGrooteFregly2016Muscle.safeDownCast(muscles.get(i))
        if dgf is None:
            continue
        found["tau_activation_s"].add(float(dgf.get_activation_time_constant()))
        found["tau_deactivation_s"].add(float(dgf.get_deactivation_time_constant()))
        found["smoothing"].add(float(dgf.get_activation_dynamics_smoothing()))
        found["ignored"] |= bool(dgf.get_ignore_activation_dynamics())
    return {key: sorted(v) if isinstance(v, set) else v for key, v in found.items()}


def moco_inverse_on_files(model_path: Path, motion_path: Path, out_dir: Path, t0: float, t1: float,
                          mesh_interval_s: float, tolerance: float, constraint_tolerance: float,
                          external_loads: Path | None = None, actuators: Path | None = None,
                          lowpass_hz: float | None = None, reserves_Nm: float = 0.0, passive: bool = False,
                          name: str = "model", tendon: str = "rigid") -> dict:
    """MocoInverse on the user's own files: the model with its actuator file's actuators, processed as
    Moco requires (DeGrooteFregly2016 muscles, rigid tendons, or with ``tendon`` "compliant" their tendons
    compliant in Moco's implicit form; passive fibre force off unless ``passive``; reserves of ``reserves_Nm``
    only when asked), the motion (its consistent copy where the
    model has coupler constraints) low-passed as the problem is, its external loads.  Writes the
    processed model (``processed.osim``, without the loads, which the frame builder applies), the
    solution, and the kinematics Moco prescribed at the solution's times (``kinematics.npz``: the
    coordinates' own value, speed and acceleration outputs along the solution)."""

    import opensim as osim

    from problems.opensim.builder import _add_actuators, consistent_motion
    from problems.opensim.dgf import processed as dgf_processed

    osim.Logger.setLevelString("error")
    out_dir.mkdir(parents=True, exist_ok=True)
    model = osim.Model(str(model_path))
    if actuators is not None:
        _add_actuators(model, Path(actuators))
    model.finalizeConnections()
    welded = weld_locked(model)  # Moco supports no locked coordinate
    processed = dgf_processed(model, tendon == "compliant", passive, reserves_Nm)
    processed.initSystem()
    processed.printToXML(str(out_dir / "processed.osim"))
    used = osim.ModelProcessor(str(out_dir / "processed.osim"))
    if external_loads is not None:
        used.append(osim.ModOpAddExternalLoads(str(Path(external_loads).resolve())))
    # every coordinate, in radians, the dependent ones from their constraints (missing: the default)
    motion = consistent_motion(model_path, motion_path, out_dir / "motion_consistent.sto", complete=True)
    table = osim.TableProcessor(str(motion))
    if lowpass_hz is not None:
        table.append(osim.TabOpLowPassFilter(float(lowpass_hz)))
    table.append(osim.TabOpUseAbsoluteStateNames())
    probe = osim.Model(str(out_dir / "processed.osim"))
    probe.initSystem()
    span = np.array(table.process(probe).getIndependentColumn())
    # times as files print them: a window edge within 1e-6 s of the data's is the data's
    t0 = max(t0, float(span[0])) if t0 > span[0] - 1e-6 else t0
    t1 = min(t1, float(span[-1])) if t1 < span[-1] + 1e-6 else t1
    inverse, solution, wall, success, path = _solve_inverse(f"{file_stem(name)}_moco_inverse", used, table, out_dir,
                                                            t0, t1, mesh_interval_s, tolerance, constraint_tolerance)
    sol = solution.getMocoSolution()
    # Moco's own forces along the solution: each muscle's tendon force, each actuator's actuation
    study = inverse.initialize()
    forces = study.analyze(sol, osim.StdVectorString([r".*\|tendon_force", r".*\|actuation"]))
    osim.STOFileAdapter.write(forces, str(out_dir / "moco_forces.sto"))
    # the kinematics Moco prescribed, at the solution's times: its coordinates' own outputs
    state = probe.initSystem()
    coords = probe.getCoordinateSet()
    free = [coords.get(i) for i in range(coords.getSize()) if not coords.get(i).isConstrained(state)]
    names = [c.getName() for c in free]
    kinematics = study.analyze(sol, osim.StdVectorString([r".*\|value", r".*\|speed", r".*\|acceleration"]))
    klabels = list(kinematics.getColumnLabels())
    kdata = kinematics.getMatrix().to_numpy()
    t_sol = np.array(kinematics.getIndependentColumn(), dtype=float)
    kin = {key: np.column_stack([kdata[:, klabels.index(f"{c.getAbsolutePathString()}|{output}")] for c in free])
           for key, output in (("q", "value"), ("qd", "speed"), ("qdd", "acceleration"))}
    np.savez(out_dir / "kinematics.npz", t=t_sol, dofs=np.array(names), **kin)
    return {"wall_s": wall, "success": success, "status": sol.getStatus(),
            "iterations": int(sol.getNumIterations()), "objective": float(sol.getObjective()),
            "activation_dynamics": _dgf_activation(probe), "reserves_weight": float(inverse.get_reserves_weight()),
            "tendon": tendon,
            "solution_file": str(path), "forces_file": str(out_dir / "moco_forces.sto"),
            "processed_model": str(out_dir / "processed.osim"),
            "kinematics_file": str(out_dir / "kinematics.npz"), "welded": welded}




CMC_SETUP = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><CMCTool name="{name}">
""" + _TOOL_COMMON + """<solve_for_equilibrium_for_auxiliary_states>true</solve_for_equilibrium_for_auxiliary_states>
<maximum_number_of_integrator_steps>30000</maximum_number_of_integrator_steps>
<maximum_integrator_step_size>1</maximum_integrator_step_size>
<minimum_integrator_step_size>1e-8</minimum_integrator_step_size>
<integrator_error_tolerance>{integrator_tolerance!r}</integrator_error_tolerance>
<AnalysisSet name="Analyses"><objects /><groups /></AnalysisSet>
<ControllerSet name="Controllers"><objects /><groups /></ControllerSet>
<external_loads_file>{external}</external_loads_file><desired_kinematics_file>{motion}</desired_kinematics_file>
<task_set_file>{tasks}</task_set_file><constraints_file />
<lowpass_cutoff_frequency>-1</lowpass_cutoff_frequency><cmc_time_window>{window}</cmc_time_window>
<use_curvature_filter>false</use_curvature_filter><use_fast_optimization_target>true</use_fast_optimization_target>
<optimizer_algorithm>ipopt</optimizer_algorithm><numerical_derivative_step_size>0.0001</numerical_derivative_step_size>
<optimization_convergence_tolerance>{optimizer_tolerance!r}</optimization_convergence_tolerance>
<optimizer_max_iterations>2000</optimizer_max_iterations><use_verbose_printing>false</use_verbose_printing>
</CMCTool></OpenSimDocument>
"""
CMC_TASK = ("<CMC_Joint name=\"{c}\"><on>true</on><wrt_body>-1</wrt_body><express_body>-1</express_body>"
            "<active>true false false</active><weight>1 1 1</weight><kp>{kp} 1 1</kp><kv>{kv} 1 1</kv>"
            "<ka>1 1 1</ka><r0>0 0 0</r0><r1>0 0 0</r1><r2>0 0 0</r2><coordinate>{c}</coordinate>"
            "<limit>0</limit></CMC_Joint>")


def computed_muscle_control(model_path: Path, motion_path: Path, out_dir: Path, coordinates: list[str],
                            kp: float, kv: float, window_s: float, t0: float, t1: float,
                            external_loads: Path | None = None, name: str = "model", *,
                            integrator_tolerance: float, optimizer_tolerance: float) -> dict:
    """OpenSim CMC on our exported model (its muscles as ``settings.opensim.cmc_muscles``
    chose them: rigid-tendon DeGrooteFregly2016 by default) tracking the motion: joint tasks with
    gains ``kp``, ``kv`` (the same law as our tracking loop), fast target, IPOPT."""
    import time

    import opensim as osim

    osim.Logger.setLevelString("error")
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = out_dir / "cmc_tasks.xml"
    tasks.write_text('<?xml version="1.0" encoding="UTF-8" ?><OpenSimDocument Version="40000">'
                     '<CMC_TaskSet name="tasks"><objects>'
                     + "".join(CMC_TASK.format(c=c, kp=kp, kv=kv) for c in coordinates)
                     + "</objects><groups /></CMC_TaskSet></OpenSimDocument>\n")
    setup = out_dir / "cmc_setup.xml"
    name = file_stem(name)
    setup.write_text(CMC_SETUP.format(name=name, model=model_path.resolve(), out=out_dir.resolve(), t0=t0, t1=t1,
                                      force_set=_force_set(None),
                                      motion=motion_path.resolve(), tasks=tasks.resolve(), window=window_s,
                                      external=_external(external_loads),
                                      integrator_tolerance=float(integrator_tolerance),
                                      optimizer_tolerance=float(optimizer_tolerance)))
    tool = osim.CMCTool(str(setup))
    start = time.perf_counter()
    ok = bool(tool.run())
    return {"wall_s": time.perf_counter() - start, "success": ok,
            "states_file": str(out_dir / f"{name}_states.sto"),
            "force_file": str(out_dir / f"{name}_Actuation_force.sto")}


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

    from problems.opensim.builder import consistent_motion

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


def _log_to(folder: Path | None) -> None:
    """OpenSim's log into ``folder/opensim.log`` (a tool's own work folder), never into the
    current directory (OpenSim's default file sink)."""
    import opensim as osim

    osim.Logger.removeFileSink()
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        osim.Logger.addFileSink(str(folder / "opensim.log"))


def _force_set(path: Path | None) -> str:
    """A ``<force_set_files>`` entry: actuators added to the model's own (not replacing them)."""
    return "<force_set_files />" if path is None else f"<force_set_files>{Path(path).resolve()}</force_set_files>"


def _external(path: Path | None) -> str:
    """An ``<external_loads_file>`` entry: the absolute path, or empty for no loads."""
    return "" if path is None else str(Path(path).resolve())


def _tool_parser(sub, name: str):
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
    so = _tool_parser(sub, "so")
    # every value that is one of the harness's settings is required here: its one default is the setting's
    # (solvers.opensim.common.OpenSimSettings), never a second one in the child
    so.add_argument("--physiology", type=int, required=True)
    so.add_argument("--tolerance", type=float, required=True)
    so.add_argument("--lowpass-hz", type=float, default=None)
    so.add_argument("--actuators", type=Path, default=None, help="a ForceSet .xml added to the model's forces")
    so.add_argument("--step", type=int, default=1, help="SO's step_interval: every k-th sample")
    mf = _tool_parser(sub, "moco_files")
    mf.add_argument("--mesh", type=float, required=True)
    mf.add_argument("--tolerance", type=float, required=True)
    mf.add_argument("--constraint-tolerance", type=float, required=True)
    mf.add_argument("--actuators", type=Path, default=None)
    mf.add_argument("--lowpass-hz", type=float, default=None)
    mf.add_argument("--reserves-nm", type=float, required=True)
    mf.add_argument("--passive", type=int, default=0)
    mf.add_argument("--tendon", choices=("rigid", "compliant"), required=True)
    cm = _tool_parser(sub, "cmc")
    cm.add_argument("--coordinates", required=True)
    cm.add_argument("--kp", type=float, required=True)
    cm.add_argument("--kv", type=float, required=True)
    cm.add_argument("--window", type=float, required=True)
    cm.add_argument("--integrator-tolerance", type=float, required=True)
    cm.add_argument("--optimizer-tolerance", type=float, required=True)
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
    idt = _tool_parser(sub, "id")
    idt.add_argument("--lowpass-hz", type=float, default=None)
    k = sub.add_parser("kinematics")
    k.add_argument("--model", required=True)
    k.add_argument("--motion", required=True)
    k.add_argument("--times", required=True, help=".npy of times (s)")
    k.add_argument("--out", required=True, help="output .npz")
    args = parser.parse_args(argv)
    _log_to(Path(args.out) if args.cmd in ("so", "moco_files", "cmc", "id") else None)
    if args.cmd == "id":
        res = inverse_dynamics(Path(args.model), Path(args.motion), Path(args.out), args.t0, args.t1,
                               args.lowpass_hz, args.external_loads)
        (Path(args.out) / "id_run.json").write_text(json.dumps(res))
    elif args.cmd == "frames":
        from problems.opensim.builder import InputError, build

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
        from problems.opensim.builder import InputError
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
    elif args.cmd == "cmc":
        res = computed_muscle_control(Path(args.model), Path(args.motion), Path(args.out),
                                      args.coordinates.split(","), args.kp, args.kv, args.window,
                                      args.t0, args.t1, args.external_loads, name=args.name,
                                      integrator_tolerance=args.integrator_tolerance,
                                      optimizer_tolerance=args.optimizer_tolerance)
        (Path(args.out) / "cmc_run.json").write_text(json.dumps(res))
    elif args.cmd == "moco_files":
        from problems.opensim.builder import InputError
        from problems.opensim.dgf import NotAllMuscles

        try:
            res = moco_inverse_on_files(Path(args.model), Path(args.motion), Path(args.out), args.t0, args.t1,
                                        args.mesh, args.tolerance, args.constraint_tolerance, args.external_loads,
                                        args.actuators, args.lowpass_hz, args.reserves_nm, bool(args.passive),
                                        name=args.name, tendon=args.tendon)
        except (InputError, NotAllMuscles) as exc:
            print(exc, file=sys.stderr)
            return INPUT_ERROR
        (Path(args.out) / "moco_run.json").write_text(json.dumps(res))
    elif args.cmd == "so":
        res = static_optimization(Path(args.model), Path(args.motion), Path(args.out),
                                  bool(args.physiology), args.tolerance, args.t0, args.t1,
                                  args.external_loads, args.lowpass_hz, args.actuators, args.step, name=args.name)
        (Path(args.out) / "so_run.json").write_text(json.dumps(res))
    elif args.cmd == "reference":
        res = reference_geometry(Path(args.reference_dir), np.load(args.postures),
                                 args.muscles.split(","))
        np.savez(args.out, **res)
    else:
        np.savez(args.out, **evaluate(Path(args.model), np.load(args.postures)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
