"""OpenSim's own tools behind the same Method contract: Static Optimization (:mod:`~solvers.opensim.so`),
Computed Muscle Control (:mod:`~solvers.opensim.cmc`) and Moco's MocoInverse
(:mod:`~solvers.opensim.moco_inverse`), with what they share (:mod:`~solvers.opensim.common`).  OpenSim
runs in a child process of its own (:mod:`problems.opensim.tool`); nothing here imports ``opensim``.

They may import ``problems``, the contract at ``solvers``' top and our trajectory solvers (MocoInverse's row
solves Moco's own problem with our collocation beside it); never ``bench``.
"""
