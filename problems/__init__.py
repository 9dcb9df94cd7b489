"""Models, motions and frame problems.  Here at the top: what every problem shares (the frame problems,
:mod:`problems.frames`; what a problem offers, :mod:`problems.protocol`; declared actuators; EMG; a
joint-reaction map, :mod:`problems.joint_loads`; the registry of built-in problems and of problem sources;
errors, caches, the environment); below, ``problems.arm`` (our model format and the built-in arm),
``problems.files`` (problem files, a model of our format from files, frame problems in a ``.npz``) and
``problems.opensim`` (problems from a user's OpenSim files, OpenSim in a process of its own).  It imports
neither ``solvers`` nor ``bench``.

Importing the suite (any of ``problems``, ``solvers``, ``bench``) first caps the thread pools
of BLAS and OpenMP (IPOPT's MUMPS, OpenBLAS) at one thread unless the user set them: the
suite's linear algebra is many small solves, where extra threads buy nothing idle (600-interval
collocation 7.7 s either way) and, beside one busy process, make a 100-interval collocation
2.4-3.8x slower (1.0x with one thread).  numba's own kernels choose their threads themselves
(``solvers.kernels.dual_newton_compiled``).
"""

import os as _os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_name, "1")
