"""Session 23, probe23: a demanding user's findings, each with the test that failed before its fix."""
from __future__ import annotations

import json

import pytest

from bevclassic.builders import build_from_map
from bevclassic.cli import main as cli_main
from bevclassic.dataset import Dataset, validate_dataset
from bevclassic.vector import VectorMap, make_area


def _strip() -> VectorMap:
    """A 610 m east-west road: its map (grown to the 500 m window) is 610 m x 500 m, no whole 50 m cells."""
    feats = [make_area([(0, 240), (610, 240), (610, 260), (0, 260)], id="ew", cls="drivable_area"),
             make_area([(300, 0), (312, 0), (312, 500), (300, 500)], id="ns", cls="drivable_area")]
    return VectorMap(tuple(feats), source="strip.json")


def test_from_map_whole_map_dataset_is_valid_with_the_windowed_poses_and_queries(tmp_path):
    # the README's city-scale recipe (drop each window, "cell_m": 50) on a `dataset from-map` dataset: its
    # shared map was cut to the vector map's extent (Helsinki: 1047 m x 1687 m), which no 50 m cells tile, so
    # validate refused every sample ("edge 1687 m is not a whole multiple of cell_m 50 m")
    vm = _strip()
    build_from_map(vm, tmp_path / "win", samples=6, level="noisy", seed=3, frames=2)
    build_from_map(vm, tmp_path / "whole", samples=6, level="noisy", seed=3, frames=2, cell_m=50)
    ds, errors, _ = validate_dataset(tmp_path / "whole")
    assert errors == []
    assert ds.header.cell_m == 50 and all(s.window is None for s in ds)
    x0, y0, x1, y1 = json.loads((tmp_path / "whole" / "maps" / "strip.json").read_text())["bounds"]
    assert [v % 50 for v in (x0, y0, x1, y1)] == [0, 0, 0, 0] and x1 - x0 >= 610
    win = Dataset(tmp_path / "win")
    for a, b in zip(win, ds):  # the same protocol draw: a paired window-vs-whole-map comparison
        assert a.pose == b.pose and a.history == b.history
        qa, qb = win.load_query(a), ds.load_query(b)
        assert (qa.layers == qb.layers).all() and (qa.valid == qb.valid).all()


@pytest.mark.parametrize("extra, words", [(["--cell-m", "0.3"], "not a whole number of 0.5 m pixels"),
                                          (["--cell-m", "50", "--map-mode", "per-sample"], "one shared map"),
                                          (["--cell-m", "nan"], "positive number")])
def test_from_map_cli_refuses_a_cell_edge_that_cannot_tile_before_reading_the_map(tmp_path, capsys, extra, words):
    rc = cli_main(["dataset", "from-map", str(tmp_path / "not-read.json"), "--samples", "2",
                   "--out", str(tmp_path / "d")] + extra)
    err = capsys.readouterr().err
    assert rc == 2 and "--cell-m" in err and words in err and "not-read" not in err
    assert not (tmp_path / "d").exists()


def test_eval_compare_says_a_split_that_holds_no_sample(tmp_path, capsys):
    # `eval-compare RUN --split night` of day-only runs printed a row of dashes (n 0) without a word, read as a
    # run that failed the split
    from bevclassic.cli import main

    main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "--seed", "3", "--level", "clean"])
    assert main(["eval", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "-q",
                 "--set", "retriever.options.place_search_min_km2=-1"]) == 0
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    empty = [s for s in ("night", "rain") if metrics["splits"][s]["n"] == 0]
    assert empty, metrics["splits"]
    capsys.readouterr()
    assert main(["eval-compare", str(tmp_path / "r"), "--split", empty[0]]) == 0
    out, err = capsys.readouterr()
    assert "| 0 |" in out and f"the {empty[0]} split of r holds no sample" in err
    assert main(["eval-compare", str(tmp_path / "r"), "--split", "overall"]) == 0
    assert "holds no sample" not in capsys.readouterr().err


def _feature_collection(tmp_path, name, feats):
    p = tmp_path / name
    p.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    return p


_ROAD = {"type": "Polygon", "coordinates": [[[0, 0], [600, 0], [600, 20], [0, 20], [0, 0]]]}


def test_geojson_feature_without_its_class_property_says_what_a_cli_user_can_do(tmp_path, capsys):
    # "no 'layer' property and no default class (pass default_class)": an API argument that `map info`,
    # `map render` and `dataset from-map` lack, and not a word of the property the feature does have
    p = _feature_collection(tmp_path, "roads.geojson",
                            [{"type": "Feature", "geometry": _ROAD, "properties": {"class": "drivable_area"}}])
    assert cli_main(["map", "info", str(p)]) == 1
    err = capsys.readouterr().err
    assert "features[0].properties" in err and "no 'layer' property" in err and "drivable_area" in err
    assert "it has 'class'" in err and "roads_drivable_area.json" in err and "(pass default_class)" not in err


def test_geojson_unlocated_feature_is_skipped_not_a_refused_file(tmp_path, capsys):
    # RFC 7946 3.2: a Feature's geometry may be null (unlocated); one such row refused the whole map
    from bevclassic.vector import read_vector_map

    p = _feature_collection(tmp_path, "town.geojson",
                            [{"type": "Feature", "geometry": None, "properties": {"layer": "walkway"}},
                             {"type": "Feature", "geometry": _ROAD, "properties": {"layer": "drivable_area"}}])
    vm = read_vector_map(p)
    assert [f.cls for f in vm.features] == ["drivable_area"] and vm.bounds == (0.0, 0.0, 600.0, 20.0)
    assert any("null geometry" in n for n in vm.notes)
    assert cli_main(["map", "info", str(p)]) == 0
    assert "skipped 1 feature(s) of 'null geometry" in capsys.readouterr().out
    # a Feature without a geometry member is still malformed
    q = _feature_collection(tmp_path, "bad.geojson", [{"type": "Feature", "properties": {"layer": "walkway"}}])
    assert cli_main(["map", "info", str(q)]) == 1
    assert "features[0].geometry" in capsys.readouterr().err


def test_localize_of_a_sample_without_a_pose_says_so_not_truth_cell_none(tmp_path, capsys):
    from bevclassic.cli import main

    main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "3", "--level", "clean"])
    rows = (tmp_path / "d" / "samples.jsonl").read_text().splitlines()
    row = json.loads(rows[0])
    sid = row["id"]
    row.pop("pose")
    (tmp_path / "d" / "samples.jsonl").write_text(json.dumps(row) + "\n")
    capsys.readouterr()
    assert main(["localize", str(tmp_path / "d"), "--id", sid, "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "None" not in out and "the sample has no true pose" in out
    assert json.loads((tmp_path / "b" / "bundle.json").read_text())["true_cell"] is None


def test_validate_summary_of_a_whole_map_dataset_does_not_speak_of_its_windows(tmp_path, capsys):
    build_from_map(_strip(), tmp_path / "whole", samples=2, seed=3, cell_m=50)
    capsys.readouterr()
    assert cli_main(["validate", str(tmp_path / "whole")]) == 0
    grid = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("grid"))
    assert "cells of 50 m" in grid and "whole map a sample without a window searches" in grid


def test_localize_with_a_segmenter_the_sample_cannot_feed_names_file_line_and_key(tmp_path, capsys):
    # `localize DATASET --id ID --preset lidar` of a sample without sensors: "error: key 'sensors.lidar': the
    # 'lidar' segmenter needs sensors.lidar (a path)", naming no file, line or sample; eval named all three
    from bevclassic.cli import main

    main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "--seed", "3", "--level", "clean"])
    sid = json.loads((tmp_path / "d" / "samples.jsonl").read_text().splitlines()[1])["id"]
    capsys.readouterr()
    assert main(["localize", str(tmp_path / "d"), "--id", sid, "--out", str(tmp_path / "b"), "--preset", "lidar"]) == 1
    err = capsys.readouterr().err
    assert "samples.jsonl:2, key 'sensors'" in err and repr(sid) in err and "nothing was localized" in err


def test_readme_states_the_place_search_default_the_code_has():
    # the README said "from 4 km2 that is the place search" and "(default from 4 km2)", and that the exhaustive
    # search was the default up to there: the default is 1 km2 since session 20 (a 1.8 km2 Helsinki whole map is
    # place-searched)
    import re
    from pathlib import Path

    from bevclassic.retrieval.pyramid import PyramidRetriever

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    default = PyramidRetriever.Config().place_search_min_km2
    stated = [float(v) for v in re.findall(r"from (\d+(?:\.\d+)?) km2 \(`place_search_min_km2`\)|default from "
                                            r"(\d+(?:\.\d+)?) km2|place_search_min_km2` \(default (\d+(?:\.\d+)?)\)",
                                            text) for v in v if v]
    assert len(stated) >= 3 and set(stated) == {default}, stated
    assert "the default there, the exhaustive" not in text


def test_readme_states_the_corridor_numbers_of_fast_the_aligner_has():
    # "turned round also 4 m either side" beside a corridor_turn_across_m of 6 m (8d65914)
    import re
    from pathlib import Path

    from bevclassic.alignment.correlation import CorrelationAligner

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    c = CorrelationAligner.Config()
    para = text[text.index("`fast` aligns on the top cell"):]
    para = para[:para.index("\n\n")]
    assert f"more than `seed_margin` {c.seed_margin:g}" in para
    assert f"at 0.5 m, {c.corridor_reach_m:g} m either way" in para
    across = re.search(r"turned round also (\d+(?:\.\d+)?) m either side", para)
    assert across and float(across.group(1)) == c.corridor_turn_across_m
    assert f"scoring {c.corridor_margin:g} higher" in para


def test_readme_pipeline_names_every_builtin_stage():
    # the README's pipeline listed the aligners correlation, ecc, orb, sift (not akaze, which `plugins` lists)
    # and the segmenters without auto, the default preset's
    from pathlib import Path

    from bevclassic.registry import available, get

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## The pipeline"):text.index("## Conventions")]
    for kind, bullet in (("segmenter", "**segment**"), ("retriever", "**retrieve**"), ("aligner", "**align**")):
        part = section[section.index(bullet):]
        part = part[:part.index("\n- ") if "\n- " in part else part.index("\n\n")]
        missing = [n for n in available(kind) if get(kind, n).source == "builtin" and f"`{n}`" not in part]
        assert not missing, (kind, missing)


def test_nuscenes_history_with_no_gt_query_is_refused_not_dropped(tmp_path, capsys):
    # `dataset nuscenes --no-gt-query --history 2` wrote samples without history, without a word: the history
    # frames are ground-truth query rasters, which --no-gt-query turns off
    from tests.test_builders import write_nuscenes_fixture

    write_nuscenes_fixture(tmp_path / "nus")
    base = ["dataset", "nuscenes", "--dataroot", str(tmp_path / "nus"), "--split", "val"]
    assert cli_main(base + ["--no-gt-query", "--history", "2", "--out", str(tmp_path / "a")]) == 2
    assert "--history 2" in capsys.readouterr().err and not (tmp_path / "a").exists()
    assert cli_main(base + ["--no-gt-query", "--out", str(tmp_path / "b")]) == 0  # the default: no history asked
    assert all(not s.history and s.query is None for s in Dataset(tmp_path / "b"))
    assert cli_main(base + ["--out", str(tmp_path / "c")]) == 0  # with queries the default is still 2 frames
    assert max(len(s.history) for s in Dataset(tmp_path / "c")) == 2


def test_a_builder_or_reader_error_names_the_subcommand_as_the_command_own_errors_do(tmp_path, capsys):
    # "bevclassic dataset: error: ... tables folder not found" beside "bevclassic dataset nuscenes: error: ..." of
    # the same command; "bevclassic map: error:" of `map info`
    assert cli_main(["dataset", "nuscenes", "--dataroot", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 1
    assert capsys.readouterr().err.startswith("bevclassic dataset nuscenes: error: ")
    assert cli_main(["map", "info", str(tmp_path / "none.geojson")]) == 1
    assert capsys.readouterr().err.startswith("bevclassic map info: error: ")


def test_eval_of_samples_without_a_true_pose_draws_no_empty_error_plots(tmp_path, capsys):
    # field data without ground truth: error_cdf.png "(n=0)", error_hist.png and robustness.png were empty axes,
    # listed in report.md as the run's pictures
    from bevclassic.cli import main

    main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "--seed", "3", "--level", "clean"])
    rows = [json.loads(x) for x in (tmp_path / "d" / "samples.jsonl").read_text().splitlines()]
    for row in rows:
        row.pop("pose")
    (tmp_path / "d" / "samples.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["eval", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "-q"]) == 0
    for name in ("error_cdf.png", "error_hist.png", "robustness.png"):
        assert not (tmp_path / "r" / name).exists(), name
        assert name not in (tmp_path / "r" / "report.md").read_text()
    assert len((tmp_path / "r" / "predictions.jsonl").read_text().splitlines()) == 2


def test_geojson_metres_note_spells_the_crs_member_a_cli_user_can_add(tmp_path, capsys):
    # "a file in degrees needs a crs member or wgs84=True": wgs84= is an API argument; the note now spells the
    # member, and a file given that member is read as degrees
    p = _feature_collection(tmp_path, "m.geojson", [{"type": "Feature", "geometry": _ROAD,
                                                     "properties": {"layer": "drivable_area"}}])
    assert cli_main(["map", "info", str(p)]) == 0
    note = next(x for x in capsys.readouterr().out.splitlines() if "read as metres" in x)
    member = note[note.index('"crs": ') + len('"crs": '):note.index("}}") + 2]
    lonlat = [[[24.94, 60.17], [24.95, 60.17], [24.95, 60.171], [24.94, 60.171], [24.94, 60.17]]]
    q = tmp_path / "deg.geojson"
    q.write_text(json.dumps({"type": "FeatureCollection", "crs": json.loads(member), "features": [
        {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": lonlat},
         "properties": {"layer": "drivable_area"}}]}))
    assert cli_main(["map", "info", str(q)]) == 0
    assert "crs EPSG:4326: coordinates read as longitude/latitude degrees" in capsys.readouterr().out
