"""Our fixed-via-point paths against the wrapped MoBL-ARMS reference (OpenSim, ../shared)."""


import numpy as np
import pytest

from problems.files.shared_data import WHERE, shared_root
from problems.opensim import tool as opensim_tool

REFERENCE = shared_root() / "reference-models"

pytestmark = [
    pytest.mark.skipif(not REFERENCE.exists(), reason=f"reference models not found at {REFERENCE} " + WHERE),
    pytest.mark.skipif(not opensim_tool.available(), reason="OpenSim is not installed"),
]


@pytest.fixture(scope="module")
def comparison():
    from tools.model_card import compare_with_reference

    return compare_with_reference(REFERENCE, every=20)


def test_signs_agree_where_reference_exceeds_5mm(comparison):
    bad = np.argwhere(comparison["sign_mismatch"])
    described = [(comparison["muscles"][j], comparison["dofs"][i]) for _, i, j in bad]
    assert not described, f"sign disagreements: {described}"


def test_moment_arms_follow_reference(comparison):
    # Stated bound: every muscle-DOF RMS difference over the salute within 10 mm (the fixed
    # scapula and frozen girdle alone account for several mm at the shoulder).
    worst = comparison["rms_m"].max()
    assert worst < 0.010


def test_fibre_lengths_follow_reference(comparison):
    # Paths are shorter or longer than the wrapped ones by up to a few cm; the tendon slack
    # length absorbs the mean difference, so L - l_ts (the rigid-tendon fibre length that the
    # force-length curve sees) stays within 1.5 cm of the reference's along the salute.
    from problems.registry import get_problem

    raw = get_problem("salute").model.data.raw["muscles"]
    ours = comparison["L"] - np.array([m["tendon_slack_length_m"] for m in raw])
    ref = comparison["L_ref"] - np.array([m["tendon_slack_length_reference_m"] for m in raw])
    smooth = ~discontinuous_reference(comparison)
    assert smooth.sum() >= 28
    assert np.abs(ours - ref)[:, smooth].max() < 0.015


def discontinuous_reference(cmp) -> np.ndarray:
    """Muscles whose wrapped reference length jumps between neighbouring postures by more
    than its moment arms allow (a wrap flipping sides, e.g. MoBL's SUP near pro_sup 0.1 rad)."""
    dq = np.abs(np.diff(cmp["q"], axis=0))  # (P-1, n)
    allowed = np.einsum("pn,pnm->pm", dq, np.abs(cmp["R_ref"][1:]) + np.abs(cmp["R_ref"][:-1])) / 2
    jump = np.abs(np.diff(cmp["L_ref"], axis=0))
    return np.any(jump > 2 * allowed + 0.005, axis=0)
