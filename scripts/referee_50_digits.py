"""How far the exact backends are from the optimum itself, by an extended-precision referee.

    python scripts/referee_50_digits.py --p 10 --every 20 [--problems salute salute_loaded]

For every ``--every``-th frame of each built-in problem: the 50-digit optimum of min sum |x|^p
s.t. A x = b, lb <= x <= ub (``tests/extended_precision.py``), then, over the largest stress:

* ``dual_newton`` (``solvers.kernels.dual_newton.solve_dual`` on the whole motion, as ``bench`` runs it) and
  ``casadi`` (IPOPT, ``solvers.kernels.nlp``, warm-started frame to frame on the frames refereed) from it;
* how far the optimum itself moves when every entry of A moves by one unit in the last place (a
  random sign each): what an answer computed from a rounded A can be held to at that frame.

Prints one line per problem (frames refereed, frames whose optimum such a change moves by less than
1e-5, the largest error of each backend on all of them and on those, frames above 1e-4).  Needs the
``test`` extra (mpmath).  A maintainer's tool: not installed with the suite.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from extended_precision import optimum_at_50_digits  # noqa: E402

from problems.registry import get_problem  # noqa: E402
from solvers.kernels.dual_newton import solve_dual  # noqa: E402
from solvers.kernels.nlp import NLPSolver  # noqa: E402

WELL_DETERMINED = 1e-5
GOAL = 1e-4


def referee(name: str, p: float, every: int, seed: int = 1) -> dict:
    fs = get_problem(name).frames()
    ours = solve_dual(fs.A, fs.b, fs.ub, p, fs.lb)[0]
    picked = np.arange(0, fs.A.shape[0], every)
    casadi = NLPSolver(p=p, backend="casadi")
    theirs = casadi.solve_frames(fs.A[picked], fs.b[picked], fs.lb[picked], fs.ub[picked]).sigma_Ncm2
    rng = np.random.default_rng(seed)
    eps = np.finfo(float).eps
    rows = []
    for k, f in enumerate(picked):
        exact = None
        for start in (ours[f], theirs[k]):
            try:
                exact = optimum_at_50_digits(fs.A[f], fs.b[f], fs.lb[f], fs.ub[f], start, p)
                break
            except (AssertionError, ZeroDivisionError):
                continue
        if exact is None:
            continue
        top = np.abs(exact).max()
        moved_a = fs.A[f] * (1.0 + eps * rng.choice([-1.0, 1.0], fs.A[f].shape))
        try:
            shift = np.abs(optimum_at_50_digits(moved_a, fs.b[f], fs.lb[f], fs.ub[f], exact, p) - exact).max() / top
        except (AssertionError, ZeroDivisionError):
            shift = np.nan
        rows.append((f, shift, np.abs(ours[f] - exact).max() / top, np.abs(theirs[k] - exact).max() / top))
    return {"problem": name, "p": p, "frames": len(picked), "rows": rows}


def line(r: dict) -> str:
    a = np.array([row[1:] for row in r["rows"]], dtype=float)
    if not len(a):
        return f"{r['problem']} p = {r['p']:g}: no frame refereed"
    good = a[:, 0] < WELL_DETERMINED

    def worst(col, rows):
        return f"{np.nanmax(a[rows, col]):.1e}" if rows.any() else "-"

    every = np.ones(len(a), dtype=bool)
    return (f"{r['problem']} p = {r['p']:g}: {len(a)} of {r['frames']} frames refereed, {int(good.sum())} "
            f"whose optimum a 1-ulp change of A moves by < {WELL_DETERMINED:g} "
            f"(largest move {np.nanmax(a[:, 0]):.1e}); "
            f"error / largest stress, all | well-determined: dual_newton {worst(1, every)} | {worst(1, good)}, "
            f"casadi {worst(2, every)} | {worst(2, good)}; frames above {GOAL:g}: dual_newton "
            f"{int((a[:, 1] > GOAL).sum())}, casadi {int((a[:, 2] > GOAL).sum())}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--p", type=float, required=True)
    ap.add_argument("--every", type=int, default=20)
    ap.add_argument("--problems", nargs="+", default=["salute", "salute_loaded", "salute_load_step"])
    args = ap.parse_args(argv)
    for name in args.problems:
        print(line(referee(name, args.p, args.every)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
