"""Session 19's probe (eval/results/probe19_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file and key, or the right result)."""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from bevclassic.errors import InputError

DATA = Path(os.environ.get("BEVCLASSIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
KARLSRUHE = DATA / "lanelet2-karlsruhe" / "mapping_example.osm"

_SQUARE = [[24.94, 60.17], [24.95, 60.17], [24.95, 60.175], [24.94, 60.175], [24.94, 60.17]]


def _collection(tmp_path, *features, name="m.geojson"):
    p = tmp_path / name
    p.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": props, "geometry": geom} for props, geom in features]}))
    return p


# --- GeoJSON: what is skipped decides nothing; a bad lon/lat position is named -----------------------
def test_geojson_skipped_layers_do_not_decide_degrees_or_the_projection(tmp_path):
    from bevclassic.vector.geojson import read_geojson

    road = ({"layer": "drivable_area"}, {"type": "Polygon", "coordinates": [_SQUARE]})
    alone = read_geojson(_collection(tmp_path, road, name="alone.geojson"))
    # a building of another town (skipped) made the file span 15 degrees: read as metres, a 0 m x 0 m map
    far = ({"layer": "building"}, {"type": "Polygon", "coordinates": [[[10, 50], [10.001, 50], [10.001, 50.001],
                                                                     [10, 50]]]})
    poi = ({"layer": "drivable_area"}, {"type": "Point", "coordinates": [0, 0]})  # a Point is skipped too
    vm = read_geojson(_collection(tmp_path, road, far, poi))
    assert vm.projection is not None and vm.projection == alone.projection
    assert vm.frame.endswith(alone.frame.split(":", 2)[2])
    x0, y0, x1, y1 = vm.bounds
    assert 540 < x1 - x0 < 600 and 540 < y1 - y0 < 600  # 0.01 deg lon x 0.005 deg lat at 60 N
    np.testing.assert_allclose(vm.bounds, alone.bounds)


@pytest.mark.parametrize("bad, key", [
    (["24.95", 60.17], "features[0].geometry.coordinates[0][1]"),   # was a RecursionError traceback
    ([24.95, True], "features[0].geometry.coordinates[0][1]"),      # true read as latitude 1 (then metres)
    ([24.95], "features[0].geometry.coordinates[0][1]"),
])
def test_geojson_lonlat_position_that_is_not_numbers_is_named(tmp_path, bad, key):
    from bevclassic.vector.geojson import read_geojson

    ring = [list(p) for p in _SQUARE]
    ring[1] = bad
    good = ({"layer": "drivable_area"}, {"type": "Polygon", "coordinates": [_SQUARE]})
    p = _collection(tmp_path, ({"layer": "drivable_area"}, {"type": "Polygon", "coordinates": [ring]}), good)
    with pytest.raises(InputError) as e:
        read_geojson(p)
    assert e.value.key == key and "finite numbers" in str(e.value) and e.value.file == str(p)


# --- Lanelet2: a node nothing uses does not move the map's UTM zone ---------------------------------
@pytest.mark.skipif(not KARLSRUHE.is_file(), reason=f"real Lanelet2 map not found: {KARLSRUHE}")
def test_lanelet2_stray_node_does_not_move_the_projection(tmp_path):
    from bevclassic.vector.lanelet2 import read_lanelet2

    text = KARLSRUHE.read_text()
    first = text.index("<node ")
    stray = tmp_path / "stray.osm"
    # JOSM leaves such nodes (a node at 0, 0; a node of a deleted way): the map went to zone 31 at 272 km
    stray.write_text(text[:first] + "<node id='99999999' lat='0.0' lon='0.0' />\n  " + text[first:])
    ref, vm = read_lanelet2(KARLSRUHE), read_lanelet2(stray)
    assert vm.frame == ref.frame == "lanelet2:utm32N-(458000,5428000)"
    np.testing.assert_allclose(vm.bounds, ref.bounds, atol=1e-6)


@pytest.mark.parametrize("edit, key, says", [
    (("lat='49.00343904846'", "lat='49,00343904846'"), "node 38994.lat", "lat must be a number of degrees"),
    ((" lon='8.42418467193'", ""), "node 38994.lon", "lon missing"),
    (("lon='8.42418467193'", "lon='181'"), "node 38994.lon", "longitude out of range, got 181"),
])
@pytest.mark.skipif(not KARLSRUHE.is_file(), reason=f"real Lanelet2 map not found: {KARLSRUHE}")
def test_lanelet2_bad_node_names_line_and_field(tmp_path, edit, key, says):
    from bevclassic.vector.lanelet2 import read_lanelet2

    p = tmp_path / "bad.osm"
    p.write_text(KARLSRUHE.read_text().replace(*edit, 1))
    # was "key 'node 38994': node needs id, lat and lon" for each (no line, no field, no value)
    with pytest.raises(InputError) as e:
        read_lanelet2(p)
    assert (e.value.line, e.value.key) == (4, key) and says in e.value.reason


# --- point clouds: a structured array, an intensity of NaN, booleans -------------------------------------
def _sweep(n=400, seed=0):
    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(-1.8, 1.0, n)].astype(np.float32)
    return xyz, rng.uniform(0, 255, n).astype(np.float32)


def test_structured_npy_is_read_by_field_name(tmp_path):
    from bevclassic.lidar.io import read_point_cloud

    xyz, inten = _sweep()
    s = np.zeros(len(xyz), dtype=[("intensity", "<f4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f8"), ("ring", "<u2")])
    s["x"], s["y"], s["z"], s["intensity"], s["ring"] = *xyz.T, inten, np.arange(len(xyz)) % 32
    np.save(tmp_path / "s.npy", s)
    # pypcd / ros_numpy save clouds so: "expected an (N, >=3) array ..., got shape (400,)"
    c = read_point_cloud(tmp_path / "s.npy")
    np.testing.assert_array_equal(c.xyz, xyz)
    np.testing.assert_array_equal(c.intensity, inten)
    np.testing.assert_array_equal(c.ring, np.arange(len(xyz)) % 32)
    noz = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("intensity", "<f4")])
    np.save(tmp_path / "noz.npy", noz)
    with pytest.raises(InputError, match=r"noz\.npy, key 'z': a structured array needs fields x, y and z"):
        read_point_cloud(tmp_path / "noz.npy")


def test_an_intensity_column_of_nan_keeps_the_points(tmp_path):
    from bevclassic.lidar.io import read_point_cloud

    xyz, inten = _sweep()
    np.save(tmp_path / "n.npy", np.c_[xyz, np.full(len(xyz), np.nan, np.float32)])
    # was "only 0 of 400 points are finite (400 rows with NaN/inf dropped)": the points were fine
    c = read_point_cloud(tmp_path / "n.npy")
    assert len(c) == 400 and c.intensity is None and c.n_dropped == 0
    np.testing.assert_array_equal(c.xyz, xyz)
    inten[:7] = np.nan  # some NaN intensities: those rows are dropped, as before
    np.save(tmp_path / "p.npy", np.c_[xyz, inten])
    c = read_point_cloud(tmp_path / "p.npy")
    assert len(c) == 393 and c.n_dropped == 7 and np.isfinite(c.intensity).all()


def test_a_cloud_of_booleans_is_refused(tmp_path):
    from bevclassic.lidar.io import read_point_cloud

    np.save(tmp_path / "b.npy", np.ones((100, 3), bool))  # every point at (1, 1, 1): a BEV was written
    with pytest.raises(InputError, match=r"b\.npy: x, y, z must be numbers, got dtype bool"):
        read_point_cloud(tmp_path / "b.npy")


# --- Dask: a long-lived worker does not serve a dataset rewritten since its last run ---------------------
def test_dask_worker_reads_the_dataset_as_it_is_now(tmp_path):
    distributed = pytest.importorskip("distributed", reason="the dist extra (dask[distributed]) is not installed")
    from bevclassic.dataset import read_predictions
    from bevclassic.evaluation import evaluate
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    _, cfg = resolve("fast")
    ds = tmp_path / "ds"
    # worker threads in this process over tcp: the workers outlive a run, as `dask worker`s do
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=":0") as cluster:
        write_dataset(ds, seed=8, samples=2, level="clean", town_size_m=600.0, query_m=60.0)
        first = evaluate(ds, tmp_path / "r1", cfg, plots=False, scheduler=cluster.scheduler_address)
        assert first.new == 2 and first.errors == 0
        # the same folder rewritten (synth --overwrite): the worker kept the first run's Dataset, and every
        # sample became "error: UnknownSampleError: ... no sample with id 'synth9_00000'"
        write_dataset(ds, seed=9, samples=3, level="clean", town_size_m=600.0, query_m=60.0, overwrite=True)
        evaluate(ds, tmp_path / "r2", cfg, plots=False, scheduler=cluster.scheduler_address)
    preds = read_predictions(tmp_path / "r2" / "predictions.jsonl")
    assert sorted(preds) == ["synth9_00000", "synth9_00001", "synth9_00002"]
    assert all(p.ok for p in preds.values()), [p.extra.get("reason") for p in preds.values()]


# --- GeoJSON line widths -----------------------------------------------------------------------------------
@pytest.mark.parametrize("width", [True, [3], "3,5", "wide"])
def test_geojson_line_width_that_is_no_number_is_named(tmp_path, width):
    from bevclassic.cli import main

    road = ({"layer": "drivable_area"}, {"type": "Polygon", "coordinates": [[[0, 0], [200, 0], [200, 200], [0, 200]]]})
    line = ({"layer": "divider", "width_m": width}, {"type": "LineString", "coordinates": [[10, 10], [150, 10]]})
    p = _collection(tmp_path, road, line)
    # true drew a 1 m line; [3] and "3,5" were TypeError / ValueError tracebacks
    assert main(["map", "info", str(p)]) == 1
    with pytest.raises(InputError) as e:
        from bevclassic.vector.geojson import read_geojson

        read_geojson(p)
    assert e.value.key == "features[1].properties.width_m" and "number of metres" in e.value.reason


def test_geojson_line_width_as_text_is_read_in_metres(tmp_path):
    from bevclassic.vector.geojson import read_geojson

    line = ({"layer": "divider", "width_m": "0.3"}, {"type": "LineString", "coordinates": [[10, 10], [150, 10]]})
    (f,) = read_geojson(_collection(tmp_path, line)).features  # GIS exports write numeric fields as text
    assert f.width_m == 0.3


# --- OSM XML: libosmium's complaints located; a coordinate out of range is no "outside the extract" -------
_OSM = """<?xml version='1.0' encoding='UTF-8'?>
<osm version='0.6'>
  <node id='1' lat='60.17' lon='24.94' />
  <node id='2' lat='60.171' lon='24.941' />
  <node id='3' lat='60.172' lon='24.941' />
  <way id='10'>
    <nd ref='1' /><nd ref='2' /><nd ref='3' />
    <tag k='highway' v='residential' />
  </way>
</osm>
"""


@pytest.mark.parametrize("edit, line, key, says", [
    (("<nd ref='2'", "<nd ref='x2'"), 7, "nd.ref", "illegal id: 'x2'"),                     # was a ValueError traceback
    (("<way id='10'>", "<way id='10' timestamp='yesterday'>"), 6, "way 10.timestamp", "timestamp"),  # likewise
    (("lat='60.171'", "lat='abc'"), 4, "node 2.lat", "wrong format for coordinate"),       # was file only
    (("lat='60.171'", "lat='95'"), 4, "node 2.lat", "latitude out of range, got 95"),      # was "outside the extract"
    (("lon='24.941' />\n  <node id='3'", "lon='-181' />\n  <node id='3'"), 4, "node 2.lon", "longitude out of range"),
])
def test_osm_xml_errors_name_line_and_field(tmp_path, edit, line, key, says):
    from bevclassic.vector.osm import read_osm

    p = tmp_path / "m.osm"
    p.write_text(_OSM.replace(*edit, 1))
    with pytest.raises(InputError) as e:
        read_osm(p)
    assert (e.value.line, e.value.key) == (line, key) and says in e.value.reason, str(e.value)
    p.write_text(_OSM)
    assert len(read_osm(p).features) == 1  # the file as written reads


# --- the raster limit's message stays readable at any size ---------------------------------------------
def test_raster_limit_message_of_an_absurd_resolution_is_readable():
    from bevclassic.raster import RasterTooLargeError, check_raster_size

    # `map render --res 1e-300`: two 300-digit pixel counts and "about inf GiB" (a 700-character line)
    with pytest.raises(RasterTooLargeError) as e:
        check_raster_size((10 ** 303, 2 * 10 ** 303), 6, 3.0, what="map raster")
    msg = str(e.value)
    assert "2e+303 x 1e+303 px" in msg and "inf" not in msg and len(msg) < 300, msg
    with pytest.raises(RasterTooLargeError, match=r"would be 40000 x 30000 px x 6 layer\(s\), about 20\.12 GiB"):
        check_raster_size((30000, 40000), 6, 3.0, what="map raster")


# --- a very long dashed line is cut only where a window needs it ---------------------------------------
def test_long_dashed_line_is_drawn_the_same_and_cut_only_in_the_window(monkeypatch):
    import time

    import importlib

    from bevclassic.vector.model import VectorMap, make_line
    from bevclassic.vector.rasterize import map_frame_for, rasterize

    rng = np.random.default_rng(3)
    zigzag = np.c_[np.linspace(0, 24000, 300), rng.uniform(0, 300, 300)]  # > 20,000 dashes: cut per window
    # a vertex typed with digits too many: a 10,000 km divider, 1.1 million dashes, 30 s and 590 MB per window
    far = make_line(np.r_[[[10.0, 150.0], [390.0, 150.0]], [[1e7, 150.0]]], id="far", cls="divider",
                    width_m=0.15, dash_m=(3.0, 6.0))
    vm = VectorMap((make_line(zigzag, id="zz", cls="divider", width_m=0.6, dash_m=(1.0, 0.5)), far))
    t0 = time.perf_counter()
    windows = [(0, 0, 400, 400), (1234.5, 17.0, 1500.0, 260.0), (2800, 0, 3100, 300)]
    new = [rasterize(vm, map_frame_for(w, 0.5)).layers for w in windows]
    assert time.perf_counter() - t0 < 10
    R = importlib.import_module("bevclassic.vector.rasterize")
    monkeypatch.setattr(R, "_DASHES_WHOLE_MAX", 10 ** 9)  # every line dashed whole, as before
    # the reference: the same lines, the far one cut at 4 km (beyond every window; its dashes there unchanged)
    near = make_line([[10.0, 150.0], [390.0, 150.0], [4000.0, 150.0]], id="far", cls="divider", width_m=0.15,
                     dash_m=(3.0, 6.0))
    ref = VectorMap((vm.features[0], near))
    for w, got in zip(windows, new):
        want = rasterize(ref, map_frame_for(w, 0.5)).layers
        np.testing.assert_array_equal(got, want)
        assert got.any()


# --- eval says when the cache holds this map's index only for another configuration ------------------
def test_eval_names_an_index_built_ahead_with_another_configuration(tmp_path):
    from bevclassic.cli import main
    from bevclassic.evaluation import evaluate
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    ds = tmp_path / "ds"
    write_dataset(ds, seed=8, samples=2, level="clean", town_size_m=600.0, query_m=64.0)
    # built ahead with an option the eval then does not set: the eval rebuilt it without a word
    assert main(["index", str(ds), "--set", "retriever.options.coarse_resolution=8"]) == 0
    _, cfg = resolve("fast")
    run = evaluate(ds, tmp_path / "r1", cfg, plots=False)
    said = [n for n in run.notes if n.startswith("map index of maps/town.png")]
    assert len(said) == 1 and "coarse_resolution 8.0 (this run: 4.0)" in said[0], run.notes
    # the eval's own index is in the cache now: a second run has nothing to say
    assert not [n for n in evaluate(ds, tmp_path / "r2", cfg, plots=False).notes if "map index" in n]


# --- a truncated camera image is refused, not projected with grey rows ----------------------------------
def test_truncated_camera_image_is_refused_and_an_appended_trailer_is_not(tmp_path, capfd):
    import cv2

    from bevclassic.camera.rig import read_image

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (90, 160, 3), np.uint8)
    ok, jpg = cv2.imencode(".jpg", img)
    ok, png = cv2.imencode(".png", img)
    jpg, png = jpg.tobytes(), png.tobytes()
    (tmp_path / "cut.jpg").write_bytes(jpg[:len(jpg) // 2])
    (tmp_path / "cut.png").write_bytes(png[:len(png) // 2])
    # OpenCV decoded the half JPEG (its lower rows grey, "Premature end of JPEG file" on the terminal)
    for name, what in (("cut.jpg", "JPEG without its end-of-image marker"), ("cut.png", "PNG without its IEND")):
        with pytest.raises(InputError) as e:
            read_image(tmp_path / name, key="sensors.cameras[0].image", file_for_errors=tmp_path / "samples.jsonl",
                       line=3)
        assert what in e.value.reason and (e.value.line, e.value.key) == (3, "sensors.cameras[0].image")
    assert capfd.readouterr().err == ""  # refused before the decoder, which prints
    (tmp_path / "motion.jpg").write_bytes(jpg + b"\0\0\0\x18ftypmp42" + bytes(3000))  # a motion photo's video
    np.testing.assert_array_equal(read_image(tmp_path / "motion.jpg"), read_image_bytes(jpg))


def read_image_bytes(data: bytes) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_truncated_bitmask_png_is_named_as_truncated(tmp_path, capfd):
    from bevclassic.raster import read_bitmask_png, write_bitmask_png

    layers = np.zeros((6, 40, 50), bool)
    layers[0, 5:30, 5:40] = True
    write_bitmask_png(tmp_path / "q.png", layers)
    data = (tmp_path / "q.png").read_bytes()
    (tmp_path / "q.png").write_bytes(data[:len(data) - 30])
    # was "cannot decode image q.png (not a PNG?)" after libpng printed "libpng error: Read Error"
    with pytest.raises(InputError) as e:
        read_bitmask_png(tmp_path / "q.png", 6, key="query", file_for_errors=tmp_path / "samples.jsonl", line=2)
    assert "without its IEND chunk: a truncated file" in e.value.reason and (e.value.line, e.value.key) == (2, "query")
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("fmt", ["npz", "feather"])
def test_truncated_npz_or_feather_sweep_is_one_located_error(tmp_path, fmt):
    from bevclassic.lidar.io import read_point_cloud

    xyz, inten = _sweep(2000)
    whole = tmp_path / f"s.{fmt}"
    if fmt == "npz":
        np.savez(whole, xyz=xyz, intensity=inten)
    else:
        feather = pytest.importorskip("pyarrow.feather")
        import pyarrow as pa

        feather.write_feather(pa.table({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": inten}), whole)
    assert len(read_point_cloud(whole)) == 2000
    cut = tmp_path / f"cut.{fmt}"
    cut.write_bytes(whole.read_bytes()[:whole.stat().st_size // 2])
    # npz: a zipfile.BadZipFile traceback; feather: "Not an Arrow file. If this is an Arrow IPC stream, ..."
    with pytest.raises(InputError, match=r"cut\.(npz|feather): .*a truncated file"):
        read_point_cloud(cut)


@pytest.mark.parametrize("name", ["ROADS.OSM", "Roads.Osm.Gz"])
def test_osm_file_ending_in_capitals_is_read(tmp_path, name):
    import gzip

    from bevclassic.vector.io import read_vector_map

    p = tmp_path / name
    data = _OSM.encode()
    p.write_bytes(gzip.compress(data) if name.lower().endswith(".gz") else data)
    # "cannot read OSM data (Could not detect file format for filename 'ROADS.OSM'.)" (a FAT drive's copy)
    vm = read_vector_map(p)
    assert [f.cls for f in vm.features] == ["drivable_area"] and vm.frame.startswith("osm:utm35N")


def test_float64_values_beyond_float32_are_dropped_not_made_infinite(tmp_path):
    import warnings

    from bevclassic.lidar.io import read_point_cloud

    xyz, inten = _sweep(300)
    a = np.c_[xyz, inten].astype(np.float64)
    a[:40, 0] = 1e300   # finite as float64, inf as the cloud's float32
    a[40:50, 3] = -1e200
    np.save(tmp_path / "big.npy", a)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "overflow encountered in cast" was printed
        c = read_point_cloud(tmp_path / "big.npy")
    # was 300 points, 0 dropped, 40 of them at x = inf
    assert (len(c), c.n_dropped) == (250, 50) and np.isfinite(c.xyz).all() and np.isfinite(c.intensity).all()


def test_dask_workers_running_other_code_are_refused_before_any_task(tmp_path):
    """A worker started from another checkout (the same __version__): every task failed after its retries with
    "TypeError: localize_chunk_task() takes from 3 to 4 positional arguments but 5 were given"; a change that keeps
    the signature would have mixed two versions' predictions in one run."""
    pytest.importorskip("distributed", reason="the dist extra (dask[distributed]) is not installed")
    import shutil
    import socket
    import subprocess
    import sys

    from bevclassic.errors import BevError
    from bevclassic.evaluation import evaluate
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    repo = Path(__file__).resolve().parents[1]
    other = tmp_path / "other"
    shutil.copytree(repo / "bevclassic", other / "bevclassic", ignore=shutil.ignore_patterns("__pycache__"))
    with open(other / "bevclassic" / "metrics.py", "a") as f:
        f.write("\n# another commit\n")

    def port():
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    exe = Path(sys.executable).with_name("dask")
    dask = [str(exe)] if exe.exists() else [sys.executable, "-m", "dask"]
    address = f"tcp://127.0.0.1:{port()}"
    env = dict(os.environ, PYTHONPATH=str(other))
    log = open(tmp_path / "dask.log", "wb")
    procs = [subprocess.Popen(dask + ["scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
                                      "--no-dashboard"], env=env, stdout=log, stderr=subprocess.STDOUT)]
    try:
        procs.append(subprocess.Popen(dask + ["worker", address, "--nworkers", "1", "--nthreads", "1", "--no-nanny",
                                              "--no-dashboard", "--host", "127.0.0.1"], env=env, stdout=log,
                                      stderr=subprocess.STDOUT))
        write_dataset(tmp_path / "ds", seed=8, samples=2, level="clean", town_size_m=600.0, query_m=60.0)
        _, cfg = resolve("fast")
        with pytest.raises(BevError, match=r"1 Dask worker\(s\) run other bevclassic code than this client"):
            evaluate(tmp_path / "ds", tmp_path / "r", cfg, plots=False, scheduler=address)
        assert not (tmp_path / "r" / "predictions.jsonl").read_text()  # no task was sent
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(30)
        log.close()


# --- lidar BEV options whose size is a kernel, a window or a pass count are bounded ------------------------
@pytest.mark.parametrize("option, value, allowed", [
    ("markings.range_bin_m", 0, "in (0, inf)"),            # a "negative dimensions are not allowed" traceback
    ("close_px", 10 ** 6, "in [0, 256]"),                  # a closing disc of 58 TiB
    ("markings.road_margin_px", 10 ** 6, "in [0, 256]"),   # a dilation kernel of 3.6 TiB
    ("markings.crossing_window_px", 10 ** 6, "in [1, 256]"),  # 113 s and 2.1 GB in a box filter
    ("march.azimuth_fill_bins", 10 ** 9, "in [0, 512]"),   # rolled on for minutes
    ("march.level_passes", 10 ** 6, "in [1, 20]"),         # a whole march each
    ("ground.iterations", 10 ** 8, "in [0, 50]"),
    ("ground.smooth_cells", 1e9, "in [0, 64]"),            # a 119 GiB kernel
    ("march.level_smooth_m", 1e9, "in [0, 1000]"),         # a 30 GiB kernel
])
def test_lidar_bev_size_options_are_bounded(option, value, allowed):
    from bevclassic.config import from_mapping
    from bevclassic.errors import ConfigError
    from bevclassic.segmentation.lidar import LidarSegmenter

    nested: dict = {}
    *path, last = ["bev", *option.split(".")]
    at = nested
    for k in path:
        at = at.setdefault(k, {})
    at[last] = value
    with pytest.raises(ConfigError, match=rf"bev\.{option}: .* is out of range \(allowed: {re.escape(allowed)}\)"):
        from_mapping(LidarSegmenter.Config, nested)


@pytest.mark.parametrize("option, value, allowed", [
    ("segment.smooth_sigma_m", 1e9, "in [0, 10]"),         # a Gaussian that grew to 21 GB before it was killed
    ("segment.tophat_width_m", 1e9, "in [0, 50]"),         # "TypeError: Can't parse 'ksize'" tracebacks
    ("segment.road_close_m", 1e9, "in [0, 50]"),
    ("segment.walkway_max_gap_m", 1e9, "in [0, 50]"),
    ("segment.marking_road_margin_m", 1e9, "in [0, 50]"),
    ("segment.crossing_link_m", 1e9, "in [0, 50]"),
    ("ipm.occupied_dilate_px", 10 ** 6, "in [0, 256]"),    # a 3.6 TiB dilation kernel
])
def test_camera_kernel_options_are_bounded(option, value, allowed):
    from bevclassic.config import from_mapping
    from bevclassic.errors import ConfigError
    from bevclassic.segmentation.fusion import FusionSegmenter

    group, name = option.split(".")
    with pytest.raises(ConfigError, match=rf"camera\.{option}: .* is out of range \(allowed: {re.escape(allowed)}\)"):
        from_mapping(FusionSegmenter.Config, {"camera": {group: {name: value}}})


@pytest.mark.parametrize("retriever, option, value, allowed", [
    ("pyramid", "edge_sigma_m", 1e9, "in [0, 50]"),          # grew to 22 GB over 4 minutes
    ("pyramid", "coarse_edge_sigma_m", 1e9, "in [0, 50]"),
    ("pyramid", "fine_search_m", 1e9, "in [0, 1000]"),       # every sample an error row ("array is too big")
    ("pyramid", "nms_radius_m", 1e9, "in [0, 1000]"),        # MemoryError: 3.47 EiB
    ("pyramid", "radius_m", 1e9, "in (0, 1000]"),
    ("correlation", "edge_sigma_m", 1e9, "in [0, 50]"),
])
def test_retriever_search_and_softening_options_are_bounded(retriever, option, value, allowed):
    from bevclassic.errors import ConfigError
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    # refused where the config is resolved (each stage's options checked), before a Localizer
    with pytest.raises(ConfigError, match=rf"{option}: .* is out of range \(allowed: {re.escape(allowed)}\)"):
        resolve("fast", {f"retriever.name": retriever, f"retriever.options.{option}": value})
    with pytest.raises(ConfigError, match=rf"{option}: .* is out of range \(allowed: {re.escape(allowed)}\)"):
        Localizer({"retriever": {"name": retriever, "options": {option: value}}})
