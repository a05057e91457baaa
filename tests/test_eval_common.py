"""eval/_common.py: the benchmarks' table writer, sample recipe, pool and header."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from _eval_modules import load_eval

REPO = Path(__file__).resolve().parents[1]

C = load_eval("_common")


# --- table writer ---------------------------------------------------------------------------
def test_markdown_table_exact():
    cols = [C.Column("name", "name"), C.Column("n", "n", align="right"), C.Column("R@1m", "r1", C.pct),
            C.Column("med m", "med", ".2f"), C.Column("ms", lambda r: r["ms"], ".0f", "left"), "free"]
    rows = [{"name": "a", "n": 3, "r1": 0.4567, "med": 1.234, "ms": 12.6, 5: 0.5},
            {"name": "b|c", "n": 0, "r1": None, "med": float("nan"), "ms": 7.4, 5: "text"}]
    assert C.markdown_table(cols, rows) == [
        "| name | n | R@1m | med m | ms | free |",
        "|---|---:|---|---|:---|---|",
        "| a | 3 | 45.7 | 1.23 | 13 | 0.50 |",
        "| b\\|c | 0 | - | - | 7 | text |",
    ]


def test_markdown_table_sequence_rows_and_text_cells():
    lines = C.markdown_table([C.Column("x"), C.Column("y", fmt=".1f")], [(1, 2.25), ("carried", "12.3 (old)")])
    assert lines[2:] == ["| 1 | 2.2 |", "| carried | 12.3 (old) |"]


def test_number_formats():
    assert C.pct(0.12345) == "12.3" and C.pct(0.5, 0, " %") == "50 %" and C.pct(1.0, 2, "%") == "100.00%"
    assert C.pct(None) == C.pct(float("nan")) == C.num(np.float64("nan")) == "-"
    assert C.num(3.14159) == "3.14" and C.num(2.0, 1, " m") == "2.0 m"
    with pytest.raises(ValueError):
        C.Column("x", align="centre")


def test_iou_counts():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True          # 8 px
    b[1:3] = True         # 8 px, 4 shared
    assert C.iou_counts(a, b) == (4, 12)
    region = np.zeros((4, 4), bool)
    region[:, :2] = True
    assert C.iou_counts(a, b, region) == (2, 6)
    assert C.iou_counts(a & False, b & False) == (0, 0)


# --- sample recipe --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def town():
    from bevclassic.synth import make_town

    return make_town(5, size_m=600.0)


def _same(s, t) -> bool:
    return (s.pose.x, s.pose.y, s.pose.yaw) == (t.pose.x, t.pose.y, t.pose.yaw) and s.window.bounds == t.window.bounds


def test_recipe_same_streams_same_sample(town):
    a = C.make_sample(town, C.Streams.keyed(5, 3), ("noisy",))
    b = C.make_sample(town, C.Streams.keyed(5, 3), ("noisy",))
    assert _same(a, b)
    assert np.array_equal(a.queries["noisy"].layers, b.queries["noisy"].layers)
    x0, y0, x1, y1 = a.window.bounds
    assert x1 - x0 == 500.0 and y1 - y0 == 500.0 and x0 <= a.pose.x <= x1 and y0 <= a.pose.y <= y1
    assert tuple(a.window.crop.frame.bounds) == a.window.bounds
    r, c = a.true_cell
    assert 0 <= r < 10 and 0 <= c < 10


def test_recipe_other_stream_other_draw(town):
    base = C.make_sample(town, C.Streams.keyed(5, 3), ("noisy",))
    other_sample = C.make_sample(town, C.Streams.keyed(5, 4), ("noisy",))
    assert (other_sample.pose.x, other_sample.pose.y) != (base.pose.x, base.pose.y)
    # another corruption stream: same pose and window, another corrupted query
    other_noise = C.make_sample(town, C.Streams.keyed(5, 3, corrupt=2), ("noisy",))
    assert _same(base, other_noise)
    assert np.array_equal(base.truth.layers, other_noise.truth.layers)
    assert not np.array_equal(base.queries["noisy"].layers, other_noise.queries["noisy"].layers)
    # another window stream: same pose, another window
    other_window = C.make_sample(town, C.Streams.keyed(5, 3, window=7), ())
    assert (other_window.pose.x, other_window.pose.y) == (base.pose.x, base.pose.y)
    assert other_window.window.bounds != base.window.bounds


def test_recipe_per_level_streams(town):
    s = C.make_sample(town, C.Streams.keyed(5, 0, corrupt={"noisy": 2, "hard": 3}), ("noisy", "hard"))
    assert set(s.queries) == {"noisy", "hard"}
    with pytest.raises(ValueError, match="no corruption stream"):
        C.make_sample(town, C.Streams.keyed(5, 0, corrupt={"noisy": 2}), ("hard",))


def test_recipe_matches_the_synthetic_dataset_writer(town, tmp_path):
    """Streams.keyed(seed, i) (pose then window from stream 0) is sample i of write_dataset."""
    from bevclassic.dataset import Dataset
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "ds", seed=9, samples=3, level="clean", town=town)
    ds = Dataset(tmp_path / "ds")
    for i, sample in enumerate(ds.samples):
        s = C.make_sample(town, C.Streams.keyed(9, i), ())
        assert (s.pose.x, s.pose.y, s.pose.yaw) == pytest.approx((sample.pose.x, sample.pose.y, sample.pose.yaw),
                                                                 abs=1e-6)
        assert ds.load_window(sample)[1].cell_of(sample.pose.xy) == s.true_cell


def test_shared_stream_draws_in_call_order(town):
    from bevclassic.synth import sample_drive_pose
    from bevclassic.synth.search_window import perturbed_window

    rng = np.random.default_rng(42)
    p1 = sample_drive_pose(town, rng)
    w1 = perturbed_window(p1.xy, rng, map_bounds=town.bounds)
    p2 = sample_drive_pose(town, rng)
    st = C.Streams.shared(np.random.default_rng(42))
    q1 = C.draw_pose(town, st.pose)
    v1 = C.draw_window(town, q1, st.window)
    q2 = C.draw_pose(town, st.pose)
    assert (q1.x, q1.y, q2.x, q2.y) == (p1.x, p1.y, p2.x, p2.y) and v1.bounds == w1


# --- pool -----------------------------------------------------------------------------------
def test_pool_map_order_and_errors(monkeypatch):
    # the workers import _common by name, as a benchmark's workers do from the script's folder
    monkeypatch.syspath_prepend(str(REPO / "eval"))
    assert list(C.pool_map(abs, [-3, 2, -1, 0, -7], 2)) == [3, 2, 1, 0, 7]
    assert list(C.pool_map(abs, [-3, 2], 1)) == [3, 2]
    with pytest.raises(ValueError, match="invalid literal"):
        list(C.pool_map(int, ["1", "x", "2"], 2))
    with pytest.raises(ValueError, match="positive"):
        C.pool_map(abs, [1], 0)


# --- header ---------------------------------------------------------------------------------
def test_header_contents():
    import bevclassic

    lines = C.header("A title", str(REPO / "eval" / "bench_x.py"), ["--n", "3", "--set", "a b"])
    assert lines[0] == "# A title"
    assert "PYTHONPATH=. python eval/bench_x.py --n 3 --set 'a b'" in lines
    code = next(ln for ln in lines if ln.startswith("Code: "))
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
    if head.returncode == 0:
        assert f"commit {head.stdout.strip()}" in code
    assert f"bevclassic {bevclassic.__version__}" in code and "numpy " in code
    assert re.search(r"run \d{4}-\d\d-\d\d \d\d:\d\d UTC\.$", code)


def test_bench_speed_output_changes_count_a_score_that_turned_finite():
    bench = load_eval("bench_speed")
    rec = {"cells": [0.5, -np.inf, 0.2], "margin": 0.1, "p_2m": 0.9, "confidence": 0.4, "level0": 0.6}
    same = {**rec, "id": "a"}
    moved = {**rec, "id": "b", "cells": [0.5, 0.3, 0.2005], "level0": 0.61}
    before = {"a": {**rec, "id": "a"}, "b": {**rec, "id": "b"}}
    (line,) = bench._output_changes(before, [same, moved])
    # the cell that became finite is a change, not 0; the level-0 score moved in one sample of two
    assert "cell score inf" in line and "margin 0," in line and "more than 1e-3 in 1," in line
    (line,) = bench._output_changes(before, [same, {**moved, "cells": [0.5, -np.inf, 0.2005]}])
    assert "cell score 0.0005" in line


def test_city_variants_refuses_a_name_given_twice():
    """eval/city_variants.py: `base:main` beside `main` was silently one variant (the later replaced
    the earlier in the name -> options map), so a code change ran against itself; now the second
    name is refused before any town is built or any revision exported."""
    import pytest

    from _eval_modules import load_eval

    cv = load_eval("city_variants")
    with pytest.raises(SystemExit, match="given twice"):
        cv.main(["--base", "HEAD", "--report", "/nonexistent:1", "--variants", "main={}", "base:main={}"])
    with pytest.raises(SystemExit, match="given twice"):
        cv.main(["--report", "/nonexistent:1", "--variants", "w={}", 'w={"place_search_min_km2": -1}'])
