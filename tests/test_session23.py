"""Session 23 (lead): the result types hold their own invariants."""
import numpy as np
import pytest

from bevclassic.geometry import Pose2D
from bevclassic.stages import Alignment, Candidate, Retrieval


def test_ok_alignment_needs_a_pose():
    with pytest.raises(ValueError, match="needs a pose"):
        Alignment(None, True)
    assert Alignment(Pose2D(1.0, 2.0, 0.0), True).pose == Pose2D(1.0, 2.0, 0.0)


@pytest.mark.parametrize("reason", ["", "   ", None])
def test_failed_alignment_needs_a_reason(reason):
    with pytest.raises(ValueError, match="needs a reason"):
        Alignment(None, False, reason)
    with pytest.raises(ValueError, match="needs a reason"):
        Alignment.failed(reason)


def test_failed_alignment_keeps_its_pose_for_debugging():
    a = Alignment.failed("ambiguous", pose=Pose2D(3.0, 4.0, 0.5), confidence=0.1)
    assert not a.ok and a.pose == Pose2D(3.0, 4.0, 0.5) and a.reason == "ambiguous"


def test_ok_retrieval_needs_a_candidate():
    with pytest.raises(ValueError, match="at least one candidate"):
        Retrieval((), np.zeros((3, 3)))
    r = Retrieval((Candidate((1, 1), 0.5),), np.zeros((3, 3)))
    assert r.ok and r.best.cell == (1, 1)


def test_failed_retrieval_needs_a_reason():
    with pytest.raises(ValueError, match="needs a reason"):
        Retrieval.failed("", (2, 3))
    r = Retrieval.failed("query has no valid pixels", (2, 3))
    assert not r.ok and r.cell_scores.shape == (2, 3) and np.all(np.isneginf(r.cell_scores))
