"""Session 17's probe (eval/results/probe17_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file / key, or the right result)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from bevclassic.errors import InputError


# --- two dataset builds into one folder at once: the second is refused, not interleaved ----------
def test_a_second_dataset_writer_on_a_folder_being_written_is_refused_naming_the_first(tmp_path, capsys):
    from bevclassic._io import FolderLockedError
    from bevclassic.cli import main
    from bevclassic.dataset import DatasetWriter, read_jsonl

    d = tmp_path / "d"
    w = DatasetWriter(d)
    w.add_sample({"id": "a", "map": "maps/m.png", "query": "queries/a.png"})
    # `synth --out d --overwrite` while the first build runs: it said "wrote 20 samples", as did the first,
    # and the folder held the second's samples beside the first's map (or lines of both in one file)
    with pytest.raises(FolderLockedError) as e:
        DatasetWriter(d, overwrite=True)
    assert f"pid {os.getpid()}" in str(e.value)
    assert main(["synth", "--out", str(d), "--overwrite", "--samples", "1", "--town-size", "800", "-q"]) == 1
    err = capsys.readouterr().err
    assert "in use by another run" in err and f"pid {os.getpid()}" in err and "Traceback" not in err
    # without --overwrite the advice was "replace it with --overwrite": a second writer onto the first
    assert main(["synth", "--out", str(d), "--samples", "1", "--town-size", "800", "-q"]) == 1
    err = capsys.readouterr().err
    assert "in use by another run" in err and f"pid {os.getpid()}" in err and "--overwrite" not in err, err
    assert (d / "samples.jsonl.part").read_text().count("\n") == 1  # the first build's line, untouched
    w.close()
    assert [s["id"] for _, s in read_jsonl(d / "samples.jsonl")] == ["a"]
    # once the first has finished, the folder is a dataset like any other: --overwrite replaces it
    with DatasetWriter(d, overwrite=True) as w2:
        w2.add_sample({"id": "b", "map": "maps/m.png", "query": "queries/b.png"})
    assert [s["id"] for _, s in read_jsonl(d / "samples.jsonl")] == ["b"]


# --- localize / bev stopped while writing: no bundle that names one sample beside another's pictures --
def test_a_localize_bundle_stopped_while_written_is_marked_incomplete_and_can_be_written_again(tmp_path,
                                                                                                monkeypatch):
    import bevclassic.debug as debug
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    from bevclassic.config import parse_overrides

    root = tmp_path / "ds"
    make_planted_dataset(root, n=2, seed=2)
    ds = Dataset(root)
    loc = Localizer(resolve(None, parse_overrides([v for v in PLANTED_SET if v != "--set"]))[1])
    out = tmp_path / "b"
    debug.write_bundle(ds, "s000", loc, out)
    assert json.loads((out / "bundle.json").read_text())["sample"] == "s000"

    def stop(*a, **k):  # Ctrl-C (or SIGTERM) after the query and window pictures, before bundle.json
        raise KeyboardInterrupt

    monkeypatch.setattr(debug, "tile", stop)
    with pytest.raises(KeyboardInterrupt):
        debug.write_bundle(ds, "s001", loc, out)
    # before: bundle.json still said s000 (its pose, error, ACCEPT) beside s001's query.png / window.png
    b = json.loads((out / "bundle.json").read_text())
    assert b.get("complete") is False and b["sample"] == "s001", b
    monkeypatch.undo()
    assert debug.write_bundle(ds, "s001", loc, out)["sample"] == "s001"  # its own folder: written again
    b = json.loads((out / "bundle.json").read_text())
    assert b["sample"] == "s001" and "complete" not in b and (out / "composite.png").is_file()


def test_a_bev_folder_stopped_while_written_is_marked_incomplete_and_can_be_written_again(tmp_path, monkeypatch,
                                                                                           capsys):
    import bevclassic.cli.bev as bev
    from bevclassic.cli import main

    _two_sweeps(tmp_path)
    out = tmp_path / "o"
    argv = ["bev", "--format", "kitti_bin", "-q", "--out", str(out)]
    assert main([*argv[:1], str(tmp_path / "a.bin"), *argv[1:]]) == 0
    assert json.loads((out / "bev.json").read_text())["id"] == "a"

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(bev, "_stat_pictures", stop)  # after bev.png of c.bin, before bev.json
    assert main([*argv[:1], str(tmp_path / "c.bin"), *argv[1:]]) == 130
    s = json.loads((out / "bev.json").read_text())
    assert s.get("complete") is False and s["id"] == "c", s  # before: "a" beside c's bev.png
    monkeypatch.undo()
    assert main([*argv[:1], str(tmp_path / "c.bin"), *argv[1:]]) == 0
    s = json.loads((out / "bev.json").read_text())
    assert s["id"] == "c" and "complete" not in s


# --- eval-compare: one folder under two spellings, a bar in a row's name -----------------------------
def test_eval_compare_refuses_one_folder_given_twice_in_any_spelling_and_keeps_rows_whole(tmp_path, capsys,
                                                                                           monkeypatch):
    import bevclassic as bc
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=33, samples=1, town_size_m=800.0)
    bc.evaluate(tmp_path / "d", tmp_path / "r", plots=False)
    bc.evaluate(tmp_path / "d", tmp_path / "s", plots=False, label="mine|v2")  # a researcher's label
    capsys.readouterr()
    monkeypatch.chdir(tmp_path)
    # `r r/` and `r ./r` were two rows of one run (a paired comparison of a run with itself)
    for twice in (["r", "r/"], ["r", "./r"], ["r", str(tmp_path / "r")]):
        assert main(["eval-compare", *twice]) == 2, twice
        assert "given twice" in capsys.readouterr().err
    (tmp_path / "link").symlink_to(tmp_path / "r")
    assert main(["eval-compare", "r", "link"]) == 2
    capsys.readouterr()
    assert main(["eval-compare", "r", "s", "--names", "a|b,c"]) == 0
    rows = capsys.readouterr().out.splitlines()
    # a bar in a name or a preset label split its row into one column more than the header
    assert all(len(row.replace("\\|", "").split("|")) == len(rows[0].split("|")) for row in rows), rows
    assert rows[2].startswith("| a\\|b | fast |") and rows[3].startswith("| c | mine\\|v2 |"), rows
    # `eval-compare .` inside a run folder: the row is the folder's name (the name of "." is empty, and
    # that was refused as "a run folder is given twice ()")
    monkeypatch.chdir(tmp_path / "r")
    assert main(["eval-compare", "."]) == 0
    assert capsys.readouterr().out.splitlines()[2].startswith("| r | fast |")


# --- OSM: a width in feet (the OSM wiki's 10'6") is read, not dropped as "not 1..40 m" ---------------
@pytest.mark.parametrize("width, metres", [("24'", 7.3152), ("10'6\"", 3.2004), ("12 ft", 3.6576),
                                           ("7.5 m", 7.5), ("3,5", 3.5)])
def test_an_osm_width_in_feet_is_read_in_metres(tmp_path, width, metres):
    pytest.importorskip("osmium")
    from xml.sax.saxutils import quoteattr

    from bevclassic.vector import read_vector_map

    p = tmp_path / "m.osm"
    p.write_text("<?xml version='1.0'?><osm version='0.6'><node id='1' lat='49.0' lon='8.4'/>"
                 "<node id='2' lat='49.0' lon='8.402'/><way id='10'><nd ref='1'/><nd ref='2'/>"
                 f"<tag k='highway' v='residential'/><tag k='width' v={quoteattr(width)}/></way></osm>")
    vm = read_vector_map(p, "osm")
    (road,) = [f for f in vm.features if f.cls == "drivable_area"]
    box = np.asarray(road.geometry.minimum_rotated_rectangle.exterior.coords)  # a band with round ends
    short = min(np.hypot(*(box[1] - box[0])), np.hypot(*(box[2] - box[1])))
    # before: "ignored width="24'" (not 1..40 m)" and the class's 5.5 m (a US map's every road)
    assert short == pytest.approx(metres, abs=0.02), (width, vm.notes)
    assert not any("ignored width" in n for n in vm.notes)


def test_an_osm_width_that_is_no_length_is_named_as_such_not_as_out_of_range(tmp_path):
    pytest.importorskip("osmium")
    from bevclassic.vector import read_vector_map

    p = tmp_path / "m.osm"
    p.write_text("<?xml version='1.0'?><osm version='0.6'><node id='1' lat='49.0' lon='8.4'/>"
                 "<node id='2' lat='49.0' lon='8.402'/><way id='10'><nd ref='1'/><nd ref='2'/>"
                 "<tag k='highway' v='residential'/><tag k='width' v='wide'/></way>"
                 "<way id='11'><nd ref='1'/><nd ref='2'/><tag k='highway' v='residential'/>"
                 "<tag k='width' v='200'/></way></osm>")
    notes = read_vector_map(p, "osm").notes
    assert any("ignored width='wide' (not a length" in n for n in notes), notes
    assert any("ignored width='200' (not 1..40 m)" in n for n in notes), notes


# --- two demos into one --out: the second does not delete the first's run under it --------------------
def test_a_second_demo_into_a_folder_a_demo_is_running_in_is_refused_and_the_first_finishes(tmp_path, capsys,
                                                                                            monkeypatch):
    import bevclassic.evaluation as evaluation
    from bevclassic.cli import main

    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--samples", "2", "--workers", "1", "-q"]
    real = evaluation.evaluate
    second = {}

    def evaluate(*a, on_start=None, **k):  # the first demo, mid-evaluation: a second one starts
        def start(todo, done):
            if not second:
                second["started"] = True
                second["rc"] = main(argv)
                second["err"] = capsys.readouterr().err
            if on_start is not None:
                on_start(todo, done)
        return real(*a, on_start=start, **k)

    monkeypatch.setattr(evaluation, "evaluate", evaluate)
    # before: the second removed demo/eval (the first's run.lock with it) and ran; the first then failed
    # with "demo/eval/predictions.jsonl: file not found"
    assert main(argv) == 0
    assert second["rc"] == 1 and "in use by another run" in second["err"] and f"pid {os.getpid()}" in second["err"]
    assert len((out / "eval" / "predictions.jsonl").read_text().splitlines()) == 2
    assert json.loads((out / "eval" / "metrics.json").read_text())["splits"]["overall"]["n"] == 2
    assert main(argv) == 0  # once the first has finished, a demo re-runs there as before


# --- GeoJSON: a GeometryCollection is read; an empty map says what was skipped -----------------------
def _square(x0, y0, s):
    return [[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s], [x0, y0]]


def test_a_geojson_geometry_collection_is_read_member_by_member(tmp_path):
    from bevclassic.vector import read_vector_map

    gc = {"type": "GeometryCollection", "geometries": [
        {"type": "Polygon", "coordinates": [_square(0, 0, 100)]},
        {"type": "MultiPolygon", "coordinates": [[_square(200, 0, 50)]]},
        {"type": "GeometryCollection", "geometries": [{"type": "Polygon", "coordinates": [_square(300, 0, 20)]}]},
        {"type": "Point", "coordinates": [5, 5]}]}
    fc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "drivable_area"}, "geometry": gc}]}
    p = tmp_path / "gc.geojson"
    p.write_text(json.dumps(fc))
    vm = read_vector_map(p, "geojson")
    # before: "skipped 1 feature(s) of 'GeometryCollection geometry'" (QGIS / shapely write collections)
    areas = sorted(round(f.geometry.area) for f in vm.features if f.cls == "drivable_area")
    assert areas == [400, 2500, 10000], (areas, vm.notes)
    assert any("skipped 1 feature(s) of 'Point geometry'" in n for n in vm.notes), vm.notes
    (tmp_path / "onenorth_walkway.json").write_text(json.dumps(gc))  # a bare collection, its class by name
    assert len(read_vector_map(tmp_path / "onenorth_walkway.json", "geojson").features) == 3


def test_a_map_with_nothing_drawable_says_what_it_skipped(tmp_path):
    from bevclassic.vector import read_vector_map

    fc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "Drivable_Area"},
         "geometry": {"type": "Polygon", "coordinates": [_square(0, 0, 100)]}},
        {"type": "Feature", "properties": {"layer": "building"},
         "geometry": {"type": "Polygon", "coordinates": [_square(0, 0, 10)]}}]}
    p = tmp_path / "m.geojson"
    p.write_text(json.dumps(fc))
    with pytest.raises(InputError) as e:
        read_vector_map(p, "geojson")
    # before: only "the map has no features of any class in [...] (empty map)"
    assert "empty map" in str(e.value) and "skipped 1 feature(s) of 'Drivable_Area'" in str(e.value)
    assert "skipped 1 feature(s) of 'building'" in str(e.value)


# --- train-retriever: a --val that is also trained on, a training set given twice, are said --------
def test_train_retriever_says_when_val_is_a_training_set_or_a_set_is_given_twice(tmp_path, capsys, monkeypatch):
    pytest.importorskip("torch")
    import bevclassic.learned.train as train_mod
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=33, samples=1, town_size_m=800.0)
    write_dataset(tmp_path / "e", seed=34, samples=1, town_size_m=800.0)
    seen = {}

    def train(sets, *, val=None, **k):  # what the trainer was given; the training itself is not the point
        seen["sets"], seen["val"] = [str(s.root) for s in sets], val
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "train", train)
    monkeypatch.chdir(tmp_path)
    base = ["train-retriever", "--out", "m.pt", "--epochs", "1", "--quiet"]
    # before: "val loss ... top-1x1" of the training samples themselves, presented as the held-out score
    assert main([*base, "d", "e", "--val", "./d/"]) == 130
    err = capsys.readouterr().err
    assert "--val ./d/ is also a training dataset" in err and "not held out" in err, err
    assert main([*base, "d", "d/"]) == 130  # every sample twice as often as the other sets' ones
    err = capsys.readouterr().err
    assert "d/ is given twice" in err, err
    assert main([*base, "d", "--val", "e"]) == 130
    assert "note" not in capsys.readouterr().err


# --- bc.evaluate with a Dataset or a Localizer (what a test suite has at hand), plots="no" ------------
def test_evaluate_takes_a_dataset_object_and_a_localizer_and_refuses_a_plots_string(tmp_path):
    import bevclassic as bc
    from bevclassic.errors import ConfigError
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=33, samples=1, town_size_m=800.0)
    ds = bc.Dataset(tmp_path / "d")
    # before: "TypeError: expected str, bytes or os.PathLike object, not Dataset"; and "localizer: expected a
    # mapping of options, got <bevclassic.localizer.Localizer object at 0x...>"
    run = bc.evaluate(ds, tmp_path / "r", bc.Localizer(bc.preset("accurate")), plots=False)
    assert run.metrics["splits"]["overall"]["n"] == 1
    rec = json.loads((tmp_path / "r" / "config.json").read_text())
    assert rec["preset"] == "accurate" and rec["dataset"] == str((tmp_path / "d").resolve())
    assert rec["localizer"] == bc.Localizer(bc.preset("accurate")).config.resolved()
    with pytest.raises(ConfigError, match="plots must be True or False, got 'no'"):  # it drew them ('no' is truthy)
        bc.evaluate(ds, tmp_path / "r2", plots="no")
    assert not (tmp_path / "r2").exists()


# --- bc.localize with a file path for the query or the map: named as a path, not "shape ()" ---------
def test_localize_given_a_png_path_says_to_read_it_not_shape_empty(tmp_path):
    import bevclassic as bc

    bits = np.zeros((400, 400), np.uint8)
    with pytest.raises(ValueError) as e:
        bc.localize("queries/q.png", bits, resolution=0.5, bounds=(0, 0, 200, 200))
    # before: "query: expected an (H, W) uint8 bitmask or a (C, H, W) stack, got shape ()"
    assert "query: got the file path 'queries/q.png'" in str(e.value) and "cv2.imread" in str(e.value)
    from pathlib import Path

    with pytest.raises(ValueError) as e:
        bc.localize(np.zeros((200, 200), np.uint8), Path("maps/town.png"), resolution=0.5, bounds=(0, 0, 200, 200))
    assert "map: got the file path 'maps/town.png'" in str(e.value)


# --- two localize (or bev) runs into one bundle folder at once: the second is refused ---------------
def test_a_second_localize_into_a_bundle_folder_being_written_is_refused(tmp_path, monkeypatch):
    import bevclassic.debug as debug
    from bevclassic._io import FolderLockedError
    from bevclassic.config import parse_overrides
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    root = tmp_path / "ds"
    make_planted_dataset(root, n=2, seed=2)
    ds = Dataset(root)
    loc = Localizer(resolve(None, parse_overrides([v for v in PLANTED_SET if v != "--set"]))[1])
    out = tmp_path / "b"
    real_tile, second = debug.tile, {}

    def tile(panels):  # the first run, between its pictures: a second one starts into the same folder
        if not second:
            second["started"] = True
            try:
                debug.write_bundle(ds, "s001", loc, out)
                second["result"] = "wrote"
            except FolderLockedError as e:
                second["result"] = str(e)
        return real_tile(panels)

    monkeypatch.setattr(debug, "tile", tile)
    b = debug.write_bundle(ds, "s000", loc, out)
    # before: both wrote query.png, window.png, composite.png, bundle.json into one folder, interleaved
    assert "in use by another run" in second["result"] and f"pid {os.getpid()}" in second["result"], second
    assert b["sample"] == "s000" and json.loads((out / "bundle.json").read_text())["sample"] == "s000"


# --- dataset from-map: a name too long for the file system is refused before the map is read --------
def test_from_map_refuses_a_name_whose_query_files_the_file_system_cannot_hold(tmp_path, capsys, monkeypatch):
    import bevclassic.vector as vector
    from bevclassic.cli import main

    read = {}

    def read_vector_map(*a, **k):  # reading a city map takes minutes: this check comes first
        read["map"] = a
        raise InputError("read")

    monkeypatch.setattr(vector, "read_vector_map", read_vector_map)
    src = tmp_path / "m.geojson"
    src.write_text("{}")
    name = "a" * 240  # a 240-byte name: the map (244 bytes) fits, NAME_00000_valid.png (256) does not
    assert main(["dataset", "from-map", str(src), "--samples", "2", "--out", str(tmp_path / "o"),
                 "--name", name]) == 2
    err = capsys.readouterr().err
    # before: the map was read and rendered, then "could not write o/queries/aaa..._00000.png" (and a partial
    # dataset was left)
    assert "--name" in err and "longer than the 255 bytes" in err and "Traceback" not in err, err
    assert "map" not in read and not (tmp_path / "o").exists()
    long_map = tmp_path / ("b" * 240 + ".json")  # no --name: the map file's stem names the files
    long_map.write_text("{}")
    assert main(["dataset", "from-map", str(long_map), "--samples", "2", "--out", str(tmp_path / "o")]) == 2
    assert "the map file's name" in capsys.readouterr().err and "map" not in read


# --- a dataset read while its build runs: "being written now", not "did not finish: --overwrite" -----
def test_reading_a_dataset_while_it_is_written_says_so_not_that_its_build_did_not_finish(tmp_path):
    from bevclassic.dataset import Dataset, DatasetWriter
    from bevclassic.errors import DatasetError

    d = tmp_path / "d"
    w = DatasetWriter(d)
    w.add_sample({"id": "a", "map": "maps/m.png", "query": "queries/a.png"})
    with pytest.raises(DatasetError) as e:  # `bevclassic eval d` while `bevclassic synth --out d` runs
        Dataset(d)
    # before: "the command that wrote this dataset did not finish (interrupted?); run it again (with
    # --overwrite)": the advice that put a second writer onto the running one
    assert "being written now" in str(e.value) and f"pid {os.getpid()}" in str(e.value), str(e.value)
    assert "--overwrite" not in str(e.value)
    w._f.close()  # the build dies (the lock goes with its process)
    w._release()
    with pytest.raises(DatasetError, match="did not finish"):
        Dataset(d)


# --- eval-compare: a --limit at or past the dataset's size covers the same samples -------------------
def test_eval_compare_gives_no_different_samples_note_for_a_limit_that_covers_every_sample(tmp_path, capsys):
    import bevclassic as bc
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=33, samples=2, town_size_m=800.0)
    for name, limit in (("all", None), ("big", 10 ** 6), ("two", 2), ("one", 1)):
        bc.evaluate(tmp_path / "d", tmp_path / name, limit=limit, plots=False)
    capsys.readouterr()
    # before: "the runs of d cover different samples (all: all; big: limit 1000000; two: limit 2)": they
    # are the same two samples, a paired comparison
    runs = [str(tmp_path / n) for n in ("all", "big", "two")]
    assert main(["eval-compare", *runs]) == 0
    assert "cover different samples" not in capsys.readouterr().err
    assert main(["eval-compare", *runs, str(tmp_path / "one")]) == 0
    err = capsys.readouterr().err
    assert "cover different samples" in err and "one: limit 1" in err, err


# --- a sample id a digit short (or an index) names the closest id -----------------------------------
def test_an_unknown_sample_id_names_the_closest_one_and_an_index_says_ids_are_strings(tmp_path, capsys):
    import bevclassic as bc
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=33, samples=2, town_size_m=800.0)
    # before: "no sample with id 'synth33_0001'" and nothing more (a field engineer's typo)
    assert main(["localize", str(tmp_path / "d"), "--id", "synth33_0001", "--out", str(tmp_path / "b")]) == 1
    assert "no sample with id 'synth33_0001'; did you mean 'synth33_00001'?" in capsys.readouterr().err
    with pytest.raises(KeyError) as e:
        bc.Dataset(tmp_path / "d")[0]  # a test author's first guess
    assert "ids are strings" in str(e.value) and "samples[0]" in str(e.value), str(e.value)
    with pytest.raises(KeyError) as e:
        bc.Dataset(tmp_path / "d")["nothing like it"]
    assert "did you mean" not in str(e.value)


# --- --preset RUN_FOLDER (a researcher reproducing a run) takes its config.json ---------------------
def test_a_run_folder_as_preset_reproduces_that_run(tmp_path, capsys):
    import bevclassic as bc
    from bevclassic.cli import main
    from bevclassic.errors import ConfigError
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=33, samples=1, town_size_m=800.0)
    bc.evaluate(tmp_path / "d", tmp_path / "r", bc.preset("accurate"), plots=False)
    # before: "unknown preset 'r' (available: fast, accurate, ...)" (README: a run's config.json works as
    # --preset DIR/config.json; the folder is what one has at hand)
    for given in (tmp_path / "r", f"{tmp_path / 'r'}/"):
        assert resolve(given) == resolve(tmp_path / "r" / "config.json")
    assert resolve(tmp_path / "r")[0] == "accurate"
    with pytest.raises(ConfigError, match="holds no config.json"):
        resolve(tmp_path / "d")  # a folder that is no run folder
    (tmp_path / "r").rename(tmp_path / "fast")  # a run folder named like a preset: the name means the preset
    import os as _os

    cwd = _os.getcwd()
    _os.chdir(tmp_path)
    try:
        assert resolve("fast") == resolve(None) and resolve("fast/") == resolve(tmp_path / "fast" / "config.json")
    finally:
        _os.chdir(cwd)
    assert main(["eval", str(tmp_path / "d"), "--out", str(tmp_path / "r2"), "--preset", str(tmp_path / "fast"),
                 "-q", "--no-plots"]) == 0
    assert json.loads((tmp_path / "r2" / "config.json").read_text())["preset"] == "accurate"


# --- a plain OSM extract read as Lanelet2: say what it looks like, not only "empty map" ---------------
def test_a_plain_osm_file_read_as_lanelet2_names_the_osm_format(tmp_path):
    from bevclassic.vector import read_vector_map

    p = tmp_path / "roads.osm"
    p.write_text("<?xml version='1.0'?><osm version='0.6'><node id='1' lat='49.0' lon='8.4'/>"
                 "<node id='2' lat='49.0' lon='8.402'/><way id='10'><nd ref='1'/><nd ref='2'/>"
                 "<tag k='highway' v='residential'/></way></osm>")
    with pytest.raises(InputError) as e:  # `map render roads.osm --format lanelet2`
        read_vector_map(p, "lanelet2")
    # before: "the map has no features of any class in [...] (empty map)"
    assert "1 ways tagged highway=" in str(e.value) and "--format osm" in str(e.value), str(e.value)


# --- bc.localize with a bitmask PNG read as colour (cv2.imread without IMREAD_UNCHANGED), or HWC -------
def test_localize_names_a_bitmask_read_as_colour_and_a_channels_last_stack(tmp_path):
    import cv2

    import bevclassic as bc
    from conftest import REPO

    png = str(REPO / "maps" / "demo_town.png")
    bounds = json.loads((REPO / "maps" / "demo_town.json").read_text())["bounds"]
    bits = cv2.imread(png, cv2.IMREAD_UNCHANGED)
    town = bc.as_map(bits, resolution=0.5, bounds=bounds)
    query = bc.render_query(town, bc.Pose2D(301.0, 272.0, 1.2)).to_bitmask()
    colour = cv2.imread(png)  # the README's call without the flag: (1200, 1200, 3), the bits in each channel
    with pytest.raises(ValueError) as e:
        bc.localize(query, colour, resolution=0.5, bounds=bounds)
    # before: "map: a (C, H, W) stack needs C = 6 layers (one per class of (...)), got 1200"
    assert "map: got an (H, W, 3) array" in str(e.value) and "cv2.IMREAD_UNCHANGED" in str(e.value), str(e.value)
    hwc = np.moveaxis(bc.render_query(town, bc.Pose2D(301.0, 272.0, 1.2)).layers, 0, -1)  # (200, 200, 6)
    with pytest.raises(ValueError) as e:
        bc.localize(hwc, bits, resolution=0.5, bounds=bounds)
    assert "query: got an (H, W, C) array of shape (200, 200, 6)" in str(e.value) and "np.moveaxis" in str(e.value)
    assert bc.localize(np.moveaxis(hwc, -1, 0), bits, resolution=0.5, bounds=bounds,
                       window=(50, 50, 550, 550)).ok  # as the message says


# --- bc.render_query with a tuple pose or a bitmask array: named, not an AttributeError ----------------
def test_render_query_names_a_pose_or_map_of_the_wrong_type():
    import bevclassic as bc

    bits = np.ones((400, 400), np.uint8)
    town = bc.as_map(bits, resolution=0.5, bounds=(0, 0, 200, 200))
    # before: "AttributeError: 'tuple' object has no attribute 'matrix'" / "... 'numpy.ndarray' object has no
    # attribute 'resolution'"
    with pytest.raises(TypeError, match=r"pose must be a bc.Pose2D\(x, y, yaw\), got tuple"):
        bc.render_query(town, (100.0, 100.0, 0.0))
    with pytest.raises(TypeError, match=r"map must be a bc.MapRaster, got ndarray.*bc.as_map"):
        bc.render_query(bits, bc.Pose2D(100.0, 100.0, 0.0))
    assert bc.render_query(town, bc.Pose2D(100.0, 100.0, 0.0)).valid.all()


# --- validate --preset lidar on a dataset without lidar: eval refuses it, so validate says so -----------
def test_validate_with_a_preset_whose_segmenter_the_samples_cannot_feed_is_invalid(tmp_path, capsys):
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=33, samples=2, town_size_m=800.0)  # queries only, no sensors
    d = str(tmp_path / "d")
    # before: "format v1, valid", while `eval d --preset lidar` refused every sample before localizing
    assert main(["validate", d, "--preset", "lidar"]) == 1
    err = capsys.readouterr().err
    assert "key 'sensors'" in err and "segmenter 'lidar' needs sensors.lidar, which 2 of 2 sample(s) lack" in err
    assert "nothing was localized" not in err and "eval with this config would localize nothing" in err, err
    assert main(["validate", d, "--preset", "lidar", "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["valid"] is False
    assert main(["validate", d]) == 0  # the default preset's auto segmenter takes the queries


# --- fix17: the review's findings (/work/wt/review17_findings.md) ---------------------------------------
def _two_sweeps(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("a", "c"):
        pts = rng.uniform(-20, 20, (500, 4)).astype(np.float32)
        pts[:, 2] = 0.0
        pts[:, 3] = 0.5
        pts.tofile(tmp_path / f"{name}.bin")


def test_a_second_bev_into_a_folder_being_written_is_refused_before_it_builds_its_bev(tmp_path, monkeypatch,
                                                                                       capsys):
    import bevclassic.cli.bev as bev
    from bevclassic.cli import main

    _two_sweeps(tmp_path)
    out = tmp_path / "o"
    argv = ["--format", "kitti_bin", "-q", "--out", str(out)]
    import bevclassic.registry as registry

    real_create, real_write, built, second = registry.create, bev._write, [], {}

    def create(*a, **k):
        seg = real_create(*a, **k)
        build = seg.build

        def counted(inputs):
            built.append(inputs.sensors["lidar"])
            return build(inputs)
        object.__setattr__(seg, "build", counted)
        return seg

    def write(*a, **k):  # the first run, writing its pictures: a second one starts into the same folder
        if not second:
            second["rc"] = main(["bev", str(tmp_path / "c.bin"), *argv])
            second["err"] = capsys.readouterr().err
        return real_write(*a, **k)

    monkeypatch.setattr(registry, "create", create)
    monkeypatch.setattr(bev, "_write", write)
    assert main(["bev", str(tmp_path / "a.bin"), *argv]) == 0
    # before: the second loaded c.bin and built its BEV, and was refused only then
    assert second["rc"] == 1 and "in use by another run" in second["err"], second
    assert f"pid {os.getpid()}" in second["err"] and built == ["a.bin"], built
    assert json.loads((out / "bev.json").read_text())["id"] == "a"


def test_a_dataset_writer_never_closed_releases_its_folder_when_collected(tmp_path):
    import gc

    from bevclassic.dataset import DatasetWriter, read_jsonl

    d = tmp_path / "d"

    def build():  # the docstring's `w = DatasetWriter(...) ... w.close()`, raising in between
        w = DatasetWriter(d)
        w.add_sample({"id": "a", "map": "maps/m.png", "query": "queries/a.png"})
        raise ValueError("the user's code")

    with pytest.raises(ValueError):
        build()
    gc.collect()
    # before: "d is in use by another run (pid <this process>)" until the process exited
    w = DatasetWriter(d, overwrite=True)
    w.add_sample({"id": "b", "map": "maps/m.png", "query": "queries/b.png"})
    w.close()
    assert [s["id"] for _, s in read_jsonl(d / "samples.jsonl")] == ["b"]


def test_reading_a_dataset_never_writes_into_its_write_lock(tmp_path):
    from bevclassic._io import lock_holder
    from bevclassic.dataset import WRITE_LOCK, Dataset, DatasetWriter
    from bevclassic.errors import DatasetError

    d = tmp_path / "d"
    w = DatasetWriter(d)
    w.add_sample({"id": "a", "map": "maps/m.png", "query": "queries/a.png"})
    assert lock_holder(d / WRITE_LOCK)["pid"] == os.getpid()
    w._f.close()  # the build dies (the lock goes with its process)
    w._release()
    lock = d / WRITE_LOCK
    os.utime(lock, ns=(1_000_000_000, 1_000_000_000))
    with pytest.raises(DatasetError, match="did not finish"):
        Dataset(d)
    # before: the reader took the writer's exclusive lock and wrote (then emptied) its own record there
    assert os.stat(lock).st_mtime_ns == 1_000_000_000 and lock.read_text() == ""
    assert lock_holder(lock) is None
    os.chmod(lock, 0o444)  # a reader that cannot write the lock file still tells a running build
    fd = os.open(lock, os.O_RDONLY)
    try:
        from bevclassic._io import take_lock

        assert take_lock(fd)  # exclusive on a read-only descriptor: a writer of another user
        with pytest.raises(DatasetError, match="being written now"):
            Dataset(d)
    finally:
        os.close(fd)


def test_a_folder_holding_only_another_commands_lock_is_an_empty_folder_to_every_command(tmp_path):
    from bevclassic._io import LOCK_NAMES, check_own_folder
    from bevclassic.dataset import DatasetWriter
    from bevclassic.evaluation import check_run_folder

    for name in LOCK_NAMES:
        d = tmp_path / name.strip(".")
        d.mkdir()
        (d / name).write_text("")  # a run of that command stopped before it wrote anything
        # before: "folder is not empty and is not a bevclassic run folder (... it holds .localize.lock)"
        check_run_folder(d)
        check_own_folder(d, "bev.json", "bev output folder")
        check_own_folder(d, "bundle.json", "localize bundle")
        DatasetWriter.check_target(d)
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="it holds notes.txt"):
        check_run_folder(tmp_path / "x")


@pytest.mark.parametrize("name, what", [(".write.lock", "a dataset's write lock"),
                                        (".bev.lock", "a bev folder's lock"), ("run.lock", "a run folder's lock")])
def test_a_lock_error_names_whose_lock_it_is(tmp_path, name, what):
    from bevclassic._io import FolderLock

    os.mkfifo(tmp_path / name)
    with pytest.raises(InputError) as e:
        FolderLock(tmp_path, name=name)
    assert f"{what} is a plain file" in str(e.value), str(e.value)


@pytest.mark.parametrize("kind", ["fifo", "link", "folder"])
def test_synth_refuses_a_write_lock_that_is_no_file_before_it_builds_the_town(tmp_path, capsys, monkeypatch, kind):
    import bevclassic.synth as synth
    from bevclassic.cli import main

    d = tmp_path / "d"
    d.mkdir()
    if kind == "fifo":
        os.mkfifo(d / ".write.lock")
    elif kind == "link":
        (tmp_path / "elsewhere").write_text("")
        os.symlink(tmp_path / "elsewhere", d / ".write.lock")
    else:
        (d / ".write.lock").mkdir()
    built = []

    def make_town(*a, **k):
        built.append(a)
        raise AssertionError("built")

    monkeypatch.setattr(synth, "make_town", make_town)
    rc = main(["synth", "--out", str(d), "--samples", "1", "--town-size", "800", "-q"])
    err = capsys.readouterr().err
    # before: the town was built first, and the writer failed on its lock only then
    assert rc != 0 and not built and ".write.lock" in err and "a dataset's write lock" in err, err


def test_geometry_collection_errors_name_the_path_in_the_file(tmp_path):
    from bevclassic.vector import read_vector_map

    def key_of(doc, name="m.geojson"):
        p = tmp_path / name
        p.write_text(json.dumps(doc))
        with pytest.raises(InputError) as e:
            read_vector_map(p, "geojson", default_class="drivable_area")
        return e.value.key

    assert key_of({"type": "GeometryCollection", "geometries": 3}) == "geometries"
    assert key_of({"type": "GeometryCollection", "geometries": [{"type": "Polygon", "coordinates": []}]}) \
        == "geometries[0].coordinates"
    nested = {"type": "GeometryCollection", "geometries": [{"type": "GeometryCollection", "geometries": {}}]}
    assert key_of({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": nested}]}) == "features[0].geometry.geometries[0].geometries"
    assert key_of({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"dashed": "yes"}, "geometry": {"type": "GeometryCollection", "geometries": [
            {"type": "LineString", "coordinates": [[0, 0], [1, 1]]}]}}]}) == "features[0].properties.dashed"
    assert key_of({"type": "Polygon", "coordinates": []}) == "coordinates"


def test_a_second_dataset_writer_without_overwrite_is_told_the_first_runs_not_to_overwrite(tmp_path):
    from bevclassic._io import FolderLockedError
    from bevclassic.dataset import DatasetWriter

    w = DatasetWriter(tmp_path / "d")
    with pytest.raises(FolderLockedError, match="in use by another run"):
        DatasetWriter(tmp_path / "d")
    w.close()


def test_a_bev_stopped_inside_its_camera_pictures_lists_those_written(tmp_path, monkeypatch):
    import bevclassic.cli.bev as bev
    from bevclassic.cli import main

    _two_sweeps(tmp_path)
    real_load = bev._load_input

    def load(args):  # a sample with cameras (the camera hook below stands for bevclassic.camera's)
        inputs, name = real_load(args)
        inputs.sensors["cameras"] = [{"image": "front.jpg"}]
        return inputs, name

    def panels(inputs, out, **k):  # Ctrl-C after the first camera picture
        (out / "camera_front.png").write_bytes(b"png")
        raise KeyboardInterrupt

    monkeypatch.setattr(bev, "_load_input", load)
    monkeypatch.setattr(bev, "_camera_hooks", lambda: (None, panels))
    out = tmp_path / "o"
    assert main(["bev", str(tmp_path / "a.bin"), "--format", "kitti_bin", "-q", "--out", str(out)]) == 130
    # before: camera_front.png was listed by nobody, so no later run removed it
    assert "camera_front.png" in json.loads((out / "bev.json").read_text())["files"]
    monkeypatch.undo()
    assert main(["bev", str(tmp_path / "c.bin"), "--format", "kitti_bin", "-q", "--out", str(out)]) == 0
    assert not (out / "camera_front.png").exists()
