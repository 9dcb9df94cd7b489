"""OpenSim's own tools, run for their methods (``opensim_so``, ``opensim_cmc``, ``moco_inverse``) in a child
process of their own, as every OpenSim call is (:mod:`problems.opensim.tool`: OpenSim's CasADi cannot share a
process with ours; this module never imports casadi):

    python -m solvers.opensim.tool_runs so --model M.osim --motion Q.mot --out DIR --t0 0 --t1 1 ...

Static Optimization, MocoInverse on the user's files (locked coordinates welded first) and CMC, each writing its
result files and a ``<tool>_run.json`` into ``--out``; :func:`run` starts one."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from problems.opensim.tool import (
    INPUT_ERROR,
    TOOL_COMMON,
    external_entry,
    file_stem,
    force_set_entry,
    log_to,
    tool_parser,
)
from problems.opensim.tool import run as run_tool


def run(*args: str, cwd: Path | None = None) -> None:
    """Run one of these tools in a child process (as :func:`problems.opensim.tool.run`)."""
    run_tool(*args, cwd=cwd, module=__name__)


SO_SETUP = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><AnalyzeTool name="{name}">
""" + TOOL_COMMON + """<solve_for_equilibrium_for_auxiliary_states>false</solve_for_equilibrium_for_auxiliary_states>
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

    from problems.opensim.motion import consistent_motion

    osim.Logger.setLevelString("error")
    out_dir.mkdir(parents=True, exist_ok=True)
    # a model with coupler constraints: SO on a copy whose dependent columns follow them
    motion_path = consistent_motion(model_path, motion_path, out_dir / "motion_consistent.sto")
    setup = out_dir / "so_setup.xml"
    name = file_stem(name)
    setup.write_text(SO_SETUP.format(name=name, model=model_path.resolve(), out=out_dir.resolve(), t0=t0, t1=t1,
                                     force_set=force_set_entry(actuators),
                                     physiology="true" if physiology else "false",
                                     tolerance=tolerance, motion=motion_path.resolve(),
                                     external=external_entry(external_loads),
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
    from problems.opensim.io import InputError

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

    from problems.opensim.dgf import processed as dgf_processed
    from problems.opensim.model_files import add_actuators
    from problems.opensim.motion import consistent_motion

    osim.Logger.setLevelString("error")
    out_dir.mkdir(parents=True, exist_ok=True)
    model = osim.Model(str(model_path))
    if actuators is not None:
        add_actuators(model, Path(actuators))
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
""" + TOOL_COMMON + """<solve_for_equilibrium_for_auxiliary_states>true</solve_for_equilibrium_for_auxiliary_states>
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
                                      force_set=force_set_entry(None),
                                      motion=motion_path.resolve(), tasks=tasks.resolve(), window=window_s,
                                      external=external_entry(external_loads),
                                      integrator_tolerance=float(integrator_tolerance),
                                      optimizer_tolerance=float(optimizer_tolerance)))
    tool = osim.CMCTool(str(setup))
    start = time.perf_counter()
    ok = bool(tool.run())
    return {"wall_s": time.perf_counter() - start, "success": ok,
            "states_file": str(out_dir / f"{name}_states.sto"),
            "force_file": str(out_dir / f"{name}_Actuation_force.sto")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    so = tool_parser(sub, "so")
    # every value that is one of the harness's settings is required here: its one default is the setting's
    # (solvers.opensim.common.OpenSimSettings), never a second one in the child
    so.add_argument("--physiology", type=int, required=True)
    so.add_argument("--tolerance", type=float, required=True)
    so.add_argument("--lowpass-hz", type=float, default=None)
    so.add_argument("--actuators", type=Path, default=None, help="a ForceSet .xml added to the model's forces")
    so.add_argument("--step", type=int, default=1, help="SO's step_interval: every k-th sample")
    mf = tool_parser(sub, "moco_files")
    mf.add_argument("--mesh", type=float, required=True)
    mf.add_argument("--tolerance", type=float, required=True)
    mf.add_argument("--constraint-tolerance", type=float, required=True)
    mf.add_argument("--actuators", type=Path, default=None)
    mf.add_argument("--lowpass-hz", type=float, default=None)
    mf.add_argument("--reserves-nm", type=float, required=True)
    mf.add_argument("--passive", type=int, default=0)
    mf.add_argument("--tendon", choices=("rigid", "compliant"), required=True)
    cm = tool_parser(sub, "cmc")
    cm.add_argument("--coordinates", required=True)
    cm.add_argument("--kp", type=float, required=True)
    cm.add_argument("--kv", type=float, required=True)
    cm.add_argument("--window", type=float, required=True)
    cm.add_argument("--integrator-tolerance", type=float, required=True)
    cm.add_argument("--optimizer-tolerance", type=float, required=True)
    args = parser.parse_args(argv)
    log_to(Path(args.out))
    if args.cmd == "cmc":
        res = computed_muscle_control(Path(args.model), Path(args.motion), Path(args.out),
                                      args.coordinates.split(","), args.kp, args.kv, args.window,
                                      args.t0, args.t1, args.external_loads, name=args.name,
                                      integrator_tolerance=args.integrator_tolerance,
                                      optimizer_tolerance=args.optimizer_tolerance)
        (Path(args.out) / "cmc_run.json").write_text(json.dumps(res))
    elif args.cmd == "moco_files":
        from problems.opensim.dgf import NotAllMuscles
        from problems.opensim.io import InputError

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
    return 0


if __name__ == "__main__":
    sys.exit(main())
