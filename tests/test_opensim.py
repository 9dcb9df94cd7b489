"""Our exported .osim against OpenSim 4.6 (run in a child process; see problems/opensim_tool)."""

import numpy as np
import pytest

from problems import opensim_tool
from problems.equations import evaluate_batched
from problems.osim_export import write_osim

pytestmark = pytest.mark.skipif(not opensim_tool.available(),
                                reason="OpenSim is not installed (pip install opensim)")


@pytest.fixture(scope="module")
def comparison(tmp_path_factory, salute):
    tmp = tmp_path_factory.mktemp("osim")
    model = salute.model
    write_osim(model.data, tmp / "arm30.osim")
    rng = np.random.default_rng(7)
    lo, hi = model.data.ranges_rad[:, 0], model.data.ranges_rad[:, 1]
    q = np.vstack([salute.motion.q_rad[::40], rng.uniform(lo + 0.2, hi - 0.2, (8, 5))])
    q[:, 1] = np.maximum(q[:, 1], 0.2)  # keep the Y-X-Y shoulder away from gimbal lock
    qd = rng.normal(0.0, 1.0, q.shape)
    np.save(tmp / "states.npy", np.hstack([q, qd]))
    opensim_tool.run("evaluate", "--model", str(tmp / "arm30.osim"), "--postures",
                     str(tmp / "states.npy"), "--out", str(tmp / "ref.npz"))
    ref = dict(np.load(tmp / "ref.npz"))
    mass, bias, moment_arms, lengths, _ = evaluate_batched(model.frame_terms, q, qd, np.zeros((len(q), 3)))
    _, g, _ = evaluate_batched(model.generalized_forces, q, np.zeros_like(q), np.zeros((len(q), 3)))
    ours = {"M": mass, "G": g, "VG": bias, "L": lengths, "R": moment_arms}
    return ours, ref


def test_enough_postures(comparison):
    assert comparison[1]["M"].shape[0] >= 20


@pytest.mark.parametrize("key", ["M", "G", "VG", "L", "R"])
def test_agrees_with_opensim(comparison, key):
    ours, ref = comparison
    scale = np.abs(ref[key]).max()
    assert np.abs(ours[key] - ref[key]).max() <= 1e-8 * scale
