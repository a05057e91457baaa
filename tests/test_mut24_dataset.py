"""Kill tests for the dataset, map-index, file-handling and dist mutants of the mut24 audit
(/work/wt/mut24_findings.md): a tiny hand-made dataset (a 100 m map, one 30 m x 20 m query) whose files and
values are known."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.dataset import Dataset, DatasetWriter, Sample
from bevclassic.errors import DatasetError
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.raster import CLASSES, BEVRaster, MapRaster


def _dataset(root, *, valid_cols: int = 50, window=None):
    """maps/m.png (a 20 m road along x) and one sample q0 with a 40 x 60 px query at 0.5 m/px whose columns
    from ``valid_cols`` on are unknown; layer 0 is 1 on rows 10-19 everywhere (also where unknown)."""
    fr = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)
    lay = np.zeros((len(CLASSES),) + fr.shape, bool)
    lay[0, 80:120, :] = True
    q = np.zeros((len(CLASSES), 40, 60), np.float32)
    q[0, 10:20, :] = 1.0
    valid = np.ones((40, 60), bool)
    valid[:, valid_cols:] = False
    with DatasetWriter(root, grid_cells=4) as w:
        rel = w.add_map("m", MapRaster(lay, CLASSES, fr))
        qr, vr = w.write_query("q0", BEVRaster(q, CLASSES, EgoFrame((40, 60), 0.5), valid))
        w.add_sample(Sample(id="q0", map=rel, window=window, pose=Pose2D(50.0, 50.0, 0.0), query=qr,
                            query_valid=vr))
    return root


def test_the_writer_stores_unknown_pixels_as_no_class_with_a_validity_mask(tmp_path):
    """DSW01, DSW02: the format has no "unknown" bit: a pixel the query did not observe is written 0 in the
    bitmask, and the validity mask is written (queries/q0_valid.png) because some pixels are unknown; read
    back, the query's evidence is 1 only where observed."""
    ds = Dataset(_dataset(tmp_path / "ds"))
    s = ds["q0"]
    assert s.query_valid == "queries/q0_valid.png" and (ds.root / s.query_valid).is_file()
    q = ds.load_query(s)
    assert q.shape == (40, 60) and q.valid.sum() == 40 * 50 and not q.valid[:, 50:].any()
    assert q.layers[0].sum() == 10 * 50 and q.layers[0][:, 50:].max() == 0.0


def test_a_validity_mask_of_zeros_and_ones_reads_as_observed_where_not_zero(tmp_path):
    """DSR06: the format says a mask pixel is observed where it is not 0: a mask written 0 / 1 (not 0 / 255) is
    read as the writer's. DSR05: a mask of the transposed size is refused before decoding."""
    import cv2

    root = _dataset(tmp_path / "ds")
    mask = np.zeros((40, 60), np.uint8)
    mask[:, :30] = 1
    cv2.imwrite(str(root / "queries" / "q0_valid.png"), mask)
    ds = Dataset(root)
    assert ds.load_query(ds["q0"]).valid.sum() == 40 * 30
    cv2.imwrite(str(root / "queries" / "q0_valid.png"), np.ones((60, 40), np.uint8))
    with pytest.raises(DatasetError, match=r"validity mask shape \(60, 40\) != query shape \(40, 60\)"):
        Dataset(root).load_query(ds["q0"])


def test_a_path_into_a_sibling_folder_named_like_the_dataset_leads_outside(tmp_path):
    """DSR01: ``../ds_other/maps/m.png`` resolves to a folder whose name begins with the dataset folder's: it is
    still outside, and refused naming the file, line and key."""
    root = _dataset(tmp_path / "ds")
    other = _dataset(tmp_path / "ds_other")
    line = json.loads((root / "samples.jsonl").read_text())
    line["map"] = "../ds_other/maps/m.png"
    (root / "samples.jsonl").write_text(json.dumps(line) + "\n")
    assert (other / "maps" / "m.png").is_file()
    with pytest.raises(DatasetError,
                       match=r"samples\.jsonl:1, key 'map': path '\.\./ds_other/maps/m\.png' leads outside"):
        ds = Dataset(root)
        ds.load_map(ds["q0"].map, sample=ds["q0"])
    ds = Dataset(root, allow_outside=True)
    assert ds.load_map(ds["q0"].map, sample=ds["q0"]).layers.shape == (len(CLASSES), 200, 200)


def test_a_sidecar_whose_bounds_are_upside_down_is_refused(tmp_path):
    """DSM01: bounds need y_max > y_min as well as x_max > x_min (a sidecar written [x0, y1, x1, y0])."""
    root = _dataset(tmp_path / "ds")
    (root / "maps" / "m.json").write_text(json.dumps({"resolution_m": 0.5, "bounds": [0, 100, 100, 0]}))
    ds = Dataset(root)
    with pytest.raises(DatasetError, match=r"m\.json.*key 'bounds'.*needs x_max > x_min and y_max > y_min"):
        ds.map_frame(ds["q0"].map, sample=ds["q0"])


# --- the map-index cache's key ------------------------------------------------------------------------------
def test_the_index_key_follows_the_sidecar_the_version_and_a_rewritten_map(tmp_path, monkeypatch):
    """MI01-MI03: the key hashes the map's PNG and its sidecar's bytes, the classes, the retriever and
    INDEX_VERSION: moving only the sidecar's bounds, bumping the version or rewriting the PNG each give another
    key; the same files give the same key. The files are first left 2 s old (past the racy-clean window, their
    ctime included), so that their hash is memoised and the memo must see the rewrite."""
    import time

    from bevclassic import mapindex
    from bevclassic.retrieval.pyramid import PyramidRetriever

    root = _dataset(tmp_path / "ds")
    png, side = root / "maps" / "m.png", root / "maps" / "m.json"
    time.sleep(mapindex._RACY_S + 0.1)
    r = PyramidRetriever()
    k0 = mapindex.index_key(png, CLASSES, r)
    assert mapindex.index_key(png, CLASSES, r) == k0
    assert (str(png.resolve()), str(side.resolve())) in mapindex._FILE_HASHES  # memoised: the memo is tested
    side.write_text(json.dumps({"resolution_m": 0.5, "bounds": [10.0, 0.0, 110.0, 100.0]}) + "\n")
    k1 = mapindex.index_key(png, CLASSES, r)
    assert k1 != k0
    monkeypatch.setattr(mapindex, "INDEX_VERSION", mapindex.INDEX_VERSION + 1)
    assert mapindex.index_key(png, CLASSES, r) != k1
    monkeypatch.undo()
    png.write_bytes(png.read_bytes() + b"\0")
    assert mapindex.index_key(png, CLASSES, r) not in (k0, k1)


def test_the_cache_cap_refuses_nan():
    """MI08: a cap of "nan" GB would compare false with every size (never prune): refused like -1."""
    from bevclassic.errors import InputError
    from bevclassic.mapindex import _cache_gb

    assert _cache_gb("0", "X") == 0.0 and _cache_gb("inf", "X") == float("inf")
    for bad in ("nan", "-1", "lots"):
        with pytest.raises(InputError, match="number of GB >= 0"):
            _cache_gb(bad, "X")


# --- file handling --------------------------------------------------------------------------------------------
def test_an_atomic_write_gives_a_new_file_the_usual_mode_and_keeps_a_replaced_one_s(tmp_path):
    """IO01, IO02: a new file is 0666 less the umask (not mkstemp's private 0600: a shared run folder's
    metrics.json was unreadable to the team); a replaced file keeps its own mode."""
    import os
    import stat

    from bevclassic._io import atomic_write_text

    old = os.umask(0o022)
    try:
        p = tmp_path / "new.json"
        atomic_write_text(p, "{}\n")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        os.chmod(p, 0o640)
        atomic_write_text(p, "{}\n")
        assert stat.S_IMODE(p.stat().st_mode) == 0o640 and p.read_text() == "{}\n"
    finally:
        os.umask(old)


def test_an_interrupted_atomic_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    """IO03: Ctrl-C inside the block (KeyboardInterrupt is no OSError) removes the temp file; the old file
    is kept as it was."""
    from bevclassic._io import atomic_writer

    p = tmp_path / "report.md"
    p.write_text("old\n")
    with pytest.raises(KeyboardInterrupt):
        with atomic_writer(p) as f:
            f.write(b"new, half")
            raise KeyboardInterrupt
    assert sorted(x.name for x in tmp_path.iterdir()) == ["report.md"] and p.read_text() == "old\n"


def test_byte_windows_overlap_so_a_cut_pattern_is_found_whole(tmp_path):
    """IO07: each window after the first starts with the last ``overlap`` bytes of the one before (the
    Lanelet2 sniffing's ``type=lanelet`` tag cut by a window edge is found in the next)."""
    from bevclassic._io import byte_windows

    p = tmp_path / "b"
    p.write_bytes(b"0123456789abcdef")
    assert list(byte_windows(p, chunk=8, overlap=4)) == [b"01234567", b"456789abcdef"]


def test_a_folder_holding_only_a_stopped_run_s_lock_counts_as_empty(tmp_path):
    """IO09: the lock files a command leaves (empty, after every run) are no entries of a folder."""
    from bevclassic._io import LOCK_FILE, entries_besides_locks

    (tmp_path / LOCK_FILE).write_text("")
    (tmp_path / ".write.lock").write_text("")
    assert entries_besides_locks(tmp_path) == []
    (tmp_path / "a.txt").write_text("x")
    assert entries_besides_locks(tmp_path) == ["a.txt"]


def test_a_torn_last_line_is_cut_and_a_complete_one_gets_its_newline(tmp_path):
    """TT02, TT03: a kill mid-write leaves a last line without its newline. Torn JSON is cut off at the end of
    the line before (that line keeps its newline, so the next append starts a line of its own); a complete
    JSON line only lacking its newline is kept and ended."""
    from bevclassic.predictions import _repair_torn_tail

    p = tmp_path / "predictions.jsonl"
    p.write_bytes(b'{"id": "a"}\n{"id": "b", "sc')
    _repair_torn_tail(p)
    assert p.read_bytes() == b'{"id": "a"}\n'
    p.write_bytes(b'{"id": "a"}\n{"id": "b"}')
    _repair_torn_tail(p)
    assert p.read_bytes() == b'{"id": "a"}\n{"id": "b"}\n'
    _repair_torn_tail(p)
    assert p.read_bytes() == b'{"id": "a"}\n{"id": "b"}\n'


def test_a_scheduler_address_needs_a_dask_scheme_and_a_port_in_range():
    """DIS01, DIS02: ``tcp://head:0`` and ``http://head:8786`` are refused before any work (distributed waited
    60 s on them); ``tcp://head:8786``, ``head:8786`` and ``tls://[::1]:65535`` are addresses."""
    from bevclassic.dist import check_scheduler_address
    from bevclassic.errors import ConfigError

    for ok in ("tcp://head:8786", "head:8786", "tls://[::1]:65535"):
        assert check_scheduler_address(ok) == ok
    with pytest.raises(ConfigError, match="port 0 is not in 1..65535"):
        check_scheduler_address("tcp://head:0")
    with pytest.raises(ConfigError, match="'http' is not a scheme Dask speaks"):
        check_scheduler_address("http://head:8786")


def test_the_grid_record_gives_the_shortest_and_longest_cell_edge(tmp_path):
    """DSR04: metrics.json's ``grid.cell_edge_m`` of a 100 m x 60 m window cut 4 x 4 is [15, 25]: both edges of
    the rectangular cells, not the first twice."""
    ds = Dataset(_dataset(tmp_path / "ds", window=(0.0, 20.0, 100.0, 80.0)))
    assert ds.grid(ds["q0"]).cell_size == (25.0, 15.0)
    assert ds.grid_record() == {"grid_cells": 4, "cell_edge_m": [15.0, 25.0]}


def test_a_sample_s_digest_changes_with_the_grid_it_is_cut_by(tmp_path):
    """DSR07, DSR08: a prediction is resumed only while its sample's digest is unchanged: dataset.json's grid
    (grid_cells 4 -> 5 would score the old cells on the new grid) and a rewritten query file (same size, new
    mtime) each change it; reopening the same files does not."""
    import os

    root = _dataset(tmp_path / "ds")
    d0 = Dataset(root).digest(Dataset(root)["q0"])
    assert Dataset(root).digest(Dataset(root)["q0"]) == d0
    head = json.loads((root / "dataset.json").read_text())
    (root / "dataset.json").write_text(json.dumps({**head, "grid_cells": 5}))
    d1 = Dataset(root).digest(Dataset(root)["q0"])
    assert d1 != d0
    q = root / "queries" / "q0.png"
    st = q.stat()
    os.utime(q, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    assert Dataset(root).digest(Dataset(root)["q0"]) not in (d0, d1)


def test_validate_warns_of_a_pose_outside_its_window_and_of_a_yaw_in_degrees(tmp_path):
    """DSV01, DSV02: legal but likely mistakes, each a warning naming file, line and key: a true position
    outside the sample's search window (it can only score a miss) and a yaw of 90 (degrees, not radians)."""
    from bevclassic.dataset import validate_dataset

    root = _dataset(tmp_path / "ds", window=(60.0, 60.0, 100.0, 100.0))
    line = json.loads((root / "samples.jsonl").read_text())
    line["pose"]["yaw"] = 7.0
    (root / "samples.jsonl").write_text(json.dumps(line) + "\n")
    ds, errors, summary = validate_dataset(root)
    assert errors == []
    w = summary["warnings"]
    assert len(w) == 2
    assert "samples.jsonl:1, key 'pose'" in w[0] and "(50, 50) lies outside the sample's window" in w[0]
    assert "key 'pose.yaw'" in w[1] and "yaw 7 is more than 2 pi" in w[1]


def test_the_writer_refuses_a_sample_id_twice_and_a_window_cells_of_cell_m_cannot_cut(tmp_path):
    """DSW04, DSW06: a second sample "q0" and, with ``cell_m`` 30, a window 100 m wide are errors when added
    (the reader refused the whole dataset after it was written)."""
    fr = MapFrame((0.0, 0.0, 120.0, 120.0), 0.5)
    m = MapRaster(np.zeros((len(CLASSES),) + fr.shape, bool), CLASSES, fr)
    bev = BEVRaster(np.zeros((len(CLASSES), 4, 4), np.float32), CLASSES, EgoFrame((4, 4), 0.5))
    with DatasetWriter(tmp_path / "a", grid_cells=4) as w:
        rel, (q, _) = w.add_map("m", m), w.write_query("q", bev)
        w.add_sample(Sample(id="q0", map=rel, pose=Pose2D(5.0, 5.0, 0.0), query=q))
        with pytest.raises(ValueError, match="duplicate sample id 'q0'"):
            w.add_sample(Sample(id="q0", map=rel, pose=Pose2D(6.0, 5.0, 0.0), query=q))
    with DatasetWriter(tmp_path / "b", cell_m=30.0) as w:
        rel, (q, _) = w.add_map("m", m), w.write_query("q", bev)
        w.add_sample(Sample(id="ok", map=rel, window=(0.0, 0.0, 90.0, 60.0), pose=Pose2D(5.0, 5.0, 0.0), query=q))
        with pytest.raises(ValueError, match="sample 'bad'"):
            w.add_sample(Sample(id="bad", map=rel, window=(0.0, 0.0, 100.0, 60.0), pose=Pose2D(5.0, 5.0, 0.0),
                                query=q))


def test_a_map_png_of_the_transposed_size_is_refused(tmp_path):
    """DSR09: a 100 x 200 px map whose sidecar says 200 x 100 (same pixel count) is refused naming both sizes,
    before it is decoded."""
    import cv2

    root = _dataset(tmp_path / "ds")
    (root / "maps" / "m.json").write_text(json.dumps({"resolution_m": 0.5, "bounds": [0, 0, 100, 50]}))
    cv2.imwrite(str(root / "maps" / "m.png"), np.zeros((200, 100), np.uint8))
    ds = Dataset(root)
    with pytest.raises(DatasetError,
                       match=r"raster is 100 x 200 px but its sidecar bounds at 0\.5 m/px need 200 x 100"):
        ds.load_map(ds["q0"].map, sample=ds["q0"])


def test_a_lidar_sweep_more_than_250_m_off_is_named_as_a_world_pose():
    """DSV03: a ``lidar_history`` rel_pose 300 m from the current ego frame (a world pose written by mistake)
    is warned of; 200 m (within a lidar BEV's reach of any sweep) is not, nor a record without numbers."""
    from bevclassic.dataset.validate import SWEEP_REACH_M, _sweep_out_of_reach

    assert SWEEP_REACH_M == 250.0
    far = _sweep_out_of_reach({"rel_pose": {"x": 300.0, "y": 0.0, "yaw": 0.0}})
    assert far is not None and "300 m from the current ego frame" in far
    assert _sweep_out_of_reach({"rel_pose": {"x": 200.0, "y": 100.0, "yaw": 0.0}}) is None
    assert _sweep_out_of_reach({"rel_pose": {"x": "far", "y": 0.0}}) is None


def test_a_cache_holding_exactly_its_cap_keeps_every_index(tmp_path):
    """MI04: the cache is pruned "until the rest hold at most max_bytes": two index files of equal size under a cap
    of exactly their total both stay; one byte less and the least recently used goes."""
    import os

    from bevclassic import mapindex as MI
    from bevclassic.retrieval.pyramid import PyramidRetriever

    from test_retrieval import toy_town

    index = PyramidRetriever().prepare_map(toy_town(seed=5, size_m=200.0))
    folder = tmp_path / "cache"
    files = []
    for i in range(2):
        key = f"{i:x}" * 64
        files.append(MI.save_index(MI.cache_file(folder, f"maps/town{i}.png", key), index, key[:64]))
        os.utime(files[-1], (1.0e9 + 100 * i, 1.0e9 + 100 * i))
    total = sum(f.stat().st_size for f in files)
    assert MI.prune_cache(folder, max_bytes=total) == [] and all(f.exists() for f in files)
    assert MI.prune_cache(folder, max_bytes=total - 1) == [files[0]] and files[1].exists()
