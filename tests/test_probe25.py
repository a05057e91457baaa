"""Session 25, probe25: a demanding user's findings, each with the test that failed before its fix."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest

from bevclassic.cli import main as cli_main
from bevclassic.errors import InputError


# --- a lidar BEV's sweep count is the sweeps placed, not the sweeps listed -------------------------------
def _sweeps_icp_cannot_place(root):
    """A current sweep (ground and a wall) and two earlier ones without ``rel_pose`` 400 m away, which ICP cannot
    place (nothing overlaps): the sensors object of such a sample."""
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-30, 30, (4000, 2)), np.full(4000, -1.8)]
    wall = np.c_[rng.uniform(-30, 30, 800), np.full(800, 8.0), rng.uniform(-1.8, 1.0, 800)]
    np.save(root / "now.npy", np.r_[ground, wall].astype(np.float32))
    far = np.c_[rng.uniform(400, 410, (200, 2)), np.full(200, -1.8)]
    np.save(root / "far1.npy", far.astype(np.float32))
    np.save(root / "far2.npy", (far + 5).astype(np.float32))
    return {"lidar": "now.npy", "lidar_format": "npy",
            "lidar_history": [{"lidar": f, "lidar_format": "npy"} for f in ("far1.npy", "far2.npy")]}


@pytest.mark.parametrize("name", ["lidar", "fusion", "auto"])
def test_a_sweep_icp_cannot_place_is_not_counted_as_fused(tmp_path, name):
    """probe24's left-over: frames_fused counted the sensors.lidar_history entries, also those ICP left out of
    the cloud (`bev` said "of 3 sweeps" and eval's prediction `frames` 3 of a BEV of one sweep)."""
    pytest.importorskip("scipy")
    from bevclassic.registry import create
    from bevclassic.stages import SensorInput

    sensors = _sweeps_icp_cannot_place(tmp_path)
    seg = create("segmenter", name, {})
    inputs = SensorInput(sensors=sensors, context={}, root=tmp_path)
    seg.segment(inputs)
    assert seg.frames_fused(inputs) == 1  # was 3
    # with the odometry given, both earlier sweeps are placed (and counted)
    for h in sensors["lidar_history"]:
        h["rel_pose"] = {"x": -1.0, "y": 0.0, "yaw": 0.0}
    placed = SensorInput(sensors=sensors, context={}, root=tmp_path)
    seg.segment(placed)
    assert seg.frames_fused(placed) == 3


def test_bev_says_the_sweeps_its_cloud_holds(tmp_path, capsys):
    pytest.importorskip("scipy")
    d = tmp_path / "d"
    assert cli_main(["synth", "--out", str(d), "--samples", "1", "--seed", "3", "--sensors", "lidar", "--frames",
                     "3", "--town-size", "600", "-q"]) == 0
    line = json.loads((d / "samples.jsonl").read_text())
    line["sensors"] = _sweeps_icp_cannot_place(d)
    (d / "samples.jsonl").write_text(json.dumps(line) + "\n")
    capsys.readouterr()
    assert cli_main(["bev", str(d), "--id", line["id"], "--out", str(tmp_path / "b")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert " points, " in first and "sweeps" not in first, first  # was "4800 points of 3 sweeps"
    assert json.loads((tmp_path / "b" / "bev.json").read_text())["sweeps"] == 1


# --- an .osm.bz2 is decompressed once ---------------------------------------------------------------------
def test_an_osm_bz2_is_decompressed_once(tmp_path, monkeypatch):
    """The lead's left-over (probe24): the deletion scan decompressed a .osm.bz2 and libosmium twice more (its
    areas' pass, then the elements'): 40 % of the CPU of reading a 38 MB XML. Now one decompression into a
    temporary .osm that both read; the map, and an error's file and line, are those of the .bz2."""
    pytest.importorskip("osmium")
    import bz2

    from bevclassic.vector import osm, read_vector_map
    from test_probe24 import _josm

    plain, packed = tmp_path / "town.osm", tmp_path / "town.osm.bz2"
    plain.write_bytes(_josm())
    packed.write_bytes(bz2.compress(_josm()))
    opened, given = [], []
    real_open, real_file = bz2.open, osm._osmium_file
    monkeypatch.setattr(bz2, "open", lambda *a, **k: opened.append(a[0]) or real_open(*a, **k))
    monkeypatch.setattr(osm, "_osmium_file", lambda o, p: given.append(p) or real_file(o, p))
    a, b = read_vector_map(plain), read_vector_map(packed)
    assert opened == [packed]  # Python's one pass
    assert given[0] == plain and not given[1].name.endswith(".bz2")  # libosmium read the decompressed copy
    assert not given[1].exists()  # removed after
    assert [f.id for f in b.features] == [f.id for f in a.features] and b.source == str(packed)
    for fa, fb in zip(a.features, b.features):
        assert fa.geometry.equals_exact(fb.geometry, 0.0)
    packed.write_bytes(bz2.compress(_josm(lat3="abc")))  # libosmium's refusal, named in the .bz2
    with pytest.raises(InputError) as e:
        read_vector_map(packed)
    assert e.value.file == str(packed) and e.value.line == 5 and e.value.key == "node 3.lat", e.value


# --- eval --scheduler: distributed's own "Failed to reconnect" line is not printed beside eval's error -----
def test_eval_on_a_lost_scheduler_says_it_once(tmp_path, monkeypatch, capfd):
    """The lead's left-over (probe22): a run whose scheduler went away printed distributed's "distributed.client -
    ERROR - Failed to reconnect to scheduler after 30.00 seconds, closing client" (its logger, set up by dask's
    config) before eval's own message, which names the address and what was kept. The run is simulated: the
    library's evaluate logs what distributed's client logs, then fails as run_on_dask does."""
    pytest.importorskip("distributed")
    import logging

    import distributed  # noqa: F401 - dask's logging config: the handler that printed the line

    from bevclassic import evaluation
    from bevclassic.errors import BevError

    def lost(*args, **kwargs):
        logging.getLogger("distributed.client").error(
            "Failed to reconnect to scheduler after %.2f seconds, closing client", 30.0)
        logging.getLogger("distributed.client").warning("another line of the client's")
        raise BevError("lost the connection to the Dask scheduler at tcp://127.0.0.1:9 mid-run")

    monkeypatch.setattr(evaluation, "evaluate", lost)
    logged = io.StringIO()  # what dask's handler prints (it writes to the stderr of when distributed was imported)
    handler = logging.StreamHandler(logged)
    logging.getLogger("distributed.client").addHandler(handler)
    capfd.readouterr()
    try:
        code = cli_main(["eval", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--scheduler",
                         "tcp://127.0.0.1:9"])
    finally:
        logging.getLogger("distributed.client").removeHandler(handler)
    err = capfd.readouterr().err + logged.getvalue()
    assert code == 1 and "lost the connection to the Dask scheduler" in err, err
    assert "Failed to reconnect" not in err, err  # was printed
    assert "another line of the client's" in err  # the rest of the user's logging as it was
    assert not logging.getLogger("distributed.client").filters  # the filter goes with the run


# --- a window of a map is decoded alone ----------------------------------------------------------------------
def test_a_window_decodes_its_own_pixels_not_the_whole_map(tmp_path):
    """The lead's left-over: Dataset.load_window decoded the whole map into its (C, H, W) stack (a byte a pixel and
    class) and cropped a view of it: a 500 m window of a 3 km town held 324 MB (eval of 6 samples with the index
    cached: 523 MB max RSS, now 321 MB). Now the map's bitmask (a byte a pixel) is read once and each window
    decoded alone; the window is the same, pixel for pixel and frame."""
    import tracemalloc

    from bevclassic.dataset import Dataset

    d = tmp_path / "d"
    assert cli_main(["synth", "--out", str(d), "--samples", "2", "--seed", "3", "--town-size", "1000", "-q"]) == 0
    ds = Dataset(d)
    s = ds.samples[0]
    tracemalloc.start()
    try:
        window, grid = ds.load_window(s)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    h, w = ds.map_frame(s.map).shape
    assert h * w == 2000 * 2000 and window.layers.shape == (6, 1000, 1000)
    # the map's bitmask (4 MB) and the window's stack (6 MB); was the whole map's stack, twice (48 MB)
    assert peak < 6 * h * w / 2, peak
    whole = Dataset(d).load_map(s.map).crop(grid.window)
    assert window.frame == whole.frame and np.array_equal(window.layers, whole.layers)
    assert window.classes == whole.classes
    # a second window of the map reads no file again; once the whole map is decoded (an index built), windows are
    # views of it
    other, _ = ds.load_window(ds.samples[1])
    assert np.array_equal(other.layers, Dataset(d).load_map(s.map).crop(ds.grid(ds.samples[1]).window).layers)
    m = ds.load_map(s.map)
    assert np.shares_memory(ds.load_window(s)[0].layers, m.layers)


# --- bc.localize names query_resolution, not the map's resolution ------------------------------------------
@pytest.mark.parametrize("value", ["0.5", 0, -0.5, float("nan"), True])
def test_a_bad_query_resolution_is_named_as_the_caller_wrote_it(value):
    """bc.localize(query, bits, resolution=0.5, bounds=..., query_resolution="0.5") said "resolution must be a
    positive finite number, got '0.5'": the map's argument, which the call gave right."""
    import bevclassic as bc

    bits = np.zeros((200, 200), np.uint8)
    bits[80:120] = 1
    query = np.zeros((100, 100), np.uint8)
    with pytest.raises(ValueError, match=r"^query_resolution must be a positive finite number \(metres per query "
                                         r"pixel\), got " + repr(value).replace(".", r"\.")):
        bc.localize(query, bits, resolution=0.5, bounds=(0, 0, 100, 100), query_resolution=value)


# --- train-retriever --help says what --threads 0 does ----------------------------------------------------
def test_train_retriever_help_says_what_threads_0_means(capsys):
    """`--threads 0` trains with torch's own thread count (the code's "0: torch's default" error wording), which
    --help did not say: a user reading "torch CPU threads" could take 0 for no threads, or an error."""
    with pytest.raises(SystemExit):
        cli_main(["train-retriever", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "0: torch's own count" in text, text


# --- two map renders of one --out: the second is refused, not interleaved ----------------------------------
def test_a_second_render_of_one_out_is_refused_while_the_first_writes(tmp_path, monkeypatch, capsys):
    """Two `map render`s of one --out, the second wholly between the first's sidecar and its PNG, left the second's
    sidecar beside the first's PNG: two windows of one size, so a base map of one window georeferenced as the other,
    silently (both said "wrote"). The second now finds the first's lock and says so (exit 1); the files are the
    first's, PNG and sidecar."""
    from pathlib import Path

    import cv2

    import bevclassic.raster as raster

    demo = Path(__file__).resolve().parents[1] / "maps" / "demo_town.geojson"
    out = tmp_path / "m.png"
    real, second = raster.write_bitmask_png, []

    def with_a_second_render(path, layers):
        if not second:  # the other render runs while this one is between its sidecar and its PNG
            second.append(None)
            second[0] = cli_main(["map", "render", str(demo), "--window", "300", "300", "500", "500", "--out",
                                  str(out), "--no-preview"])
        return real(path, layers)

    monkeypatch.setattr(raster, "write_bitmask_png", with_a_second_render)
    assert cli_main(["map", "render", str(demo), "--window", "0", "0", "200", "200", "--out", str(out),
                     "--no-preview"]) == 0
    err = capsys.readouterr().err
    assert second == [1] and "is being written by another `bevclassic map render`" in err, err  # was 0
    assert json.loads(out.with_suffix(".json").read_text())["bounds"] == [0.0, 0.0, 200.0, 200.0]  # was 300 ... 500
    monkeypatch.setattr(raster, "write_bitmask_png", real)
    assert cli_main(["map", "render", str(demo), "--window", "0", "0", "200", "200", "--out",
                     str(tmp_path / "alone.png"), "--no-preview"]) == 0
    assert np.array_equal(cv2.imread(str(out), cv2.IMREAD_UNCHANGED),
                          cv2.imread(str(tmp_path / "alone.png"), cv2.IMREAD_UNCHANGED))
    # the lock was let go: the next render of that --out goes ahead
    assert cli_main(["map", "render", str(demo), "--window", "300", "300", "500", "500", "--out", str(out),
                     "--no-preview"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["bounds"] == [300.0, 300.0, 500.0, 500.0]
