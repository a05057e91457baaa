"""Session 24, probe24: a demanding user's findings, each with the test that failed before its fix."""
from __future__ import annotations

import bz2
import gzip
import json
import math

import numpy as np
import pytest

from bevclassic.cli import main as cli_main
from bevclassic.errors import ConfigError, DatasetError, InputError


# --- a channel weight is a number: "0.5" and True are not -----------------------------------------------
@pytest.mark.parametrize("weights, words", [
    ({"drivable_area": "0.5"}, "drivable_area: weight must be a finite number >= 0, got '0.5'"),  # was 0.5
    ({"drivable_area": True}, "drivable_area: weight must be a finite number >= 0, got True"),  # was 1.0
    ({"drivable_area": None}, "drivable_area: weight must be a finite number >= 0, got None"),  # a TypeError
    ({"drivable_area": float("nan")}, "weight must be a finite number >= 0, got nan"),
    ({"drivable_area": -1}, "weight must be a finite number >= 0, got -1"),
    ([["drivable_area", 1.0]], "must map channel names to weights"),  # an AttributeError ('items')
    ({3: 1.0}, "a channel name is a string of class names, got 3"),  # an AttributeError ('startswith')
])
def test_channel_weights_must_be_numbers(weights, words):
    from bevclassic.retrieval._features import parse_channels

    with pytest.raises(ConfigError) as e:
        parse_channels(weights, where="retriever[pyramid].channels")
    assert words in str(e.value) and "retriever[pyramid].channels" in str(e.value)
    specs = parse_channels({"drivable_area": np.float32(0.5), "edge:divider": 2, "walkway": 0})
    assert [(s.name, s.weight) for s in specs] == [("drivable_area", 0.5), ("edge:divider", 2.0)]


def test_a_retriever_config_built_in_python_with_a_text_weight_is_refused():
    # a config read from a file or --set converts text to numbers first (config._coerce, as every float option);
    # a Config dataclass built in Python reaches parse_channels as it is
    from bevclassic.retrieval.pyramid import PyramidRetriever

    with pytest.raises(ConfigError, match=r"retriever\[pyramid\].channels.drivable_area: weight must be a finite"):
        PyramidRetriever(PyramidRetriever.Config(channels={"drivable_area": "1.0", "divider": 1.0}))


# --- one parser of a map's georeference sidecar: the index command reads it as the dataset reader does ------
@pytest.mark.parametrize("sidecar, key, words", [
    ({"bounds": [0, 0, 100, 100]}, "resolution_m", "missing required key"),  # was "must be a finite number, got None"
    ({"resolution_m": 0.5}, "bounds", "missing required key"),  # was "bounds must be 4 finite numbers ..., got None"
    ({"resolution_m": 0.5, "bounds": [0, 0, "100", 100]}, "bounds[2]", "must be a finite number, got '100'"),
    ({"resolution_m": 0.5, "bounds": [100, 0, 0, 100]}, "bounds", "needs x_max > x_min"),
])
def test_index_and_the_dataset_reader_say_the_same_of_a_bad_sidecar(tmp_path, capsys, sidecar, key, words):
    from bevclassic.dataset import Dataset, DatasetWriter
    from bevclassic.raster import CLASSES, MapRaster, write_bitmask_png
    from bevclassic.geometry import MapFrame

    png = tmp_path / "town.png"
    write_bitmask_png(png, np.zeros((len(CLASSES), 200, 200), bool))
    png.with_suffix(".json").write_text(json.dumps(sidecar))
    assert cli_main(["index", str(png), "--out", str(tmp_path / "town.npz")]) == 1
    err = capsys.readouterr().err
    assert f"town.json, key '{key}': {words}" in err, err
    # the dataset reader's words for the same sidecar
    frame = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)
    with DatasetWriter(tmp_path / "ds", classes=CLASSES) as w:
        w.add_map("town", MapRaster(np.zeros((len(CLASSES), 200, 200), bool), CLASSES, frame))
    (tmp_path / "ds" / "maps" / "town.json").write_text(json.dumps(sidecar))
    with pytest.raises(DatasetError) as e:
        Dataset(tmp_path / "ds").map_frame("maps/town.png")
    assert e.value.key == key and words in str(e.value)


# --- a compressed .osm is scanned as a plain one: coordinates with an exponent, the editor's deletions ------
def _josm(lat3: str = "60.1710", mark: str = "visible='true'") -> bytes:
    return ("<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6' generator='JOSM'>\n"
            "  <node id='1' lat='60.1700' lon='24.9400' />\n  <node id='2' lat='60.1700' lon='24.9420' />\n"
            f"  <node id='3' lat='{lat3}' lon='24.9400' />\n  <node id='4' lat='60.1710' lon='24.9420' />\n"
            "  <way id='10'><nd ref='1' /><nd ref='2' /><tag k='highway' v='residential' /></way>\n"
            f"  <way id='11' {mark}><nd ref='3' /><nd ref='4' /><tag k='highway' v='residential' /></way>\n"
            "</osm>\n").encode()


@pytest.mark.parametrize("suffix, pack", [(".osm", bytes), (".osm.gz", gzip.compress), (".OSM.BZ2", bz2.compress)])
def test_compressed_osm_with_an_overflowing_coordinate_is_refused_naming_its_line(tmp_path, suffix, pack):
    pytest.importorskip("osmium")
    from bevclassic.vector import read_vector_map

    p = tmp_path / f"town{suffix}"
    p.write_bytes(pack(_josm(lat3="1e999")))
    # libosmium reads 1e999 as 0.0: the way ran to the equator, a 6700 km map, without a word
    with pytest.raises(InputError) as e:
        read_vector_map(p)
    assert e.value.line == 5 and e.value.key == "node 3.lat" and "out of range, got '1e999'" in str(e.value)
    p.write_bytes(pack(_josm(lat3="abc")))  # libosmium's own refusal, located in the decompressed text
    with pytest.raises(InputError) as e:
        read_vector_map(p)
    assert e.value.line == 5 and e.value.key == "node 3.lat" and "wrong format for coordinate" in str(e.value)


@pytest.mark.parametrize("suffix, pack", [(".osm.gz", gzip.compress), (".osm.bz2", bz2.compress)])
def test_compressed_osm_skips_what_the_editor_deleted(tmp_path, suffix, pack):
    pytest.importorskip("osmium")
    from bevclassic.vector import read_vector_map

    p = tmp_path / f"town{suffix}"  # JOSM saves .osm.gz and .osm.bz2 with its unsent deletions as plain .osm
    p.write_bytes(pack(_josm(mark="action='delete' visible='true'")))
    vm = read_vector_map(p)
    assert [f.id for f in vm.features] == ["way 10"]  # way 11 was drawn as a road
    assert any("1 elements deleted in the editor" in n for n in vm.notes)


def test_a_gz_that_is_not_gzip_is_left_to_libosmium(tmp_path):
    pytest.importorskip("osmium")
    from bevclassic.vector import read_vector_map

    cut = tmp_path / "cut.osm.gz"
    cut.write_bytes(gzip.compress(_josm())[:120])  # cut short: libosmium's gzip error, not Python's EOFError
    with pytest.raises(InputError, match="cannot read OSM data"):
        read_vector_map(cut)
    plain = tmp_path / "plain.osm.gz"  # zlib reads uncompressed data behind a .gz name, Python's gzip does not
    plain.write_bytes(_josm())
    assert [f.id for f in read_vector_map(plain).features] == ["way 10", "way 11"]


# --- dataset av2 --history lists the previous sweeps as sensors.lidar_history --------------------------
def _av2_log(root):
    """tests/test_builders.py's log with 3 sweeps of 60 points (the reader wants 50), the first 10 (k + 1) m straight
    ahead of the sweep."""
    from test_builders import _av2_log as log

    log(root, 3, lambda k: np.c_[np.linspace(10.0 * (k + 1), 30.0 * (k + 1), 60), np.zeros(60), np.zeros(60)])


def test_av2_history_lists_the_previous_sweeps_for_the_lidar_segmenter(tmp_path):
    from bevclassic.builders import build_av2
    from bevclassic.dataset import validate_dataset
    from bevclassic.segmentation.lidar import load_sweeps

    _av2_log(tmp_path / "log")
    assert cli_main(["dataset", "av2", str(tmp_path / "log"), "--lidar", "derived", "--history", "2",
                     "--out", str(tmp_path / "ds")]) == 0
    ds, errors, _ = validate_dataset(tmp_path / "ds")
    assert errors == []
    a, b, c = ds
    assert "lidar_history" not in a.sensors  # the first sweep has none before it
    assert [h["lidar"] for h in c.sensors["lidar_history"]] == ["sensors/log/1000.npz", "sensors/log/1100.npz"]
    assert [h["lidar"] for h in b.sensors["lidar_history"]] == ["sensors/log/1000.npz"]
    # each earlier sweep where the log's poses put it: its first point, 10 (k + 1) m ahead of sweep k,
    # lands at the world point it was seen at
    sweeps = load_sweeps(c.sensors, ds.root, max_history=8)
    assert len(sweeps) == 3
    for k, (cloud, rel) in zip((2, 1, 0), sweeps):  # the current sweep, then the most recent first
        world = c.pose @ rel
        x, y = world.transform(cloud.xyz[:, :2])[0]
        assert (x, y) == pytest.approx((1100 + 5 * k + 10 * (k + 1) * math.cos(0.1 * k),
                                        1006 + 10 * (k + 1) * math.sin(0.1 * k)), abs=1e-4)
    # the query history frames stay, at the same relative poses
    assert [(h.rel_pose.x, h.rel_pose.y, h.rel_pose.yaw) for h in c.history] == [
        pytest.approx((r["x"], r["y"], r["yaw"])) for r in (h["rel_pose"] for h in c.sensors["lidar_history"])]
    s = build_av2(tmp_path / "log", tmp_path / "ds0", lidar="derived", history=0)
    assert s.samples == 3 and all("lidar_history" not in x.sensors for x in validate_dataset(tmp_path / "ds0")[0])


# --- map render: a bad --res / --window is a usage error (exit 2), as the README's exit codes say ----------
@pytest.mark.parametrize("args, words", [
    (["--window", "100", "100", "0", "0"], "inverted or empty"),
    (["--window", "nan", "0", "100", "100"], "window must be 4 finite numbers (x_min, y_min, x_max, y_max), got"),
    (["--window", "5000", "5000", "5100", "5100"], "lies wholly outside the map (bounds [0.0, 0.0, 600.0, 600.0])"),
    (["--res", "0"], "must be a positive number"),
])
def test_map_render_bad_window_or_resolution_exits_2(tmp_path, capsys, args, words):
    from pathlib import Path

    demo = Path(__file__).resolve().parents[1] / "maps" / "demo_town.geojson"
    out = tmp_path / "m.png"
    assert cli_main(["map", "render", str(demo), *args, "--out", str(out)]) == 2  # was 1, "failed"
    err = capsys.readouterr().err
    assert words in err and "'--" in err and err.count("window must be") <= 1, err  # was said twice
    assert not out.exists()


# --- bevclassic index says "up to date" only of an index whose bytes check out -------------------------
def flip_index_bytes(npz, n: int = 64, member: str = "final.npy") -> bytes:
    """Invert ``n`` bytes in the middle of a map index file's ``member`` (a stored .npy); the file's bytes before."""
    import zipfile

    good = npz.read_bytes()
    with zipfile.ZipFile(npz) as z:
        info = z.getinfo(member)
        at = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.file_size // 2
    raw = bytearray(good)
    raw[at:at + n] = bytes(b ^ 0xFF for b in raw[at:at + n])
    npz.write_bytes(bytes(raw))
    return good


def test_index_rebuilds_a_cached_index_whose_bytes_changed_on_disk(tmp_path, capsys):
    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "3", "--level", "clean",
                     "--town-size", "600", "-q"]) == 0
    assert cli_main(["index", str(tmp_path / "d")]) == 0
    (npz,) = (tmp_path / "d" / ".cache" / "index").glob("*.npz")
    good = flip_index_bytes(npz)  # the middle of the finest level's array
    capsys.readouterr()
    assert cli_main(["index", str(tmp_path / "d")]) == 0
    out, err = capsys.readouterr()
    assert "member final.npy fails its CRC check" in err and "rebuilding" in err, (out, err)  # was "up to date"
    assert "built in" in out and npz.read_bytes() == good
    assert cli_main(["index", str(tmp_path / "d")]) == 0 and "up to date" in capsys.readouterr().out


# --- eval into a folder of another tool's predictions: a huge line is not read whole ---------------------
def test_scan_for_foreign_lines_reads_no_line_past_the_readers_cap(tmp_path, monkeypatch):
    import tracemalloc

    from bevclassic import evaluation as E

    import bevclassic._io as IO

    for mod in (E, IO):  # the readers' 64 MB, scaled down (the scan reads through _io.raw_lines)
        monkeypatch.setattr(mod, "MAX_LINE_BYTES", 2 ** 20)
    p = tmp_path / "predictions.jsonl"
    with open(p, "wb") as f:
        f.write(b'{"id": "x", "pad": "' + b"a" * (24 * 2 ** 20) + b'"}\n')
    tracemalloc.start()
    assert E._holds_foreign_lines(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 4 * 2 ** 20, peak  # was 48 MB: the line and its strip()ped copy (a 400 MB line: 895 MB RSS)
    ours = tmp_path / "ours.jsonl"
    ours.write_text('{"id": "a", "sample_digest": "1"}\n\n{"id": "b", "sample_digest": "2"}\n')
    assert not E._holds_foreign_lines(ours)
    ours.write_text('{"id": "a", "sample_digest": "1"}\n{"id": "b"}\n')
    assert E._holds_foreign_lines(ours)


# --- a small JSON file (dataset header, sidecar, settings) above its size is refused unread --------------
def test_a_dataset_header_holding_the_samples_is_refused_unread(tmp_path, monkeypatch, capsys):
    import bevclassic.dataset.reader as R

    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "3", "--level", "clean",
                     "--town-size", "600", "-q"]) == 0
    header = json.loads((tmp_path / "d" / "dataset.json").read_text())
    sample = json.loads((tmp_path / "d" / "samples.jsonl").read_text().splitlines()[0])
    # the samples written into dataset.json (as a JSON array, beside the header's keys): 1,000,000 of them
    # (329 MB) took 1.6 GB and 26 s, then validate called the dataset valid with the one samples.jsonl line
    big = dict(header, samples=[sample] * 4000)
    (tmp_path / "d" / "dataset.json").write_text(json.dumps(big))
    assert (tmp_path / "d" / "dataset.json").stat().st_size > 2 ** 20
    monkeypatch.setattr(R, "SMALL_JSON_BYTES", 2 ** 20, raising=False)  # the 16 MiB cap, scaled down
    capsys.readouterr()
    assert cli_main(["validate", str(tmp_path / "d")]) == 1
    out, err = capsys.readouterr()
    err += out
    assert "dataset.json" in err and "the samples go in samples.jsonl" in err, err
    (tmp_path / "d" / "dataset.json").write_text(json.dumps(header))
    assert cli_main(["validate", str(tmp_path / "d")]) == 0


def test_load_json_refuses_a_file_above_max_bytes_unread(tmp_path):
    from bevclassic._io import SMALL_JSON_BYTES, load_json

    p = tmp_path / "town.json"
    p.write_text(json.dumps({"resolution_m": 0.5, "bounds": [0, 0, 100, 100], "pad": "x" * 2000}))
    assert load_json(p, max_bytes=4096)["resolution_m"] == 0.5
    with pytest.raises(DatasetError, match=r"town.json: \d+ bytes, above the 1024 bytes such a file holds \(why\)"):
        load_json(p, max_bytes=1024, too_big="why", error=DatasetError)
    assert SMALL_JSON_BYTES >= 2 ** 20  # a p_2m table (130 KB) and any header fit


# --- localize: the decision's value stands in the column of the other lines' values ---------------------
@pytest.mark.parametrize("extra, decision", [([], "ACCEPT"), (["--set", "calibration=none"], "UNRATED")])
def test_localize_lines_up_its_decision_with_the_other_values(tmp_path, capsys, extra, decision):
    assert cli_main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "3", "--level", "clean",
                     "--town-size", "600", "-q"]) == 0
    sid = json.loads((tmp_path / "d" / "samples.jsonl").read_text().splitlines()[0])["id"]
    capsys.readouterr()
    assert cli_main(["localize", str(tmp_path / "d"), "--id", sid, "--out", str(tmp_path / "b"), *extra]) == 0
    lines = capsys.readouterr().out.splitlines()
    head = next(ln for ln in lines if ln.startswith(f"  {decision} "))
    pose = next(ln for ln in lines if ln.startswith("  pose "))
    def column(line: str) -> int:  # where the value after the label starts
        return len(line) - len(line[2:].split(None, 1)[1])

    assert column(head) == column(pose) == 12, (head, pose)  # UNRATED's stood one further right


# --- a run's CPU per query that holds its map index's build is said to hold it --------------------------
def test_eval_and_eval_compare_say_when_cpu_per_query_holds_an_index_build(tmp_path, capsys):
    d = tmp_path / "d"
    # 6 samples: the second run's CRC check of the cached index (~25 ms on a loaded machine) stays below the
    # note's 20 ms a query, the first run's build (~0.7 s) above it
    assert cli_main(["synth", "--out", str(d), "--samples", "6", "--seed", "3", "--level", "clean",
                     "--town-size", "600", "-q"]) == 0
    capsys.readouterr()
    assert cli_main(["eval", str(d), "--out", str(tmp_path / "first"), "--no-plots", "-q"]) == 0
    first = capsys.readouterr().out
    assert cli_main(["eval", str(d), "--out", str(tmp_path / "second"), "--no-plots", "-q"]) == 0
    second = capsys.readouterr().out
    m1, m2 = (json.loads((tmp_path / r / "metrics.json").read_text()) for r in ("first", "second"))
    index1, index2 = (m["timing"]["stage_mean_ms"]["index"] for m in (m1, m2))
    # the first built the map's index, the second read it from the cache (and checked its bytes: 0.02 s here)
    assert index1 > 3 * index2, (index1, index2)
    line1 = next(ln for ln in first.splitlines() if "CPU per query" in ln)
    line2 = next(ln for ln in second.splitlines() if "CPU per query" in ln)
    assert f"(with building or loading map indexes, once per map: {index1:.0f} ms a query of wall time)" in line1, line1
    assert "building" not in line2, line2
    assert cli_main(["eval-compare", str(tmp_path / "first"), str(tmp_path / "second")]) == 0
    err = capsys.readouterr().err
    assert f"the CPU ms/query of first ({index1:.0f} ms a query of wall time) includes building or loading map indexes" in err
    assert cli_main(["eval-compare", str(tmp_path / "second"), str(tmp_path / "second")]) == 2  # given twice
    capsys.readouterr()


# --- eval says when a shared map's index could not be saved (a full disk) -------------------------------
def test_eval_says_when_a_map_index_could_not_be_saved(tmp_path, monkeypatch):
    import errno

    import bevclassic as bc
    from bevclassic import mapindex

    d = tmp_path / "d"
    assert cli_main(["synth", "--out", str(d), "--samples", "2", "--seed", "3", "--level", "clean",
                     "--town-size", "600", "-q"]) == 0

    def full(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(mapindex, "save_index", full)
    notes: list[str] = []
    run = bc.evaluate(d, tmp_path / "r", plots=False, on_note=notes.append)
    assert run.metrics["n_samples"] == 2  # localized all the same, from the index built in memory
    unsaved = [n for n in notes if "map index of maps/town.png: built, but not saved" in n]
    assert len(unsaved) == 1 and "the next run builds it again" in unsaved[0], notes  # was said nowhere
    monkeypatch.undo()
    notes.clear()
    bc.evaluate(d, tmp_path / "r2", plots=False, on_note=notes.append)
    assert not [n for n in notes if "not saved" in n], notes
    assert list((d / ".cache" / "index").glob("town-*.npz"))


# --- bc.localize: a map or query stack holding NaN says how many and where ----------------------------------
@pytest.mark.parametrize("what", ["map", "query"])
def test_a_stack_holding_nan_is_refused_naming_the_first_one(what):
    import bevclassic as bc

    stack = np.zeros((len(bc.CLASSES), 400, 400), np.float32)
    stack[0, 190:210, :] = 1.0
    stack[0, :, 100:115] = 1.0
    world = bc.MapRaster(stack.astype(bool), bc.CLASSES, bc.MapFrame((0.0, 0.0, 200.0, 200.0), 0.5))
    query = bc.render_query(world, bc.Pose2D(60.0, 100.0, 0.3)).layers.copy()
    bad = stack if what == "map" else query
    bad[2, 5, 7] = np.nan
    bad[4, 9, 9] = np.nan
    with pytest.raises(ValueError) as e:
        bc.localize(query, stack, resolution=0.5, bounds=(0, 0, 200, 200))
    # was "a (C, H, W) stack must hold values in [0, 1], got nan to nan"
    assert f"{what}: a (C, H, W) stack must hold values in [0, 1]; it holds 2 NaN value(s) (the first at layer 2 " \
           f"(walkway), row 5, column 7)" in str(e.value), str(e.value)


def test_a_query_valid_of_another_shape_is_named_as_the_argument():
    import bevclassic as bc

    m = np.zeros((len(bc.CLASSES), 400, 400), bool)
    m[0, 190:210, :] = True
    world = bc.MapRaster(m, bc.CLASSES, bc.MapFrame((0.0, 0.0, 200.0, 200.0), 0.5))
    q = bc.render_query(world, bc.Pose2D(60.0, 100.0, 0.3)).to_bitmask()
    with pytest.raises(ValueError, match=r"the validity mask \(query_valid\) is \(10, 10\), the query \(200, 200\)"):
        bc.localize(q, m, resolution=0.5, bounds=(0, 0, 200, 200), query_valid=np.ones((10, 10), bool))
    # was "valid mask shape (10, 10) != frame shape (200, 200)"; a list of lists is a mask too
    r = bc.localize(q, m, resolution=0.5, bounds=(0, 0, 200, 200), query_valid=np.ones((200, 200), bool).tolist())
    assert r.ok


def test_localize_of_a_query_declined_before_retrieval_prints_no_none(tmp_path, capsys):
    import cv2

    d = tmp_path / "d"
    assert cli_main(["synth", "--out", str(d), "--samples", "1", "--seed", "3", "--level", "clean",
                     "--town-size", "600", "-q"]) == 0
    s = json.loads((d / "samples.jsonl").read_text().splitlines()[0])
    q = cv2.imread(str(d / s["query"]), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(d / s["query"]), np.zeros_like(q))  # nothing in view: declined by the retrieval
    capsys.readouterr()
    assert cli_main(["localize", str(d), "--id", s["id"], "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "not localized: retrieval: query has no structure" in out
    assert "top-1 cell none (no cell was ranked)" in out and "None" not in out, out  # was "top-1 cell None"
    title = json.loads((tmp_path / "b" / "bundle.json").read_text())["title"]  # the composite's, whole
    assert "top-1 cell none (truth " in title[0] and "None" not in title[0], title


# --- a run in which no query was scored draws no blank score grids ---------------------------------------
def test_a_run_of_declined_queries_draws_no_blank_score_heatmaps(tmp_path):
    import cv2

    import bevclassic as bc

    d = tmp_path / "d"
    assert cli_main(["synth", "--out", str(d), "--samples", "2", "--seed", "3", "--level", "clean",
                     "--town-size", "600", "-q"]) == 0
    for line in (d / "samples.jsonl").read_text().splitlines():
        q = d / json.loads(line)["query"]
        cv2.imwrite(str(q), np.zeros_like(cv2.imread(str(q), cv2.IMREAD_UNCHANGED)))
    run = bc.evaluate(d, tmp_path / "r")
    assert run.metrics["splits"]["overall"]["n_ok"] == 0
    # every line's cell_scores is all null: two empty grids beside colour bars of -0.1 to 0.1 were drawn
    assert not (tmp_path / "r" / "score_heatmaps.png").exists()
    assert "score_heatmaps.png" not in (tmp_path / "r" / "report.md").read_text()
    assert (tmp_path / "r" / "error_cdf.png").exists()  # "no pose among the 2 samples": a statement, drawn


def test_score_grid_of_finite_and_null_cells():
    from bevclassic.plots import _score_grid

    assert _score_grid([[None, None], [None, None]]) is None
    g = _score_grid([[None, 0.5], [float("inf"), 0.25]])
    assert g.shape == (2, 2) and np.isnan(g[0, 0]) and np.isnan(g[1, 0]) and g[1, 1] == 0.25


# --- bev says how many sweeps its points came from ----------------------------------------------------
def test_bev_of_a_sample_with_lidar_history_says_its_sweeps(tmp_path, capsys):
    d = tmp_path / "d"
    assert cli_main(["synth", "--out", str(d), "--samples", "1", "--seed", "3", "--sensors", "lidar", "--frames",
                     "3", "--town-size", "600", "-q"]) == 0
    sid = json.loads((d / "samples.jsonl").read_text().splitlines()[0])["id"]
    capsys.readouterr()
    assert cli_main(["bev", str(d), "--id", sid, "--out", str(tmp_path / "b")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert " points of 3 sweeps, " in first, first  # the two sensors.lidar_history sweeps and its own
    assert json.loads((tmp_path / "b" / "bev.json").read_text())["sweeps"] == 3
    assert cli_main(["bev", str(d), "--id", sid, "--out", str(tmp_path / "b1"), "--history", "0"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert " points, " in first and "sweeps" not in first, first
    assert json.loads((tmp_path / "b1" / "bev.json").read_text())["sweeps"] == 1
