"""Session 14's probe (eval/results/probe14_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file / line / key, or the right files)."""
from __future__ import annotations

import json
import re

import pytest

from bevclassic.cli import main
from test_pipeline import make_planted_dataset
from test_runs import PLANTED_SET


def _planted(tmp_path, n=8):
    ds = tmp_path / "ds"
    make_planted_dataset(ds, n=n, seed=3)
    return ds


# --- eval says when samples crashed -----------------------------------------------------------
def test_eval_says_how_many_samples_ended_in_an_error_and_names_the_first(tmp_path, capsys):
    ds = _planted(tmp_path)
    (ds / "queries" / "s001.png").unlink()  # that sample raises (its query file is missing)
    out = tmp_path / "run"
    assert main(["eval", str(ds), "--out", str(out), "--quiet", "--no-plots", *PLANTED_SET]) == 0
    err = capsys.readouterr().err
    line = next(i for i, t in enumerate((out / "predictions.jsonl").read_text().splitlines(), 1)
                if json.loads(t)["id"] == "s001")
    assert "1 of 8 sample(s) ended in an error, not a decline" in err
    assert f"first: s001 (predictions.jsonl:{line}): " in err and "s001.png" in err
    assert "re-tried when this command runs again" in err
    # every sample an error (a broken option or install): exit 1, so that a script does not read it as a run
    for q in (ds / "queries").glob("s*.png"):
        q.unlink()
    out2 = tmp_path / "run2"
    assert main(["eval", str(ds), "--out", str(out2), "--quiet", "--no-plots", *PLANTED_SET]) == 1
    assert "8 of 8 sample(s) ended in an error" in capsys.readouterr().err
    assert main(["eval", str(ds), "--out", str(out2), "--quiet", "--no-plots", "--json", *PLANTED_SET]) == 1


# --- plots of an earlier call do not pass for this one's -----------------------------------------
def test_a_resume_without_plots_removes_the_earlier_calls_plots_and_the_report_names_none(tmp_path):
    from bevclassic import evaluation as E
    from test_pipeline import TEST_CONFIG

    ds = _planted(tmp_path)
    out = tmp_path / "run"
    run = E.evaluate(ds, out, TEST_CONFIG, limit=2)  # plots of 2 samples
    drawn = [p.name for p in run.files if p.suffix == ".png"]
    assert "error_cdf.png" in drawn and "reliability.png" in drawn
    E.evaluate(ds, out, TEST_CONFIG, plots=False)  # all 8, no plots: the 2-sample pictures must go
    assert sorted(p.name for p in out.glob("*.png")) == []
    report = (out / "report.md").read_text()
    assert ".png" not in report
    E.evaluate(ds, out, TEST_CONFIG)  # plots again: written and named
    assert (out / "reliability.png").is_file() and "`reliability.png`" in (out / "report.md").read_text()


# --- a dataset build stopped halfway leaves no dataset that reads as finished ----------------------
def test_an_interrupted_dataset_build_leaves_no_samples_jsonl_and_says_so(tmp_path):
    import pytest

    from bevclassic.dataset import Dataset, validate_dataset
    from bevclassic.errors import DatasetError
    from bevclassic.synth import write_dataset

    root = tmp_path / "town"
    write_dataset(root, seed=31, samples=3, town_size_m=800.0)
    assert len(Dataset(root)) == 3

    def stop_after_two(_n, seen=[]):  # noqa: B006 - the count of samples written so far
        seen.append(1)
        if len(seen) == 2:
            raise KeyboardInterrupt  # Ctrl-C (or a kill) halfway through rebuilding it
    with pytest.raises(KeyboardInterrupt):
        write_dataset(root, seed=32, samples=5, town_size_m=800.0, overwrite=True,
                      progress=stop_after_two)
    # before: samples.jsonl held the 2 new samples, validated, and eval scored 2 of 5 (the old file was
    # truncated first); synth.json said 5
    assert not (root / "samples.jsonl").exists()
    with pytest.raises(DatasetError, match=r"samples\.jsonl: file not found; samples\.jsonl\.part is there: "
                                           r"the command that wrote this dataset did not finish"):
        Dataset(root)
    _, errors, _ = validate_dataset(root)
    assert errors and "did not finish" in str(errors[0])
    with pytest.raises(FileExistsError, match=r"writing did not finish \(samples\.jsonl\.part\)"):
        write_dataset(root, seed=32, samples=5, town_size_m=800.0)
    write_dataset(root, seed=32, samples=5, town_size_m=800.0, overwrite=True)
    assert len(Dataset(root)) == 5 and not (root / "samples.jsonl.part").exists()


# --- a name with '..' or absolute never writes outside the dataset ------------------------------------
def test_from_map_name_with_dot_dot_is_refused_before_anything_is_written(tmp_path, capsys):
    import pytest

    from bevclassic.dataset import DatasetWriter
    from bevclassic.geometry import Pose2D
    from bevclassic.raster import MapRaster, render_query
    from test_retrieval import toy_town

    gj = tmp_path / "sq.geojson"
    gj.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"layer": "drivable_area"},
        "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [800, 0], [800, 800], [0, 800], [0, 0]], [[10, 10], [10, 790], [790, 790], [790, 10], [10, 10]]]}}]}))
    out = tmp_path / "a" / "b" / "ds"
    # before: maps/../../../outside.png = tmp_path/a/outside.png (and its queries) written outside --out,
    # in a dataset its own validate refused ("leads outside the dataset folder")
    assert main(["dataset", "from-map", str(gj), "--samples", "1", "--out", str(out),
                 "--name", "../../../outside"]) == 2
    assert "--name '../../../outside' must name a file inside the dataset's folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["sq.geojson"]
    with DatasetWriter(tmp_path / "w") as w:
        for bad in ("x/../../y", "/abs", "a//b", "a\\b", "./a"):
            with pytest.raises(ValueError, match=r"query name .* must name a file inside the dataset's folder"):
                w.write_query(bad, None)
        with pytest.raises(ValueError, match=r"map name '\.\.' must name a file inside"):
            w.add_map("..", MapRaster.__new__(MapRaster))
        # a subfolder inside queries/ stays allowed, as before (log1/000123)
        q = render_query(toy_town(), Pose2D(200.0, 200.0, 0.0))
        rel, _ = w.write_query("log1/000123", q)
        assert rel == "queries/log1/000123.png" and (tmp_path / "w" / rel).is_file()


# --- index --out: a folder where a file is meant (and the reverse) is said before building ------
def test_index_out_folder_or_file_mismatch_is_refused_before_building(tmp_path, capsys):
    ds = _planted(tmp_path, n=2)
    png = ds / "maps" / "town.png"
    if not png.is_file():
        png = next((ds / "maps").glob("*.png"))
    folder = tmp_path / "indexes"
    folder.mkdir()
    # before: the index was built, then "error: Is a directory: .../indexes.j65ervh4.tmp"
    assert main(["index", str(png), "--out", str(folder)]) == 2
    assert f"--out {folder} is a folder; a single map's index is a file" in capsys.readouterr().err
    # before: 'idx/' (a folder meant) wrote a file named idx
    assert main(["index", str(png), "--out", str(tmp_path / "idx") + "/"]) == 2
    assert "is a folder" in capsys.readouterr().err and not (tmp_path / "idx").exists()
    afile = tmp_path / "notes.txt"
    afile.write_text("mine")
    # before: the first map's index was built, then "error: File exists: .../notes.txt"
    assert main(["index", str(ds), "--out", str(afile)]) == 2
    assert f"--out {afile} is a file; a dataset's indexes go into a folder" in capsys.readouterr().err
    assert afile.read_text() == "mine"


# --- options whose memory or time grew without limit are refused naming the key -------------------
@pytest.mark.parametrize("setting, message", [
    # before: 38 s and a 17 GB peak for one sample (a 6.7e8-value offset array)
    ("aligner.options.seed_span_deg=1e9", r"aligner\[correlation\]\.seed_span_deg: 1000000000\.0 is out of range \(allowed: in \[0, 180\]\)"),
    # before: past a minute for one sample (3.6e8 headings at level 0)
    ("aligner.options.heading_steps_deg=[1e-6,1,0.5]",
     r"heading_steps_deg\[0\] = 1e-06 sweeps 360000000 headings at level 0, more than 3600"),
    ("aligner.options.heading_steps_deg=[3,1e-4,0.5]", r"heading_steps_deg\[1\] = 0.0001 sweeps 30001 headings"),
    # a ratio too large for any int (before this check's float form: an OverflowError traceback)
    ("aligner.options.heading_steps_deg=[3,1e-320,0.5]", r"heading_steps_deg\[1\] = .* sweeps inf headings"),
    # before: past a minute for one sample
    ("aligner.options.blur_m=[1e6,0,0]", r"aligner\[correlation\]\.blur_m\[0\]: 1000000\.0 is out of range \(allowed: in \[0, 50\]\)"),
    # before: ~0.47 MB per rotation (2880: 1.5 GB, 46 s on one 800 m town sample; 1e5 would need ~47 GB)
    ("retriever.options.rotations=100000", r"retriever\[correlation\]\.rotations: 100000 is out of range \(allowed: in \[4, 720\]\)"),
])
def test_unbounded_search_options_are_refused_naming_the_key(setting, message, tmp_path, capsys):
    ds = _planted(tmp_path, n=1)
    args = ["eval", str(ds), "--out", str(tmp_path / "run"), "--set", setting]
    if setting.startswith("retriever.options.rotations"):
        args += ["--preset", "accurate"]
    assert main(args) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "run").exists()


def test_the_bounds_keep_the_sweeps_in_use():
    """The presets and the widest sweeps in use build as asked (not clamped), and one step past a bound is
    refused: the bounds sit at the sweeps in use."""
    from bevclassic.config import parse_overrides
    from bevclassic.errors import ConfigError
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    for name in ("fast", "accurate", "paper-orb", "lidar", "fusion"):
        loc = Localizer(resolve(name)[1])  # the presets pass
        assert loc.config.aligner.name == resolve(name)[1]["aligner"]["name"]
    wide = Localizer(resolve("fast", parse_overrides(["aligner.options.heading_steps_deg=[0.1,1,0.5]",
                                                      "aligner.options.seed_span_deg=180"]))[1])
    assert wide.aligner.config.heading_steps_deg == (0.1, 1.0, 0.5) and wide.aligner.config.seed_span_deg == 180.0
    fine = Localizer(resolve("accurate", parse_overrides(["retriever.options.rotations=720"]))[1])
    assert fine.retriever.config.rotations == 720
    for preset, past in (("fast", "aligner.options.seed_span_deg=180.5"),
                         ("accurate", "retriever.options.rotations=721")):
        with pytest.raises(ConfigError, match="out of range"):
            Localizer(resolve(preset, parse_overrides([past]))[1])


# --- supersample is part of what the preflight checks ------------------------------------------
def test_a_supersample_the_query_cannot_feed_stops_eval_before_any_sample(tmp_path, capsys):
    from test_dataset import _hand_made

    root = _hand_made(tmp_path / "ds")
    out = tmp_path / "run"
    # before: eval ran, every sample an error row "query resolution: 0.004 m/px is not a whole multiple
    # of 0.5 m/px (_features.py:149)", exit 0
    assert main(["eval", str(root), "--out", str(out), "--set", "retriever.options.supersample=3"]) == 1
    err = capsys.readouterr().err
    assert "samples.jsonl:1, key 'query'" in err and "at 0.5 m/px" in err
    assert "works at 1.33333 m pixels, not a whole number of query pixels" in err and "supersample" in err
    assert not (out / "predictions.jsonl").exists()
    assert main(["validate", str(root), "--set", "retriever.options.supersample=1000"]) == 1
    assert "works at 0.004 m pixels, finer than the query's 0.5 m pixels" in capsys.readouterr().err


def test_evaluate_limit_must_be_a_whole_number(tmp_path):
    from bevclassic import evaluation as E
    from bevclassic.errors import ConfigError
    from test_pipeline import TEST_CONFIG

    ds = _planted(tmp_path, n=2)
    # before: 1.5 -> "TypeError: slice indices must be integers"; True ran one sample as limit=1
    for bad in (1.5, True, "2", -1):
        with pytest.raises(ConfigError, match=r"limit must be a whole number >= 1"):
            E.evaluate(ds, tmp_path / "run", TEST_CONFIG, limit=bad, plots=False)
    assert not (tmp_path / "run").exists()


def test_scoring_an_empty_predictions_file_is_an_error_not_all_misses(tmp_path):
    from bevclassic.errors import InputError
    from bevclassic.metrics import score_files
    from test_dataset import _hand_made

    root = _hand_made(tmp_path / "ds")
    p = tmp_path / "predictions.jsonl"
    for text in ("", "\n\n"):  # before: every metric 0, n_predicted 0, no word
        p.write_text(text)
        with pytest.raises(InputError, match=r"predictions\.jsonl: holds no prediction line: all 2 samples would "
                                             r"score as misses"):
            score_files(root, p)


# --- a run folder whose config.json cannot be read is not resumed blind ---------------------------
@pytest.mark.parametrize("text, why", [(b'{"preset": "fast", "locali', "not JSON: JSONDecodeError"),
                                       (b"\xff\xfe\x00garbage", "not JSON: UnicodeDecodeError"),
                                       (b"[]", "a JSON list, not an object")])
def test_a_run_folder_with_an_unreadable_config_is_not_resumed_blind(tmp_path, capsys, text, why):
    ds = _planted(tmp_path, n=3)
    out = tmp_path / "run"
    assert main(["eval", str(ds), "--out", str(out), "-q", "--no-plots", *PLANTED_SET]) == 0
    before = (out / "predictions.jsonl").read_bytes()
    (out / "config.json").write_bytes(text)  # hand-edited / damaged
    capsys.readouterr()
    # before: torn / a list: "0 localized now, 3 resumed" (the dataset and config check skipped, config.json
    # rewritten); binary: a UnicodeDecodeError traceback
    assert main(["eval", str(ds), "--out", str(out), "-q", "--no-plots", *PLANTED_SET]) != 0
    err = capsys.readouterr().err
    assert f"{out / 'config.json'} cannot be read ({why}), so nothing tells which dataset and config wrote " \
           "predictions.jsonl; resuming could mix results" in err
    assert (out / "predictions.jsonl").read_bytes() == before and (out / "config.json").read_bytes() == text


# --- settings files: not text is one line; a byte-order mark is no error ------------------------
def test_preset_calibration_and_level_files_that_are_not_utf8_are_one_line(tmp_path, capsys):
    ds = _planted(tmp_path, n=1)
    bad = tmp_path / "bad.json"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    out = str(tmp_path / "run")
    # before: UnicodeDecodeError tracebacks (preset, calibration); synth: "invalid _level value: 'bad.json'"
    assert main(["eval", str(ds), "--out", out, "--preset", str(bad)]) == 2
    assert f"{bad}: not a UTF-8 text file (invalid start byte)" in capsys.readouterr().err
    assert main(["eval", str(ds), "--out", out, "--set", f"calibration={bad}"]) == 2
    assert f"{bad}: not a UTF-8 text file (invalid start byte)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["synth", "--out", str(tmp_path / "s"), "--level", str(bad)])
    assert f"{bad}: not a UTF-8 text file (invalid start byte)" in capsys.readouterr().err
    # before: "malformed JSON (Unexpected UTF-8 BOM ...)", while dataset.json with one is read
    bom = tmp_path / "bom.json"
    bom.write_bytes(b'\xef\xbb\xbf{"frames": 1}')
    from bevclassic.presets import resolve

    assert resolve(str(bom))[1]["frames"] == 1


# --- the index cache does not grow by one file per sample ------------------------------------------
def test_a_map_of_one_sample_is_indexed_in_memory_not_saved_to_the_cache(tmp_path, monkeypatch):
    import shutil

    import cv2

    from bevclassic import evaluation as E
    from test_dataset import _hand_made

    root = _hand_made(tmp_path / "ds")
    shutil.copy(root / "maps" / "town.json", root / "maps" / "solo.json")  # s1 gets a map of its own
    solo = cv2.imread(str(root / "maps" / "town.png"), cv2.IMREAD_UNCHANGED)
    solo[300:320, 100:500] |= 1  # another road: other bytes, another index key
    cv2.imwrite(str(root / "maps" / "solo.png"), solo)
    lines = [json.loads(t) for t in (root / "samples.jsonl").read_text().splitlines()]
    lines[1]["map"] = "maps/solo.png"
    lines.append(dict(lines[0], id="s2"))  # town.png serves s0 and s2
    (root / "samples.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))
    E.evaluate(root, tmp_path / "run", plots=False)
    cached = sorted(p.name.split("-")[0] for p in (root / ".cache" / "index").glob("*.npz"))
    # before: one file per map, also solo's (17 MB for a 500 m crop; a per-sample-map dataset grew its
    # cache by one index per sample)
    assert cached == ["town"]
    preds = {json.loads(t)["id"]: json.loads(t) for t in (tmp_path / "run" / "predictions.jsonl").read_text().splitlines()}
    assert set(preds) == {"s0", "s1", "s2"} and not any(p.get("reason", "").startswith("error") for p in preds.values())
    # a dataset of one map keeps its index file also for one sample (a city map's takes minutes to build)
    one = _hand_made(tmp_path / "one", sample_lines=[lines[1] | {"map": "maps/town.png"}])
    E.evaluate(one, tmp_path / "run1", plots=False)
    assert len(list((one / ".cache" / "index").glob("town-*.npz"))) == 1
    # and a large map keeps it beside other maps too (a city of one sample: its index takes minutes)
    from bevclassic import mapindex as MI

    monkeypatch.setattr(MI, "UNSAVED_MAX_BYTES", 0)  # every index counts as large
    shutil.rmtree(root / ".cache")
    E.evaluate(root, tmp_path / "run2", plots=False)
    assert sorted(p.name.split("-")[0] for p in (root / ".cache" / "index").glob("*.npz")) == ["solo", "town"]


# --- Argoverse 2 map points: numbers only ---------------------------------------------------------
@pytest.mark.parametrize("value", ["5294.97", True, float("nan"), 10 ** 400])
def test_av2_map_coordinates_must_be_finite_numbers_naming_the_point(tmp_path, capsys, value):
    from bevclassic.errors import InputError
    from bevclassic.vector.av2 import read_av2_map

    lane = {"id": 7, "lane_type": "VEHICLE", "left_lane_mark_type": "NONE", "right_lane_mark_type": "NONE",
            "left_lane_boundary": [{"x": value, "y": 10.0, "z": 0}, {"x": 50.0, "y": 10.0, "z": 0}],
            "right_lane_boundary": [{"x": 0.0, "y": 6.0, "z": 0}, {"x": 50.0, "y": 6.0, "z": 0}]}
    area = {"id": 1, "area_boundary": [{"x": 0, "y": 0, "z": 0}, {"x": 60, "y": 0, "z": 0},
                                       {"x": 60, "y": 20, "z": 0}, {"x": 0, "y": 20, "z": 0}]}
    p = tmp_path / "log_map_archive_x.json"
    p.write_text(json.dumps({"drivable_areas": {"1": area}, "lane_segments": {"7": lane},
                             "pedestrian_crossings": {}}))
    # before: "5294.97" and true were read as numbers; a NaN on this unpainted lane reached its centre
    # line (the lanes dataset from-map drives along), no word
    with pytest.raises(InputError, match=r"log_map_archive_x\.json, key 'lane_segments\.7\.left_lane_boundary\[0\]': "
                                         r"coordinates must be finite numbers"):
        read_av2_map(p)


@pytest.mark.parametrize("value", ["12.5", False, float("inf")])
def test_nuscenes_map_node_coordinates_must_be_finite_numbers(tmp_path, value):
    from bevclassic.errors import InputError
    from bevclassic.vector import read_vector_map
    from test_vector import _nuscenes_json

    p = _nuscenes_json(tmp_path)
    d = json.loads(p.read_text())
    d["node"][2]["x"] = value  # before: "12.5" and false were float()-ed silently
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"singapore-test\.json, key 'node\[2\]': node coordinates must be finite numbers"):
        read_vector_map(p, "nuscenes")


# --- map render never writes over the map it reads, nor someone's JSON --------------------------
def test_map_render_never_overwrites_the_map_it_reads_or_a_json_that_is_no_sidecar(tmp_path, capsys):
    from test_vector import _nuscenes_json

    src = _nuscenes_json(tmp_path)  # singapore-test.json, a nuScenes map expansion
    kept = src.read_bytes()
    # before: wrote singapore-test.png and its sidecar singapore-test.json over the map (the sidecar
    # replaced the whole map expansion file)
    assert main(["map", "render", str(src), "--format", "nuscenes", "--res", "1",
                 "--out", str(tmp_path / "singapore-test.png")]) == 1
    err = capsys.readouterr().err
    assert "writing singapore-test.json would overwrite the map being read; pick another --out name" in err
    assert src.read_bytes() == kept and not (tmp_path / "singapore-test.png").exists()
    # before: --out the map itself wrote the PNG over it
    assert main(["map", "render", str(src), "--format", "nuscenes", "--res", "1", "--out", str(src)]) == 1
    assert "--out must name a .png file" in capsys.readouterr().err and src.read_bytes() == kept
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": true}')
    assert main(["map", "render", str(src), "--format", "nuscenes", "--res", "1",
                 "--out", str(tmp_path / "notes.png")]) == 1
    assert "exists and is not a map sidecar (the sidecar of --out, notes.json): not overwritten" in capsys.readouterr().err
    assert notes.read_text() == '{"mine": true}'
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"\x89PNG my picture")
    # before: overwritten with the raster (and photo_preview.png written beside it)
    assert main(["map", "render", str(src), "--format", "nuscenes", "--res", "1", "--out", str(photo)]) == 1
    assert ("exists and is not a base map or its preview (no sidecar photo.json beside it): not overwritten"
            in capsys.readouterr().err)
    assert photo.read_bytes() == b"\x89PNG my picture"
    out = tmp_path / "r.png"
    for _ in range(2):  # its own sidecar is rewritten on a second render
        assert main(["map", "render", str(src), "--format", "nuscenes", "--res", "1", "--out", str(out)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["resolution_m"] == 1.0
    # a render stopped after its sidecar (no PNG yet), or with its sidecar empty: the next one replaces them
    out.unlink()
    assert main(["map", "render", str(src), "--format", "nuscenes", "--res", "1", "--out", str(out)]) == 0
    out.with_suffix(".json").write_text("")
    assert main(["map", "render", str(src), "--format", "nuscenes", "--res", "1", "--out", str(out)]) == 0
    assert out.is_file() and json.loads(out.with_suffix(".json").read_text())["resolution_m"] == 1.0
    # someone's picture under the preview's name, beside no sidecar, is kept
    (tmp_path / "q_preview.png").write_bytes(b"\x89PNG mine")
    assert main(["map", "render", str(src), "--format", "nuscenes", "--res", "1", "--out", str(tmp_path / "q.png")]) == 1
    assert (tmp_path / "q_preview.png").read_bytes() == b"\x89PNG mine" and not (tmp_path / "q.png").exists()


# --- eval-compare --out replaces only a table of its own --------------------------------------------
def test_eval_compare_out_never_overwrites_a_file_it_did_not_write(tmp_path, capsys):
    ds = _planted(tmp_path, n=2)
    run = tmp_path / "run"
    assert main(["eval", str(ds), "--out", str(run), "-q", "--no-plots", *PLANTED_SET]) == 0
    for victim in (run / "predictions.jsonl", ds / "samples.jsonl"):
        kept = victim.read_bytes()
        capsys.readouterr()
        # before: the table was written over them (a run's predictions, a dataset's samples gone)
        assert main(["eval-compare", str(run), "--out", str(victim)]) == 1
        assert "exists and is not a table eval-compare wrote" in capsys.readouterr().err
        assert victim.read_bytes() == kept
    table = tmp_path / "t.md"
    for _ in range(2):  # its own table is rewritten
        assert main(["eval-compare", str(run), "--out", str(table)]) == 0
    assert table.read_text().startswith("Split: overall")


def test_train_retriever_out_never_overwrites_a_file_that_is_no_model(tmp_path, capsys):
    pytest.importorskip("torch")
    ds = _planted(tmp_path, n=2)
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    # before: trained, then torch.save replaced notes.txt with the model
    assert main(["train-retriever", str(ds), "--out", str(notes), "--epochs", "1"]) == 1
    assert f"{notes}: exists and is not a model file (torch.save's archive): not overwritten" in capsys.readouterr().err
    assert notes.read_text() == "mine"
    # a zip that is not torch's (a numpy .npz) is someone's too: it passed the first check
    import numpy as np

    npz = tmp_path / "mine.npz"
    np.savez(npz, a=np.arange(3))
    before = npz.read_bytes()
    assert main(["train-retriever", str(ds), "--out", str(npz), "--epochs", "1"]) == 1
    assert "exists and is not a model file" in capsys.readouterr().err and npz.read_bytes() == before


def test_api_localize_says_what_localizer_must_be(tmp_path):
    import numpy as np

    import bevclassic as bc

    bits = np.zeros((400, 400), np.uint8)
    bits[180:220, :] = 1
    q = np.zeros((200, 200), np.uint8)
    q[:, 90:110] = 1
    # before: AttributeError: 'str' object has no attribute 'localize'
    with pytest.raises(TypeError, match=r"localizer must be a bc\.Localizer, got str 'fast'; a preset by name is preset="):
        bc.localize(q, bits, resolution=0.5, bounds=(0, 0, 200, 200), localizer="fast")


# --- a localize bundle holds this sample's pictures only ----------------------------------------
def test_a_localize_bundle_rewritten_drops_the_earlier_bundles_pictures(tmp_path):
    from test_dataset import _hand_made

    root = _hand_made(tmp_path / "ds")
    out = tmp_path / "why"
    assert main(["localize", str(root), "--id", "s0", "--out", str(out)]) == 0
    # an earlier bundle (of another sample, or another aligner: ORB's debug_align1_matches.png) listed a
    # picture this one does not draw; before, it stayed beside the new bundle, passing for this sample's
    b = json.loads((out / "bundle.json").read_text())
    b["files"]["align1.matches"] = "debug_align1_matches.png"
    (out / "bundle.json").write_text(json.dumps(b))
    (out / "debug_align1_matches.png").write_bytes(b"old picture")
    (out / "my_notes.txt").write_text("mine")  # not a bundle's file: kept
    assert main(["localize", str(root), "--id", "s1", "--out", str(out)]) == 0
    assert not (out / "debug_align1_matches.png").exists()
    assert (out / "my_notes.txt").read_text() == "mine"
    now = json.loads((out / "bundle.json").read_text())
    assert now["sample"] == "s1" and all((out / name).is_file() for name in now["files"].values())


def test_a_bev_folder_rewritten_drops_the_earlier_runs_camera_pictures(tmp_path):
    import numpy as np

    pts = np.random.default_rng(0).uniform(-20, 20, (500, 4)).astype(np.float32)
    pts[:, 2] = 0.0
    pts[:, 3] = 0.5
    pts.tofile(tmp_path / "a.bin")
    out = tmp_path / "b"
    argv = ["bev", str(tmp_path / "a.bin"), "--format", "kitti_bin", "-q", "--out", str(out)]
    assert main(argv) == 0
    rec = json.loads((out / "bev.json").read_text())
    rec["files"].append("camera_side_by_side.png")  # an earlier run on a sample with cameras drew it
    (out / "bev.json").write_text(json.dumps(rec))
    (out / "camera_side_by_side.png").write_bytes(b"another sample's cameras")
    assert main(argv) == 0  # before: that picture stayed beside this lidar-only BEV
    assert not (out / "camera_side_by_side.png").exists()
    assert all((out / n).is_file() for n in json.loads((out / "bev.json").read_text())["files"])


def test_class_weights_that_weigh_every_class_zero_are_refused(tmp_path, capsys):
    ds = _planted(tmp_path, n=1)
    zero = json.dumps({c: 0 for c in ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area",
                                      "divider")})
    # before: every sample declined, "best correlation 0.000 <= 0: the query does not match the block"
    assert main(["eval", str(ds), "--out", str(tmp_path / "run"), "--set", f"aligner.options.class_weights={zero}"]) == 2
    assert "class_weights: at least one class needs a positive weight" in capsys.readouterr().err


# --- a map across the antimeridian keeps north up -------------------------------------------------
def test_a_lonlat_map_across_the_antimeridian_is_projected_north_up_and_to_scale():
    import math

    from bevclassic.geodesy import projection_for

    lats, lons = [10.0, 10.0], [179.998, -179.9989]  # 0.0031 degrees apart across 180
    p = projection_for(lats, lons)
    (x0, y0), (x1, y1), (xn, yn) = p.forward([10.0, 10.0, 10.001], [179.998, -179.9989, 179.998])
    # before: centred on longitude 0, the far side of the globe: north pointed down (yn < y0), east
    # pointed west, at y = 17.8e6 m: the rendered map was turned by 180 degrees, silently
    assert yn - y0 == pytest.approx(110.6, abs=1.0)  # 0.001 deg of latitude, north up
    east = 0.0031 * 111320 * math.cos(math.radians(10))
    assert x1 - x0 == pytest.approx(east, rel=0.01) and abs(y1 - y0) < 5.0
    assert projection_for([49.0, 49.01], [8.4, 8.41]).zone == 32  # an ordinary map is unchanged


# --- the lidar front end's grids are checked against the raster limit ------------------------------
@pytest.mark.parametrize("setting, fragment", [
    # before: numpy "Unable to allocate 11.9 GiB" / "6.10 GiB" / "168. GiB" / "22.4 GiB" tracebacks in `bev`
    # (per-sample error rows in eval); an allocation that fits was made (range_step_m=1e-4: a 3.4 GB peak)
    ("bev.march.n_azimuth=10000000", "key 'segmenter.options.bev.march': lidar polar march of 10000000 azimuths"),
    ("bev.march.range_step_m=0.0001", "lidar polar march of 1024 azimuths x 800000 range bins"),
    ("bev.ground.cell_m=0.001", "key 'segmenter.options.bev.ground': lidar ground surface of 150 m at 0.001 m cells"),
    ("bev.ground.plane_iterations=1000000000", "ground-plane RANSAC of 1000000000 iterations"),
])
def test_lidar_grid_options_beyond_the_raster_limit_are_one_line_before_any_work(tmp_path, capsys, setting, fragment):
    import numpy as np

    pts = np.random.default_rng(0).uniform(-20, 20, (500, 4)).astype(np.float32)
    pts[:, 2] = 0.0
    pts.tofile(tmp_path / "a.bin")
    out = tmp_path / "b"
    assert main(["bev", str(tmp_path / "a.bin"), "--format", "kitti_bin", "-q", "--out", str(out),
                 "--set", setting]) == 1
    err = capsys.readouterr().err
    assert fragment in err and "above the" in err and "raster limit" in err and "Traceback" not in err
    assert not out.exists()
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    for name in ("lidar", "fusion"):  # the presets' own grids pass
        Localizer(resolve(name)[1])


def test_a_memory_error_in_any_command_is_one_line(monkeypatch, capsys):
    import bevclassic.cli.presets as P

    def boom(args):
        raise MemoryError("Unable to allocate 11.9 GiB for an array with shape (1600000000,) and data type int64")
    monkeypatch.setattr(P, "run", boom)
    # before: the MemoryError traceback (e.g. `bev cloud --set bev.march.n_azimuth=...` on a cloud of 10^8 points)
    assert main(["presets"]) == 1
    err = capsys.readouterr().err
    assert err.strip() == ("bevclassic presets: error: out of memory (Unable to allocate 11.9 GiB for an array with "
                           "shape (1600000000,) and data type int64); a smaller input or option is needed (finished "
                           "files are kept)")


def test_camera_ipm_options_that_would_not_fit_or_end_are_refused_when_built():
    from bevclassic.errors import ConfigError, InputError
    from bevclassic.registry import create

    # before: per sample "MemoryError: Unable to allocate 37.3 GiB ... (200000, 200000) bool"
    with pytest.raises(InputError, match=r"camera IPM canvas at 0\.0005 m/px \(resolution / ipm\.fine_factor\) would be "
                                         r"200000 x 200000 px"):
        create("segmenter", "camera", {"ipm": {"fine_factor": 1000}})
    # before: 3.5e7 Python steps along each camera ray, past a minute per sample
    with pytest.raises((ConfigError, ValueError), match=r"max_range_m / shadow_step_m = 35000000 steps"):
        create("segmenter", "camera", {"ipm": {"shadow_step_m": 1e-6}})
    create("segmenter", "camera", {})


def test_a_dataset_without_true_poses_says_its_samples_were_localized_not_scored(tmp_path, capsys):
    ds = _planted(tmp_path, n=3)
    lines = [json.loads(t) for t in (ds / "samples.jsonl").read_text().splitlines()]
    for d in lines:
        d.pop("pose")  # a field recording: nothing to score against
    (ds / "samples.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))
    out = tmp_path / "run"
    assert main(["eval", str(ds), "--out", str(out), "--no-plots", *PLANTED_SET]) == 0
    printed = capsys.readouterr().out
    # before: only "samples 0" and "localized (ok) 0" after "3 localized now"
    assert "no true pose    3 (localized, not scored: predictions.jsonl)" in printed
    assert "3 more without a ground-truth pose: localized (predictions.jsonl), not scored" in (out / "report.md").read_text()


def test_dataset_res_that_cuts_no_whole_query_is_a_usage_line_before_the_map_is_read(tmp_path, capsys):
    from test_vector import _nuscenes_json

    src = _nuscenes_json(tmp_path)
    out = tmp_path / "ds"
    # before: the map was read, then a ValueError traceback "query extent 100.0 m is not a whole number of 0.3 m pixels"
    assert main(["dataset", "from-map", str(src), "--format", "nuscenes", "--samples", "1", "--out", str(out),
                 "--res", "0.3"]) == 2
    assert ("--res 0.3: the 100 m BEV query is not a whole number of 0.3 m pixels" in capsys.readouterr().err
            and not out.exists())


# --- files rewritten atomically are as readable as the others ----------------------------------------
@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_atomically_written_run_files_are_as_private_as_the_others(tmp_path, umask):
    import os
    import stat

    from bevclassic._io import atomic_write_text

    ds = _planted(tmp_path, n=2)
    out = tmp_path / "run"
    old = os.umask(umask)
    try:
        assert main(["eval", str(ds), "--out", str(out), "-q", "--no-plots", *PLANTED_SET]) == 0
    finally:
        os.umask(old)
    # before: config.json and metrics.json were 0600 (mkstemp's) beside 0644 files; then 0644 whatever
    # the umask (world-readable under umask 077 beside private predictions): now the umask's, as open()
    for name in ("config.json", "metrics.json", "predictions.jsonl", "report.md"):
        assert stat.S_IMODE(os.stat(out / name).st_mode) == 0o666 & ~umask, name
    f = tmp_path / "x.txt"
    f.write_text("a")
    os.chmod(f, 0o640)
    atomic_write_text(f, "b")  # a replaced file keeps its own mode
    assert stat.S_IMODE(os.stat(f).st_mode) == 0o640 and f.read_text() == "b"


def test_a_full_disk_while_writing_predictions_names_the_file(tmp_path):
    import errno

    from bevclassic.dataset import Prediction, PredictionWriter

    w = PredictionWriter(tmp_path / "predictions.jsonl")

    class Full:
        closed = False

        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            self.closed = True
    real, w._f = w._f, Full()
    real.close()
    # before: "bevclassic eval: error: No space left on device" (the OSError named no file)
    with pytest.raises(OSError, match=r"No space left on device \(the finished lines are kept; a re-run resumes\)") as e:
        w.write(Prediction("s0", None, None, ok=False))
    assert e.value.filename == str(tmp_path / "predictions.jsonl") and e.value.errno == errno.ENOSPC
    w.close()


def test_an_index_cache_that_cannot_be_written_is_said_not_silent(tmp_path, monkeypatch, capsys):
    from test_dataset import _hand_made

    root = _hand_made(tmp_path / "ds")
    afile = tmp_path / "cache.txt"
    afile.write_text("")
    monkeypatch.setenv("BEVCLASSIC_INDEX_CACHE", str(afile))  # a typo: a file, not a folder
    # before: every run built the index in memory again (minutes on a city map), no word
    assert main(["eval", str(root), "--out", str(tmp_path / "run"), "-q", "--no-plots"]) == 0
    assert (f"the map index cache {afile} cannot be written (it is a file): each process builds the map index in "
            "memory, on every run") in capsys.readouterr().err
    # a crop per sample is indexed in memory anyway: no advice that would change nothing
    import shutil

    import cv2

    shutil.copy(root / "maps" / "town.json", root / "maps" / "solo.json")
    solo = cv2.imread(str(root / "maps" / "town.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(root / "maps" / "solo.png"), solo)
    lines = [json.loads(t) for t in (root / "samples.jsonl").read_text().splitlines()]
    lines[1]["map"] = "maps/solo.png"  # each sample its own map
    (root / "samples.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))
    assert main(["eval", str(root), "--out", str(tmp_path / "run2"), "-q", "--no-plots"]) == 0
    assert "cannot be written" not in capsys.readouterr().err


def test_dataset_builders_check_the_target_folder_before_reading_the_source(tmp_path, capsys):
    """A target that holds a dataset is refused before the source map is read (a city map takes a
    while): the message is the target's, even when the source would fail too."""
    ds = _planted(tmp_path, n=1)
    missing = tmp_path / "no-such-map.geojson"
    assert main(["dataset", "from-map", str(missing), "--samples", "1", "--out", str(ds)]) == 1
    err = capsys.readouterr().err
    assert f"{ds} already holds a dataset; replace it with --overwrite" in err and "no-such-map" not in err
