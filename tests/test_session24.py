"""Session 24: the reference pipeline of eval/reference_pipeline.py finds a clean query where the truth is."""
from __future__ import annotations

import math

import pytest

from bevclassic.dataset import Dataset
from bevclassic.geometry import Pose2D
from bevclassic.synth import write_dataset

from _eval_modules import load_eval


@pytest.fixture(scope="module")
def clean_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref") / "clean"
    write_dataset(d, seed=3, samples=2, level="clean")
    return Dataset(d)


def test_reference_places_a_clean_query_at_its_truth(clean_set):
    ref = load_eval("reference_pipeline")
    s = clean_set.samples[0]
    window, grid = clean_set.load_window(s)
    pose, cell, score = ref.localize_reference(clean_set.load_query(s), window, grid)
    assert pose.distance(s.pose) < 1.0
    assert math.degrees(abs(pose.yaw_error(s.pose))) < 2.0
    assert cell == grid.cell_of((s.pose.x, s.pose.y))
    assert 0.5 < score <= 1.0


@pytest.mark.parametrize("dx, dy, dyaw_deg", [(3.0, -2.0, 4.0), (-5.0, 4.0, -7.0)])
def test_reference_refines_back_to_the_truth_from_a_shifted_turned_pose(clean_set, dx, dy, dyaw_deg):
    # x, y and the heading's sign each move the start a different way: a swapped axis or a flipped y
    # would refine away from the truth
    ref = load_eval("reference_pipeline")
    s = clean_set.samples[1]
    window, _ = clean_set.load_window(s)
    start = Pose2D(s.pose.x + dx, s.pose.y + dy, s.pose.yaw + math.radians(dyaw_deg))
    pose, score = ref.refine_locally(clean_set.load_query(s), window, start)
    assert pose.distance(s.pose) < 0.15  # 0.05 m here; a parabola of the wrong sign lands 0.2-0.4 m off
    assert math.degrees(abs(pose.yaw_error(s.pose))) < 0.5  # the last level's step; the 1 m level ends 0.5-1 deg off
    assert score > 0.8


def test_reference_refines_from_a_start_beyond_the_window_edge(clean_set):
    # a start past the north-west corner: the local search's crop is cut to the window and clamped inside it
    # (an unclamped slice there starts below 0 and wraps round)
    ref = load_eval("reference_pipeline")
    s = clean_set.samples[0]
    window, _ = clean_set.load_window(s)
    x0, _, _, y1 = window.frame.bounds
    start = Pose2D(x0 - 3.0, y1 + 3.0, s.pose.yaw)
    pose, score = ref.refine_locally(clean_set.load_query(s), window, start)
    # on each axis: the two levels' reach (8 + 1.5 m), the clamp's shift inward by the 3 m overhang and its
    # rounding, and the sub-pixel step
    for got, began in ((pose.x, start.x), (pose.y, start.y)):
        assert math.isfinite(got) and abs(got - began) <= 8.0 + 1.5 + 3.0 + 0.5 + 0.5
    assert -1.0 <= score <= 1.0


def test_reference_template_keeps_a_thin_marking_at_every_heading():
    # a 0.5 m divider point-sampled at 4 m shows at some headings and vanishes at others; block-averaged
    # first, it is in the template at every heading
    import numpy as np

    from bevclassic.geometry import EgoFrame
    from bevclassic.raster import BEVRaster

    ref = load_eval("reference_pipeline")
    classes = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")
    layers = np.zeros((6, 200, 200), np.float32)
    layers[0, :, 80:120] = 1.0
    layers[5, :, 103] = 1.0  # one pixel wide, 1.5 m beside the vehicle (point-sampled: gone at 4 of 36 headings)
    q = ref._Query(BEVRaster(layers, classes, EgoFrame((200, 200), 0.5), np.ones((200, 200), bool)))
    size = ref._size(q.query, 4.0)
    seen = [ref._template(q, math.radians(d), 4.0, size)[1] is not None for d in range(0, 360, 10)]
    assert all(seen)


def _integrity_metrics(n: int, n_ok: int) -> dict:
    it = {"n_with_p": n, "ece": 0.0, "brier": 0.0, "sure_and_wrong": 0, "with_hypotheses": 0,
          "misses_in_hypotheses": 0, "at": {t: {"coverage": 0.0, "precision": None} for t in ("0.5", "0.9", "0.99")}}
    return {"splits": {"overall": {"n": n, "n_ok": n_ok, "integrity": it}, "day": {}, "night": {}, "rain": {}}}


def test_report_says_how_many_declined_samples_its_integrity_counts():
    # an all-declined run scores ECE 0.000 (every p_2m 0, every sample wrong): the report says why
    from bevclassic.report import _integrity_lines

    text = "\n".join(_integrity_lines(_integrity_metrics(12, 0)))
    assert "12 of 12 samples have no pose (declined" in text
    text = "\n".join(_integrity_lines(_integrity_metrics(12, 9)))
    assert "3 of 12 samples have no pose (declined" in text
    assert "no pose" not in "\n".join(_integrity_lines(_integrity_metrics(12, 12)))


def test_compare_notes_say_when_a_runs_p_2m_covers_only_some_samples():
    # probe24: a run of 12 lines, 6 with p_2m, showed ECE over 6 and coverage over 12 beside full runs, unsaid
    from bevclassic.report import compare_notes

    def run(n_with_p):
        return {"splits": {"overall": {"n": 12, "integrity": {"n_with_p": n_with_p}}}}

    notes = compare_notes([("full", run(12), {"dataset": "d"}), ("mix", run(6), {"dataset": "d"})])
    assert [n for n in notes if "only some" in n] == [
        "only some scored samples carry a p_2m in mix (6 of 12): its ECE is over those, its coverage over all of them"]
    assert not [n for n in compare_notes([("a", run(12), {"dataset": "d"}), ("b", run(12), {"dataset": "d"})])
                if "only some" in n]


def test_eval_rebuilds_a_cached_map_index_whose_bytes_changed_on_disk(tmp_path):
    # probe24 left it: `bevclassic index` checked the CRCs, a Localizer memory-mapped the changed bytes unseen
    from test_probe24 import flip_index_bytes

    from bevclassic.cli import main as cli_main
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "3", "--level", "clean",
                     "--town-size", "600", "-q"]) == 0
    ds = Dataset(tmp_path / "d")
    s = ds.samples[0]
    clean = Localizer(resolve("fast")[1]).localize_sample(ds, s)
    (npz,) = (tmp_path / "d" / ".cache" / "index").glob("*.npz")
    good = flip_index_bytes(npz, 4096)  # the middle of the finest level's array
    loc = Localizer(resolve("fast")[1])
    again = loc.localize_sample(ds, s)
    assert loc._cache.maps.last == "built"  # was "loaded"
    assert npz.read_bytes() == good
    assert (again.pose.x, again.pose.y, again.pose.yaw) == (clean.pose.x, clean.pose.y, clean.pose.yaw)
