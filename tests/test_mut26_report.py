"""report.md and the eval-compare table from hand-made metrics (mut26's audit): every number in its own column,
distinct values so that a swapped column shows, the notes of compare_notes at their boundaries."""
from __future__ import annotations

import pytest

from bevclassic import report as R


def _split(n=10, base=0.0, integrity=None):
    s = {"n": n, "n_ok": n - 2, "top1x1": 0.11 + base, "top3x3": 0.33 + base, "median_error_m": 1.25,
         "median_yaw_error_deg": 0.5,
         "recall_m": {"1": 0.21 + base, "2": 0.22 + base, "5": 0.25 + base, "10": 0.30 + base},
         "scaled_recall_m": {"1": 0.61 + base, "2": 0.62 + base, "5": 0.65 + base, "10": 0.7 + base},
         "heading_recall_deg": {"1": 0.41 + base, "3": 0.43 + base, "5": 0.45 + base}}
    if integrity:
        s["integrity"] = integrity
    return s


def _metrics(**kw):
    m = {"n_samples": 10, "n_predicted": 10, "thresholds": {"scale": 200 / 30},
         "splits": {"overall": _split(), "day": _split(6, 0.01), "night": _split(0), "rain": _split(4, 0.02)}}
    m.update(kw)
    return m


CONFIG = {"segmenter": {"name": "s"}, "retriever": {"name": "r"}, "aligner": {"name": "a"}, "frames": 3, "top_k": 2}


def _render(m, **kw):
    return R.render_report(m, config=kw.pop("config", CONFIG), label="fast", dataset="d", **kw)


def _row(text, start):
    return next(line for line in text.splitlines() if line.startswith(start))


def test_cells_by_hand():
    assert R.pct(0.4567) == "45.7%" and R.pct(float("nan")) == "-" and R.pct(None) == "-"
    assert R.md_cell("a |\nb") == "a \\| b"
    assert R.number_text(-2e9, " m") == "-2e+09 m" and R.number_text(1.234) == "1.23"


def test_report_tables_put_each_number_in_its_column():
    t = _render(_metrics())
    assert _row(t, "| top-1x1 |").split("|")[2].strip() == "11.0%"
    assert _row(t, "| top-3x3 |").split("|")[2].strip() == "33.0%"
    assert [c.strip() for c in _row(t, "| 2 |").split("|")[1:6]] == ["2", "22.0%", "52-54%", "13.3", "62.0%"]
    day = [c.strip() for c in _row(t, "| day |").split("|")[1:-1]]
    assert day == ["day", "6", "12.0%", "34.0%", "22.0%", "23.0%", "26.0%", "31.0%", "46.0%", "1.25 m"]
    assert _row(t, "| night |") == "| night | 0 | - | - | - | - | - | - | - | - |"
    assert "frames 3," in t  # no frames_used: nothing said


def test_report_frames_used_and_whole_map():
    t = _render(_metrics(frames_used={"1": 1, "3": 9}))
    assert "frames 3 (used: 1 frame x 1 sample, 3 frames x 9 samples)" in t
    assert "(used:" not in _render(_metrics(frames_used={"3": 10}))
    assert "All samples named no window" in _render(_metrics(n_whole_map=10))
    assert "4 of the 10 samples named no window" in _render(_metrics(n_whole_map=4))


def test_report_failures_ranked_and_cut():
    fails = {f"reason {i:02d}": i + 1 for i in range(25)}  # counts 1..25
    t = _render(_metrics(failures=fails))
    rows = [line for line in t.splitlines() if line.startswith("| reason ") and line != "| reason | samples |"]
    assert len(rows) == R.REASON_ROWS and rows[0] == "| reason 24 | 25 |" and rows[-1] == "| reason 05 | 6 |"
    assert "| ... 5 other reasons (metrics.json failures) | 15 |" in t  # 1 + 2 + 3 + 4 + 5


def test_report_diagnosis_shares_and_fine_losses():
    d = {"n": 20, "found": 10, "outside": 1, "declined": 3, "coarse": 2, "fine": 4,
         "fine_losses": {"failed": 3, "pruned": 1, "level0": 0}}
    t = _render(_metrics(diagnosis=d))
    assert "| found (within 2 m) | 10 | 50.0% |" in t and "| - failed | 3 | 15.0% |" in t
    assert "| - level0 |" not in t


def _integrity(n_with_p=10):
    at = {t: {"coverage": 0.5, "precision": 0.8} for t in ("0.5", "0.9", "0.99")}
    return {"n_with_p": n_with_p, "ece": 0.0123, "brier": 0.1, "at": at, "sure_and_wrong": 1,
            "with_hypotheses": 3, "misses_in_hypotheses": 1}


def test_report_integrity_counts_the_declined():
    m = _metrics()
    m["splits"]["overall"] = _split(integrity=_integrity())
    t = _render(m)
    assert "2 of 10 samples have no pose" in t
    m["splits"]["overall"]["n_ok"] = 10
    assert "have no pose" not in _render(m)


def test_grid_words():
    assert R.grid_text({"grid_cells": 10, "cell_edge_m": [50.0, 50.0]}) == "10 x 10 cells of 50 m (grid_cells)"
    assert R.grid_text({"grid_cells": 10, "cell_edge_m": [20.0, 30.0]}) == "10 x 10 cells of 20-30 m (grid_cells)"
    assert R.run_grid({"grid": {"cell_m": 100.0}}, None) == {"cell_m": 100.0, "cell_edge_m": [100.0, 100.0]}


def test_run_grid_keeps_a_recorded_grid_of_another_dataset(tmp_path, monkeypatch):
    class _DS:
        def __init__(self, root):
            pass

        def grid_record(self):
            return {"grid_cells": 8, "cell_edge_m": [62.5, 62.5]}

    import bevclassic.dataset as dsm

    monkeypatch.setattr(dsm, "Dataset", _DS)
    assert R.run_grid({"grid": {"grid_cells": 10}}, str(tmp_path)) == {"grid_cells": 10}
    assert R.run_grid({"grid": {"grid_cells": 8}}, str(tmp_path))["cell_edge_m"] == [62.5, 62.5]


def _run(name, m=None, **rec):
    return (name, m or _metrics(), {"dataset": "d", "localizer": {"frames": 3}, "preset": "fast", **rec})


def test_compare_table_columns_by_hand():
    m = _metrics(timing={"mean_cpu_ms": 100.0, "split_mean_cpu_ms": {"day": 80.0}}, frames_used={"1": 2, "2": 8})
    t = R.compare_table([_run("a", m)], split="day")
    cells = [c.strip() for c in t.splitlines()[2].split("|")[1:-1]]
    assert cells == ["a", "fast", "3 (used <= 2)", "6", "12.0%", "34.0%", "22.0%", "23.0%", "26.0%", "31.0%",
                     "62.0%", "63.0%", "42.0%", "44.0%", "46.0%", "1.25 m", "80"]
    assert R.compare_table([_run("a", m)], split="rain").splitlines()[2].split("|")[-2].strip() == "100"
    assert R.overall_cpu_only(m, "rain") and not R.overall_cpu_only(m, "day") and not R.overall_cpu_only(m, "overall")
    m3 = _metrics(frames_used={"3": 10})
    assert R.compare_table([_run("a", m3)]).splitlines()[2].split("|")[3].strip() == "3"


def test_compare_table_integrity_columns_when_any_run_has_them():
    with_p = _metrics()
    with_p["splits"]["overall"] = _split(integrity=_integrity())
    t = R.compare_table([_run("a", with_p), _run("b")])
    assert "ECE" in t.splitlines()[0]
    assert t.splitlines()[2].endswith("| 0.012 | 50.0% | 80.0% | 1 |") and t.splitlines()[3].endswith(
        "| - | - | - | - |")


def test_index_build_note_thresholds():
    assert R.index_build_ms({"timing": {"mean_cpu_ms": 100.0, "stage_mean_ms": {"index": 10.0}}}) is None
    assert R.index_build_ms({"timing": {"mean_cpu_ms": 100.0, "stage_mean_ms": {"index": 20.0}}}) == 20.0
    assert R.index_build_ms({"timing": {"mean_cpu_ms": 1000.0, "stage_mean_ms": {"index": 40.0}}}) is None


def test_compare_notes_at_their_boundaries():
    assert R.compare_notes([_run("a"), _run("b")]) == []
    two = R.compare_notes([_run("a"), _run("b", dataset="e")])
    assert len(two) == 1 and "different datasets" in two[0]
    # the same count of samples, one scored and one unscored more: they cover different samples
    more = _metrics(n_unscored=2)
    notes = R.compare_notes([_run("a"), _run("b", more)])
    assert any("cover different samples" in n for n in notes)
    # a --limit at the dataset's size covers the same samples as no limit
    assert R.compare_notes([_run("a"), _run("b", limit=10)]) == []
    part = _metrics()
    part["splits"]["overall"] = _split(integrity=_integrity(4))
    assert any("only some scored samples carry a p_2m in b (4 of 10)" in n
               for n in R.compare_notes([_run("a"), _run("b", part)]))
    full = _metrics()
    full["splits"]["overall"] = _split(integrity=_integrity(10))
    assert R.compare_notes([_run("a"), _run("b", full)]) == []


@pytest.mark.parametrize("n", [3])
def test_three_datasets_are_named(n):
    runs = [_run(f"r{i}", dataset=f"d{i}") for i in range(n)]
    assert "d0" in R.compare_notes(runs)[0] and "d2" in R.compare_notes(runs)[0]
