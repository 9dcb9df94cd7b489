"""Problems from a user's OpenSim files: OpenSim's work in a child process of its own
(:mod:`~problems.opensim.tool`; its wheel bundles a CasADi that cannot share a process with ours),
the frame problems OpenSim builds there (:mod:`~problems.opensim.builder`), the problem on this side
(:mod:`~problems.opensim.problem`) and OpenSim's storage files (:mod:`~problems.opensim.io`, numpy only).

They may import ``problems``' top and :mod:`problems.arm` (the arm exported for OpenSim's tools); never
``solvers`` or ``bench``.
"""
