"""Our own model format and the built-in arm: the model's data (:mod:`~problems.arm.model_data`, from
``problems/data/arm30.json``), its equations and muscles written once as CasADi expressions
(:mod:`~problems.arm.equations`, :mod:`~problems.arm.muscles`), the desired motions
(:mod:`~problems.arm.motions`) and their variants (:mod:`~problems.arm.variants`), a problem on such a model
(:mod:`~problems.arm.problem`; on a model of this format from files: :mod:`problems.files.native_problem`), its
joint loads (:mod:`~problems.arm.loads`) and its export as an OpenSim model (:mod:`~problems.arm.osim_export`,
plain XML).

They may import ``problems``' top (frames, actuators, joint-reaction maps, errors, cache); never
``problems.opensim``, ``solvers`` or ``bench``.
"""
