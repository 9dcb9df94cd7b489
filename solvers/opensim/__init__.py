"""OpenSim's own tools behind the same Method contract: Static Optimization (:mod:`~solvers.opensim.so`),
Computed Muscle Control (:mod:`~solvers.opensim.cmc`) and Moco's MocoInverse
(:mod:`~solvers.opensim.moco_inverse`), with what they share (:mod:`~solvers.opensim.common`).  OpenSim
runs in a child process of its own: the tools themselves in :mod:`~solvers.opensim.tool_runs` (``python -m
solvers.opensim.tool_runs``, the one module here that imports ``opensim``, in that child only), the frames and
the rest in :mod:`problems.opensim.tool`.

They may import ``problems``, the contract at ``solvers``' top and our trajectory solvers (MocoInverse's row
solves Moco's own problem with our collocation beside it); never ``bench``.
"""
