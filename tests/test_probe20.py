"""Session 20's probe (eval/results/probe20_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file and key, or the right result)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from bevclassic.errors import ConfigError, InputError

DATA = Path(os.environ.get("BEVCLASSIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


# --- --set: a mapping option's values are typed, a bare `dict` option must be a mapping ---------------
@pytest.mark.parametrize("kind, name, options, message", [
    # an AttributeError traceback from the aligner's own check ('list' object has no attribute 'items')
    ("aligner", "correlation", {"class_weights": [1, 2]},
     "aligner[correlation].class_weights: expected a mapping, got [1, 2]"),
    ("aligner", "correlation", {"class_weights": "walkway"},
     "aligner[correlation].class_weights: expected a mapping, got 'walkway'"),
    # "retriever[pyramid]: could not convert string to float: 'x'" (no key); true was read as weight 1
    ("retriever", "pyramid", {"channels": {"walkway": "x"}},
     "retriever[pyramid].channels.walkway: expected a number, got 'x'"),
    ("retriever", "pyramid", {"channels": {"walkway": True}},
     "retriever[pyramid].channels.walkway: expected a number, got True"),
    ("retriever", "correlation", {"channels": {"walkway": None}},
     "retriever[correlation].channels.walkway: expected a number, got None"),
])
def test_mapping_options_are_type_checked_with_their_key(kind, name, options, message):
    from bevclassic import registry

    with pytest.raises(ConfigError) as e:
        registry.create(kind, name, options)
    assert str(e.value) == message


def test_mapping_option_values_given_as_text_numbers_are_read():
    from bevclassic import registry

    r = registry.create("retriever", "pyramid", {"channels": {"walkway": "2"}})
    assert r.config.channels["walkway"] == 2.0 and isinstance(r.config.channels["walkway"], float)


# --- plots: the error CDF of a run whose errors are all alike, or all below the axis -------------------
def _cdf_line(monkeypatch, tmp_path, errors):
    import math

    from bevclassic import plots
    from bevclassic.metrics import SampleScore

    drawn = {}

    def keep(fig, path):
        drawn["ax"] = fig.axes[0]
        fig.savefig(path)
        return path
    monkeypatch.setattr(plots, "_save", keep)
    scores = [SampleScore(f"s{i}", False, False, None, None, math.isfinite(e), e, 0.0, 1.0, 0.1)
              for i, e in enumerate(errors)]
    plots.error_cdf(tmp_path / "cdf.png", scores)
    ax = drawn["ax"]
    assert len(ax.lines) == 1 + 4  # the curve, then the four recall thresholds
    x, y = (np.asarray(v, float) for v in ax.lines[0].get_data())
    return ax, x, y


@pytest.mark.parametrize("errors, final", [
    ([0.0] * 5, 1.0),                   # a perfect run: 0 m on a log axis drew nothing (an empty plot)
    ([0.5] * 4 + [float("inf")], 0.8),  # errors all alike: a step curve of one x drew nothing
    ([0.01, 0.3, 2.0, 40.0], 1.0),      # below the axis' 5 cm
])
def test_error_cdf_runs_across_the_axis_and_shows_every_found_sample(monkeypatch, tmp_path, errors, final):
    ax, x, y = _cdf_line(monkeypatch, tmp_path, errors)
    lo, hi = ax.get_xlim()
    assert x[0] == pytest.approx(lo) and x[-1] == pytest.approx(hi)  # from the left edge to the right one
    assert y[0] == 0.0 and y[-1] == pytest.approx(final)
    assert np.all(x >= lo) and np.all(np.diff(y) >= 0)
    assert ax.get_ylim()[1] > 1.0  # a curve at 1.0 lay on the frame, unseen
    # the fraction at 1 m is the run's Recall@1 m
    at_1m = y[np.searchsorted(x, 1.0, side="right") - 1]
    assert at_1m == pytest.approx(np.mean(np.asarray(errors) <= 1.0))


# --- fusion: evidence tables are log-odds of a sane size; the fused posterior never overflows ---------
@pytest.mark.parametrize("entry", [[1e30, -1e30], [1e38, 0.0], [0.0, -31.0]])
def test_fusion_table_entries_past_any_measured_log_odds_are_refused(entry):
    from bevclassic import registry

    with pytest.raises(ConfigError) as e:  # ran: numpy printed "overflow encountered in exp"
        registry.create("segmenter", "fusion", {"night": {"lidar": {"drivable_area": entry}}})
    assert str(e.value).startswith("segmenter[fusion].night.lidar: drivable_area must be natural log-odds "
                                   "within +-30")


def test_fused_evidence_of_strong_sensors_is_a_posterior_without_overflow():
    from bevclassic.fusion.evidence import MAX_LLR, ClassEvidence, fuse_evidence
    from bevclassic.geometry import EgoFrame
    from bevclassic.raster import CLASSES, BEVRaster

    frame = EgoFrame((8, 8), 0.5)
    layers = np.zeros((len(CLASSES), 8, 8), np.float32)
    layers[0, :4] = 1.0  # drivable ahead, none behind, said by all three sensors at full strength
    r = BEVRaster(layers, CLASSES, frame, np.ones((8, 8), bool))
    strong = ClassEvidence(drivable_area=(MAX_LLR, -MAX_LLR))
    names = ("lidar", "camera", "camera_shadow")
    with np.errstate(all="raise"):  # 3 x 30 log-odds: exp(90) is past float32's range
        out = fuse_evidence({n: r for n in names}, {n: strong for n in names})
    d = out.layer("drivable_area")
    assert np.all(d[:4] == 1.0) and np.all(d[4:] < 1e-20) and out.valid.all()
