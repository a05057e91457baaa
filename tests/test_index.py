"""One index per map: window views equal per-window preparation; the on-disk cache is
keyed, memory-mapped, and a stale or corrupt file is never used."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic import mapindex as MI
from bevclassic.dataset import Dataset, DatasetWriter, Sample
from bevclassic.errors import InputError
from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.grid import SearchGrid
from bevclassic.raster import render_query
from bevclassic.retrieval import _features as F
from bevclassic.retrieval.pyramid import PyramidMapIndex, PyramidRetriever

from test_retrieval import toy_town


@pytest.fixture(scope="module")
def town():
    return toy_town(seed=3, size_m=400.0)


@pytest.fixture(scope="module")
def built(town):
    r = PyramidRetriever()
    return r, r.prepare_map(town)


def test_map_canvas_does_not_depend_on_the_strip_size(town):
    specs = F.parse_channels({"drivable_area": 1.0, "edge:drivable_area": 1.0, "divider": 0.5})
    kw = dict(resolution=2.0, pad=7, edge_sigma_m=1.5)
    whole = F.map_canvas(town, (40, 60, 360, 300), specs, strip_px=100000, **kw)
    strips = F.map_canvas(town, (40, 60, 360, 300), specs, strip_px=24, **kw)
    assert whole.channels.shape == strips.channels.shape
    np.testing.assert_allclose(strips.channels, whole.channels, atol=1e-5)
    np.testing.assert_array_equal(strips.valid, whole.valid)
    assert whole.channels[1].max() > 0.5  # the edge channel is there


def test_window_view_equals_per_window_prepare(town, built):
    r, mi = built
    grid = SearchGrid((100.0, 80.0, 300.0, 320.0), 4)  # on the 4 / 2 / 1 m lattices of the map
    view = r.view(mi, grid)
    ref = r.prepare(town, grid)  # the raster around the window is the whole map, as in the view
    for level in ("fine", "final"):
        a, b = getattr(view, level), getattr(ref, level)
        assert a.frame == b.frame and a.pad == b.pad and a.extra == b.extra
        np.testing.assert_allclose(a.channels, b.channels, atol=1e-5)
        np.testing.assert_allclose(a.valid, b.valid, atol=1e-6)
        assert view.positions(level).shape == ref.positions(level).shape
    assert view.coarse_frame == ref.coarse_frame and view.coarse.shape == ref.coarse.shape
    # coarse whitening looks a disc around each pixel: equal wherever that disc lies inside
    # the per-window canvas (its border whitens against zeros beyond the canvas)
    p = view.coarse_pad
    np.testing.assert_allclose(view.coarse[:, p:-p, p:-p], ref.coarse[:, p:-p, p:-p], atol=1e-4)
    # and the answer of a known query is the same
    pose = Pose2D(203.0, 196.0, 0.7)
    q = render_query(town, pose, EgoFrame((200, 200), 0.5))
    ra, rb = r.retrieve(q, view), r.retrieve(q, ref)
    assert ra.best.cell == rb.best.cell == grid.cell_of((pose.x, pose.y))
    assert np.hypot(ra.best.pose.x - rb.best.pose.x, ra.best.pose.y - rb.best.pose.y) < 0.05
    assert np.hypot(ra.best.pose.x - pose.x, ra.best.pose.y - pose.y) < 1.0


def test_unaligned_window_view_starts_inside_the_window(built, town):
    r, mi = built
    grid = SearchGrid((101.5, 80.5, 299.5, 319.0), 4)
    view = r.view(mi, grid)
    for level in ("coarse", "fine", "final"):
        pos = view.positions(level)
        ox, oy = pos.origin
        res = pos.resolution
        assert grid.window[0] <= ox < grid.window[0] + res and grid.window[3] - res < oy <= grid.window[3]
        far = pos.world(pos.shape[0] - 1, pos.shape[1] - 1)
        assert far[0] <= grid.window[2] + 1e-6 and far[1] >= grid.window[1] - 1e-6
    pose = Pose2D(203.0, 196.0, 0.7)
    res = r.retrieve(render_query(town, pose, EgoFrame((200, 200), 0.5)), view)
    assert res.best.cell == grid.cell_of((pose.x, pose.y))
    with pytest.raises(InputError, match="not inside the indexed map"):
        r.view(mi, SearchGrid((-10.0, 0.0, 200.0, 200.0), 4))


def _dataset(tmp_path, town):
    with DatasetWriter(tmp_path / "ds", classes=town.classes, grid_cells=4) as w:
        rel = w.add_map("town", town)
        pose = Pose2D(203.0, 196.0, 0.7)
        qrel, _ = w.write_query("q0", render_query(town, pose, EgoFrame((200, 200), 0.5)))
        w.add_sample(Sample(id="q0", map=rel, window=(100.0, 80.0, 300.0, 320.0), pose=pose, query=qrel))
    return Dataset(tmp_path / "ds")


def test_cache_round_trip_is_memory_mapped_and_equal(tmp_path, town, built):
    r, mi = built
    path = MI.save_index(tmp_path / "i.npz", mi, "k" * 64)
    loaded, meta = MI.load_index(path, PyramidMapIndex, key="k" * 64)
    assert meta["version"] == MI.INDEX_VERSION
    assert isinstance(loaded.fine.channels, np.memmap)
    for name, a in mi.arrays().items():
        np.testing.assert_array_equal(loaded.arrays()[name], a)
    grid = SearchGrid((100.0, 80.0, 300.0, 320.0), 4)
    np.testing.assert_array_equal(r.view(loaded, grid).coarse, r.view(mi, grid).coarse)

    ds = _dataset(tmp_path, town)
    store = MI.MapIndexStore(tmp_path / "cache")
    a = store.get(ds, "maps/town.png", r)
    assert store.last == "built" and len(list((tmp_path / "cache").glob("*.npz"))) == 1
    assert store.get(ds, "maps/town.png", r) is a and store.last == "memory"
    fresh = MI.MapIndexStore(tmp_path / "cache")
    b = fresh.get(ds, "maps/town.png", r)
    assert fresh.last == "loaded"
    np.testing.assert_array_equal(b.final.channels, a.final.channels)
    # another retriever configuration is another index
    other = MI.MapIndexStore(tmp_path / "cache")
    other.get(ds, "maps/town.png", PyramidRetriever(PyramidRetriever.Config(final_search_m=3.0)))
    assert other.last == "built" and len(list((tmp_path / "cache").glob("*.npz"))) == 2


def test_stale_or_corrupt_cache_is_detected(tmp_path, town, built, monkeypatch):
    r, mi = built
    ds = _dataset(tmp_path, town)
    key = MI.index_key(ds.path("maps/town.png"), ds.classes, r)
    path = MI.save_index(tmp_path / "i.npz", mi, key)
    with pytest.raises(InputError, match="another map file or retriever configuration"):
        MI.load_index(path, PyramidMapIndex, key="0" * 64)
    monkeypatch.setattr(MI, "INDEX_VERSION", MI.INDEX_VERSION + 1)
    with pytest.raises(InputError, match="version"):
        MI.load_index(path, PyramidMapIndex)
    monkeypatch.undo()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # torn write
    with pytest.raises(InputError, match="corrupt"):
        MI.load_index(path, PyramidMapIndex, key=key)

    # the store rebuilds a corrupt cached file instead of using it ...
    store = MI.MapIndexStore(tmp_path / "cache")
    store.get(ds, "maps/town.png", r)
    cached = next((tmp_path / "cache").glob("*.npz"))
    cached.write_bytes(cached.read_bytes()[:1000])
    again = MI.MapIndexStore(tmp_path / "cache")
    again.get(ds, "maps/town.png", r)
    assert again.last == "built"
    MI.load_index(cached, PyramidMapIndex, key=key)  # replaced by a good one
    # ... and a changed map file (same name) has another key: its old index is not used
    png = ds.path("maps/town.png")
    layers = town.layers.copy()
    layers[0, :40, :40] = ~layers[0, :40, :40]
    from bevclassic.raster import write_bitmask_png

    write_bitmask_png(png, layers)
    assert MI.index_key(png, ds.classes, r) != key
    changed = MI.MapIndexStore(tmp_path / "cache")
    changed.get(Dataset(ds.root), "maps/town.png", r)
    assert changed.last == "built"


def test_query_options_leave_the_map_index_and_its_key_alone(tmp_path, town, built):
    # every query-only option changed at once: the index is the same array for array, its key
    # is the same, so a city's index is not rebuilt when a search setting changes
    changed = {"coarse_rotations": 72, "fine_span_deg": 10.0, "fine_step_deg": 5.0, "coarse_subpixel": True,
               "peaks": 5, "nms_radius_m": 20.0, "headings_per_peak": 1, "heading_separation_deg": 45.0,
               "max_pairs": 10, "fine_min_coarse_ratio": 0.5, "final_places": 2, "final_span_deg": 4.0,
               "final_step_deg": 2.0, "final_separation_m": 12.0, "final_skip_margin": 0.3,
               "final_places_confident": 0, "supersample": 2, "marking_margin_m": 2.0, "min_valid_fraction": 0.1,
               "min_channel_area_m2": 5.0, "max_candidates": 5, "place_search_min_km2": 0.0,
               "place_candidates": 100, "place_separation_m": 16.0, "place_search_m": 4.0,
               "place_phase_weight": 0.0, "place_phase_pool": 1000, "place_headings": 1,
               "place_heading_spread": 0, "place_min_coverage": 0.3, "place_rescore_pairs": 50,
               "place_rescore_m": 1.0, "place_rescore_span_deg": 2.5, "place_refine_search_m": 2.0,
               "place_prior_weight": 0.0, "place_refine_min_ratio": 0.5,
               "place_second_pairs": 100, "place_second_margin": 0.2, "place_second_candidates": 0}
    assert set(changed) == PyramidRetriever.QUERY_OPTIONS  # a new query option needs a value here
    r, mi = built
    other = PyramidRetriever(PyramidRetriever.Config(**changed))
    mo = other.prepare_map(town)
    assert mo.meta() == mi.meta()
    for name, a in mi.arrays().items():
        np.testing.assert_array_equal(mo.arrays()[name], a, err_msg=name)
    png = tmp_path / "m.png"
    png.write_bytes(b"map")
    assert MI.index_key(png, ["a"], other) == MI.index_key(png, ["a"], r)
    # an option the index is built from changes the key
    for opts in ({"place_stride_m": 16.0}, {"place_noise": {}}, {"place_marking_rings": 0}, {"fine_search_m": 6.0},
                 {"channels": {"drivable_area": 1.0}}):
        assert MI.index_key(png, ["a"], PyramidRetriever(PyramidRetriever.Config(**opts))) != \
            MI.index_key(png, ["a"], r), opts


def test_index_key_hashes_the_map_bytes_once_and_sees_every_rewrite(tmp_path, monkeypatch):
    """The key of one map asked for per sample reads the map once; it equals the SHA-256 of the
    raster and sidecar bytes, classes, configuration and version, and a rewrite of the map (same
    size, same second) or of its sidecar gives the new bytes' key at once."""
    import hashlib
    import json

    png, side = tmp_path / "m.png", tmp_path / "m.json"
    png.write_bytes(b"A" * 1000)
    # a file younger than _RACY_S is never memoised: these count as settled (written long ago)
    monkeypatch.setattr(MI, "_RACY_S", -3600.0)
    r = PyramidRetriever()

    def plain():  # the key's definition, written out
        h = hashlib.sha256()
        for part in (png, side):
            h.update(part.read_bytes() if part.is_file() else b"<none>")
            h.update(b"\0")
        h.update(json.dumps({"classes": ["x"], "retriever": MI.retriever_identity(r), "version": MI.INDEX_VERSION},
                            sort_keys=True, default=str).encode())
        return h.hexdigest()

    first = MI.index_key(png, ["x"], r)
    assert first == plain()
    reads = []
    real = type(png).read_bytes
    monkeypatch.setattr(type(png), "read_bytes", lambda self: reads.append(self) or real(self))
    assert MI.index_key(png, ["x"], r) == first and reads == []  # served from the memo
    png.write_bytes(b"B" * 1000)  # same size
    assert MI.index_key(png, ["x"], r) == plain() != first
    side.write_text('{"crs": "EPSG:32633"}')
    with_side = MI.index_key(png, ["x"], r)
    assert with_side == plain()
    side.unlink()
    assert MI.index_key(png, ["x"], r) == plain() != with_side
    # a file system whose clock ticks coarsely (whole seconds here): a same-size rewrite within one tick
    # keeps every stat field, so a file younger than _RACY_S is hashed again on every call
    monkeypatch.setattr(MI, "_RACY_S", 2.0)
    fine = MI._signature
    monkeypatch.setattr(MI, "_signature", lambda path: None if (x := fine(path)) is None else
                        (x[0], x[1] // 10**9 * 10**9, x[2] // 10**9 * 10**9, *x[3:]))
    png.write_bytes(b"C" * 1000)
    young = MI.index_key(png, ["x"], r)
    png.write_bytes(b"D" * 1000)  # within the same second, nearly always
    assert MI.index_key(png, ["x"], r) == plain() != young
    monkeypatch.setattr(MI, "_RACY_S", -3600.0)
    for i in range(MI._FILE_HASHES_MAX + 5):  # a few maps at a time
        (tmp_path / f"k{i}.png").write_bytes(bytes([i]))
        MI.index_key(tmp_path / f"k{i}.png", ["x"], r)
    assert len(MI._FILE_HASHES) <= MI._FILE_HASHES_MAX
