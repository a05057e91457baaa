"""Kill tests for the predictions reader / writer mutants of the mut23 audit: p_2m 0.0 survives the file,
hypotheses keep their order and their digits, a line without ``ok`` is judged by its pose, and
``extra=False`` keeps the format's keys only."""
from __future__ import annotations

import json

import pytest

from bevclassic.geometry import Pose2D
from bevclassic.predictions import Hypothesis, Prediction, PredictionWriter, read_predictions


def test_p_2m_zero_is_written_and_read_back_as_zero(tmp_path):
    """DSP08: a declined or errored line's p_2m 0.0 is a probability, not 'absent': dropped, the sample
    left the ECE, Brier and n_with_p without a word."""
    from bevclassic.metrics import SampleScore, aggregate

    declined = Prediction("a", None, None, ok=False, p_2m=0.0)
    assert declined.to_dict()["p_2m"] == 0.0
    with PredictionWriter(tmp_path / "predictions.jsonl") as w:
        w.write(declined)
        w.write(Prediction("b", (0, 0), Pose2D(1.0, 2.0, 0.0), p_2m=0.0))
        w.write(Prediction("c", (0, 0), Pose2D(1.0, 2.0, 0.0)))
    got = read_predictions(tmp_path / "predictions.jsonl")
    assert got["a"].p_2m == 0.0 and got["b"].p_2m == 0.0 and got["c"].p_2m is None
    # an all-zero run keeps its integrity section: two samples with p, both at 0
    scores = [SampleScore(k, False, False, None, None, False, float("inf"), float("inf"), 0.0, 0.0, p.p_2m)
              for k, p in got.items()]
    it = aggregate(scores)["integrity"]
    assert it["n_with_p"] == 2 and it["brier"] == 0.0 and it["at"]["0.5"]["n"] == 0


def test_hypotheses_keep_their_order_and_their_digits(tmp_path):
    """DSP15 (best first survives the file) and DSP19 (a hypothesis is written unrounded, like its answer:
    rounded up it could outrank it)."""
    assert Hypothesis(Pose2D(0.0, 0.0, 0.0), 0.12345).to_dict()["p_2m"] == 0.12345
    p = Prediction("a", (1, 2), Pose2D(1.0, 2.0, 0.5), p_2m=0.31234,
                   hypotheses=(Hypothesis(Pose2D(81.0, 2.0, 0.5), 0.30996),
                               Hypothesis(Pose2D(-40.0, 2.0, 0.5), 0.1), Hypothesis(Pose2D(5.0, 90.0, 0.0), 0.05)))
    f = tmp_path / "predictions.jsonl"
    f.write_text(json.dumps(p.to_dict()) + "\n")
    got = read_predictions(f)["a"]
    assert [h.p_2m for h in got.hypotheses] == [0.30996, 0.1, 0.05]
    assert [h.pose.x for h in got.hypotheses] == [81.0, -40.0, 5.0]
    assert got == p


def test_a_line_without_ok_is_ok_when_it_has_a_pose(tmp_path):
    """DSP10: without ``ok`` an error line ({"id", "reason"}) must not read as an ok one, or resume never
    re-tries it."""
    f = tmp_path / "predictions.jsonl"
    lines = [{"id": "a"}, {"id": "b", "reason": "error: boom"},
             {"id": "c", "pose": {"x": 1.0, "y": 2.0, "yaw": 0.0}}]
    f.write_text("".join(json.dumps(d) + "\n" for d in lines))
    got = read_predictions(f)
    assert (got["a"].ok, got["b"].ok, got["c"].ok) == (False, False, True)


def test_reading_without_extra_keeps_the_format_s_keys_only(tmp_path):
    """DSP20: score_files and the writer's ``done`` hold 1 KB a line, not 7 (cell_scores, timings)."""
    f = tmp_path / "predictions.jsonl"
    line = {"id": "a", "cell": [1, 2], "pose": {"x": 1.0, "y": 2.0, "yaw": 0.0}, "p_2m": 0.5,
            "cell_scores": [[0.1] * 10] * 10, "timing": {"coarse_s": 0.1}}
    f.write_text(json.dumps(line) + "\n")
    assert read_predictions(f, extra=False)["a"].extra == {}
    full = read_predictions(f)["a"]
    assert set(full.extra) == {"cell_scores", "timing"} and full.p_2m == 0.5


@pytest.mark.parametrize("bad, key", [({"p_2m": True}, "p_2m"),
                                      ({"hypotheses": [{"pose": {"x": 0, "y": 0, "yaw": 0}, "p_2m": False}]},
                                       "hypotheses[0].p_2m")])
def test_a_boolean_probability_is_refused_naming_its_key(tmp_path, bad, key):
    """DSP07 (closed at HEAD by test_split23; kept here beside its kin): JSON true is no probability."""
    from bevclassic.errors import InputError

    f = tmp_path / "predictions.jsonl"
    f.write_text(json.dumps({"id": "a", **bad}) + "\n")
    with pytest.raises(InputError) as e:
        read_predictions(f)
    assert e.value.key == key and e.value.line == 1


def test_the_writer_s_done_holds_the_lines_written_since_without_their_extra_keys(tmp_path):
    """DSP18 (no caller reads ``done`` after writing today; the docstring promises it): a line written is done,
    held with the format's keys only."""
    with PredictionWriter(tmp_path / "predictions.jsonl", digests={"a": "d1"}) as w:
        w.write(Prediction("a", (0, 0), Pose2D(1.0, 2.0, 0.0), p_2m=0.4, extra={"cell_scores": [[0.1]]}))
        assert set(w.done) == {"a"} and w.done["a"].extra == {} and w.done["a"].p_2m == 0.4
    again = PredictionWriter(tmp_path / "predictions.jsonl")
    again.close()
    assert set(again.done) == {"a"} and again.done["a"].extra == {}
    written = read_predictions(tmp_path / "predictions.jsonl")["a"]
    assert written.extra == {"cell_scores": [[0.1]], "sample_digest": "d1"}
