"""The user's OpenSim model opened with OpenSim (child-process side): the model with its external loads and
the actuators of a ForceSet file added, built; a file OpenSim cannot read raises :class:`InputError` naming it."""

from __future__ import annotations

from pathlib import Path

from problems.opensim.io import InputError, first_line


def load_model(model_path: Path, external_loads: Path | None = None, actuators_file: Path | None = None):
    """The model with the external loads and the actuators of a ForceSet file added, built."""
    import opensim as osim

    if not model_path.is_file():
        raise InputError(f"{model_path}: no such model file")
    try:
        model = osim.Model(str(model_path))
    except Exception as exc:  # OpenSim's own parse error
        raise InputError(f"{model_path}: OpenSim cannot read this model ({first_line(exc)})") from None
    if actuators_file is not None:
        add_actuators(model, Path(actuators_file))
    if external_loads is not None:
        try:
            model.addModelComponent(osim.ExternalLoads(str(external_loads), True))
        except Exception as exc:
            raise InputError(f"{external_loads}: OpenSim cannot read these external loads ({first_line(exc)})"
                             ) from None
    try:
        state = model.initSystem()
    except Exception as exc:  # e.g. a load applied to a body the model lacks
        where = external_loads if external_loads is not None else model_path
        raise InputError(f"{where}: OpenSim cannot build the model with it ({first_line(exc)})") from None
    return model, state


ACTUATOR_KINDS = ("CoordinateActuator", "PointActuator", "TorqueActuator")


#: The least force per unit control a muscle may have (N): below it its column of A is noise.
MIN_FORCE_N = 1e-3


def add_actuators(model, path: Path) -> None:
    """The actuators of an OpenSim ForceSet file (a pipeline's reserves), added to the model."""
    import opensim as osim

    try:
        forces = osim.ForceSet(str(path))
    except Exception as exc:
        raise InputError(f"{path}: OpenSim cannot read this ForceSet ({first_line(exc)})") from None
    if forces.getSize() == 0:
        raise InputError(f"{path}: OpenSim reads no actuator in this ForceSet file (an empty or unreadable "
                         "<objects> list); an actuator file holds " + ", ".join(ACTUATOR_KINDS))
    coords = model.getCoordinateSet()
    for i in range(forces.getSize()):
        force = forces.get(i)
        kind = force.getConcreteClassName()
        if kind not in ACTUATOR_KINDS:
            raise InputError(f"{path}: '{force.getName()}' is a {kind}; an actuator file holds "
                             f"{', '.join(ACTUATOR_KINDS)}")
        if kind == "CoordinateActuator":
            coordinate = osim.CoordinateActuator.safeDownCast(force).get_coordinate()
            if not coords.contains(coordinate):
                raise InputError(f"{path}: actuator '{force.getName()}' acts on coordinate '{coordinate}', "
                                 "which the model does not have")
        model.addForce(force.clone())
