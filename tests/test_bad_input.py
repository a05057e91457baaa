"""Bad input a careful user would invent, run through the CLI in-process: each probe ends
in the right result or a one-line message naming the file, line and key, exit 1 or 2,
never a traceback. A growing table (issue 15): add a row for every new probe.

Each row: (probe id, how the hand-made dataset is broken, command, exit code, fragments
that the message must hold). ``{root}`` in a fragment is the dataset folder.
"""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from bevclassic.cli import main
from bevclassic.dataset import Dataset, read_predictions
from bevclassic.errors import DatasetError, InputError
from test_dataset import _hand_made

S = "samples.jsonl"


# --- how to break a dataset -------------------------------------------------------------
def _lines(root):
    return [json.loads(t) for t in (root / S).read_text().splitlines() if t.strip()]


def _write_lines(root, lines):
    (root / S).write_text("".join((ln if isinstance(ln, str) else json.dumps(ln)) + "\n" for ln in lines))


def sample(i=0, **changes):
    """Line ``i`` of samples.jsonl with ``changes`` (a value of ... deletes the key)."""
    def go(root):
        lines = _lines(root)
        for k, v in changes.items():
            if v is ...:
                lines[i].pop(k, None)
            else:
                lines[i][k] = v(root) if callable(v) else v
        _write_lines(root, lines)
    return go


def raw_samples(data: bytes):
    def go(root):
        (root / S).write_bytes(data)
    return go


def header(**changes):
    def go(root):
        d = json.loads((root / "dataset.json").read_text())
        d.update(changes)
        (root / "dataset.json").write_text(json.dumps(d))
    return go


def sidecar(**changes):
    def go(root):
        p = root / "maps" / "town.json"
        d = json.loads(p.read_text())
        d.update(changes)
        p.write_text(json.dumps(d))
    return go


def image(rel, img):
    def go(root):
        if img is None:
            (root / rel).write_bytes(b"")
        else:
            cv2.imwrite(str(root / rel), img)
    return go


def symlink_out(rel):
    """``rel`` becomes a symlink to a file outside the dataset folder."""
    def go(root):
        outside = root.parent / "outside.png"
        outside.write_bytes((root / rel).read_bytes())
        (root / rel).unlink()
        os.symlink(outside, root / rel)
    return go


def outside_file(root):
    (root.parent / "outside").mkdir(exist_ok=True)
    cv2.imwrite(str(root.parent / "outside" / "x.png"), np.zeros((200, 200), np.uint8))
    return "../outside/x.png"


def both(*fs):
    def go(root):
        for f in fs:
            f(root)
    return go


def lidar_sample(**sensors):
    base = {"lidar": "sensors/a.bin", "lidar_format": "kitti_bin"}
    base.update(sensors)

    def go(root):
        (root / "sensors").mkdir(exist_ok=True)
        np.zeros((10, 4), np.float32).tofile(root / "sensors" / "a.bin")
        sample(0, sensors=base)(root)
    return go


CAM = {"name": "CAM_FRONT", "image": "sensors/c.jpg", "K": np.eye(3).tolist(), "T_ego_cam": np.eye(4).tolist()}
RGB = np.zeros((200, 200, 3), np.uint8)
Q150 = np.zeros((120, 150), np.uint8)

# --- the table ----------------------------------------------------------------------------
PROBES = [
    # paths outside the dataset folder (format v1: every path is relative to it)
    ("query ../outside", sample(0, query=outside_file), "validate", 1,
     [f"{S}:1", "key 'query'", "'../outside/x.png' leads outside the dataset folder", "--allow-outside-paths"]),
    ("query absolute", sample(0, query=lambda r: str(r / "queries" / "s0.png")), "validate", 1,
     [f"{S}:1", "key 'query'", "absolute path"]),
    ("query symlink out", symlink_out("queries/s0.png"), "validate", 1,
     [f"{S}:1", "key 'query'", "leads outside the dataset folder"]),
    ("query ../outside, eval", sample(0, query=outside_file), "eval", 1, [f"{S}:1", "key 'query'", "outside"]),
    ("symlink out, header allows it", both(symlink_out("queries/s0.png"), header(allow_outside_paths=True)),
     "validate", 0, []),
    ("allow_outside_paths 'yes'", header(allow_outside_paths="yes"), "validate", 1,
     ["dataset.json", "key 'allow_outside_paths'"]),
    ("map ..", sample(1, map="maps/../../ds2/maps/town.png"), "validate", 1, [f"{S}:2", "key 'map'", "outside"]),
    ("sidecar symlink out", symlink_out("maps/town.json"), "validate", 1, [f"{S}:1", "key 'map'", "outside"]),
    ("history query ..", sample(0, history=[{"query": "../x.png", "rel_pose": {"x": 0, "y": 0, "yaw": 0}}]),
     "validate", 1, [f"{S}:1", "key 'history[0].query'", "outside"]),
    ("query_valid ..", sample(0, query_valid="queries/../../v.png"), "validate", 1,
     [f"{S}:1", "key 'query_valid'", "outside"]),
    ("history query_valid not a string",
     sample(0, history=[{"query": "queries/s0_prev.png", "query_valid": 3, "rel_pose": {"x": 0, "y": 0, "yaw": 0}}]),
     "validate", 1, [f"{S}:1", "key 'history[0].query_valid'", "path string"]),
    ("lidar ..", lidar_sample(lidar="../a.bin"), "validate", 1, [f"{S}:1", "key 'sensors.lidar'", "outside"]),
    ("camera image absolute", lidar_sample(cameras=[dict(CAM, image="/etc/passwd")]), "validate", 1,
     [f"{S}:1", "key 'sensors.cameras[0].image'", "absolute"]),
    ("camera image not a string", lidar_sample(cameras=[dict(CAM, image=7)]), "validate", 1,
     [f"{S}:1", "key 'sensors.cameras[0].image'", "path string"]),
    # probe12b: numeric strings and booleans were converted to numbers silently
    ("camera K strings", lidar_sample(cameras=[dict(CAM, K=[["1266", "0", "816"], ["0", "1266", "491"], ["0", "0", "1"]])]),
     "validate", 1, [f"{S}:1", "key 'sensors.cameras[0].K'", "numbers"]),
    ("camera T booleans", lidar_sample(cameras=[dict(CAM, T_ego_cam=np.eye(4, dtype=bool).tolist())]), "validate", 1,
     [f"{S}:1", "key 'sensors.cameras[0].T_ego_cam'", "numbers"]),
    ("T_ego_lidar strings", lidar_sample(T_ego_lidar=np.eye(4).astype(str).tolist()), "validate", 1,
     [f"{S}:1", "key 'sensors.T_ego_lidar'", "numbers"]),
    ("lidar_history T NaN", lidar_sample(lidar_history=[{"lidar": "sensors/a.bin", "lidar_format": "kitti_bin",
                                                         "T_ego_lidar": [[float("nan")] * 4] * 4}]),
     "validate", 1, [f"{S}:1", "key 'sensors.lidar_history[0].T_ego_lidar'", "4x4"]),
    ("lidar_history rel_pose string", lidar_sample(lidar_history=[{"lidar": "sensors/a.bin", "lidar_format": "kitti_bin",
                                                                   "rel_pose": "behind"}]),
     "validate", 1, [f"{S}:1", "key 'sensors.lidar_history[0].rel_pose'"]),
    ("lidar_history format", lidar_sample(lidar_history=[{"lidar": "sensors/a.bin", "lidar_format": "lasfile"}]),
     "validate", 1, [f"{S}:1", "key 'sensors.lidar_history[0].lidar_format'"]),
    ("lidar_history not objects", lidar_sample(lidar_history=["sensors/a.bin"]), "validate", 1,
     [f"{S}:1", "key 'sensors.lidar_history[0]'"]),
    ("lidar_history ..", lidar_sample(lidar_history=[{"lidar": "../../b.bin", "rel_pose": {"x": 0, "y": 0, "yaw": 0}}]),
     "validate", 1, [f"{S}:1", "key 'sensors.lidar_history[0].lidar'", "outside"]),
    ("lidar file missing", lidar_sample(lidar="sensors/none.bin"), "validate", 1,
     [f"{S}:1", "key 'sensors.lidar'", "sensor file not found"]),
    # query rasters the pipeline cannot use
    ("query 150 x 120", both(image("queries/s0.png", Q150), image("queries/s0_prev.png", Q150)), "validate", 1,
     [f"{S}:1", "key 'query'", "150 x 120 px", "whole multiple of 4 m"]),
    ("query 150 x 120, eval", both(image("queries/s0.png", Q150), image("queries/s0_prev.png", Q150)), "eval", 1,
     [f"{S}:1", "key 'query'", "150 x 120 px"]),
    ("query_resolution_m 0.3", sample(0, query_resolution_m=0.3), "validate", 1,
     [f"{S}:1", "key 'query'", "at 0.3 m/px", "whole multiple"]),
    ("query_resolution_m 0", sample(0, query_resolution_m=0), "validate", 1,
     [f"{S}:1", "key 'query_resolution_m'", "positive"]),
    ("query_resolution_m string", sample(0, query_resolution_m="0.5"), "validate", 1,
     [f"{S}:1", "key 'query_resolution_m'", "finite number"]),
    ("query 0-byte PNG", image("queries/s0.png", None), "validate", 1, [f"{S}:1", "key 'query'", "not a PNG file"]),
    ("query 0-byte PNG, shallow", image("queries/s0.png", None), "validate-shallow", 0, []),
    ("query RGB PNG", image("queries/s0.png", RGB), "validate", 1,
     [f"{S}:1", "key 'query'", "single-channel 8-bit"]),
    ("query 16-bit PNG", image("queries/s0.png", np.zeros((200, 200), np.uint16)), "validate", 1,
     [f"{S}:1", "key 'query'", "single-channel 8-bit"]),
    ("history frame missing", sample(0, history=[{"query": "queries/gone.png", "rel_pose": {"x": 0, "y": 0, "yaw": 0}}]),
     "validate", 1, [f"{S}:1", "key 'history[0].query'", "not found"]),
    ("history shape differs", image("queries/s0_prev.png", np.zeros((160, 160), np.uint8)), "validate", 1,
     [f"{S}:1", "key 'history[0].query'", "!= query shape"]),
    ("query sets bit 6 of 6 classes", image("queries/s0.png", np.full((200, 200), 64, np.uint8)), "validate", 1,
     [f"{S}:1", "key 'query'", "bits above the 6 declared classes"]),
    # maps: dataset-wide, stop eval before localizing; validate reports them once
    ("map wrong size, eval", image("maps/town.png", np.zeros((400, 500), np.uint8)), "eval", 1,
     ["town.png", "raster is 500 x 400 px", "need 600 x 400"]),
    ("map wrong size, validate", image("maps/town.png", np.zeros((400, 500), np.uint8)), "validate", 1,
     ["raster is 500 x 400 px", "used by 2 samples", "1 error(s)"]),
    ("map 0-byte PNG, eval", image("maps/town.png", None), "eval", 1, ["town.png", "not a PNG file (0 bytes read)"]),
    ("map RGB PNG, eval", image("maps/town.png", np.zeros((400, 600, 3), np.uint8)), "eval", 1,
     ["town.png", "single-channel 8-bit PNG", "RGB"]),
    ("fewer classes declared, eval", header(classes=["drivable_area", "ped_crossing", "walkway", "stop_line",
                                                     "carpark_area"]), "eval", 1,
     ["town.png", "sets bits above the 5 declared classes"]),
    ("sidecar missing, eval", lambda r: (r / "maps" / "town.json").unlink(), "eval", 1,
     [f"{S}:1", "key 'map'", "sidecar not found"]),
    ("resolution_m negative", sidecar(resolution_m=-0.5), "validate", 1, ["town.json", "key 'resolution_m'", "positive"]),
    ("resolution_m huge", sidecar(resolution_m=1e9), "validate", 1, ["town.json", "key 'bounds'"]),
    ("resolution_m NaN", sidecar(resolution_m=float("nan")), "validate", 1, ["town.json", "key 'resolution_m'", "finite"]),
    ("bounds x_max < x_min", sidecar(bounds=[1300, 2000, 1000, 2200]), "validate", 1,
     ["town.json", "key 'bounds'", "x_max > x_min"]),
    ("bounds 3 numbers", sidecar(bounds=[0, 0, 1]), "validate", 1, ["town.json", "key 'bounds'"]),
    ("map is a folder", sample(0, map="maps"), "validate", 1, [f"{S}:1", "key 'map'", "is a folder, not a map raster"]),
    # samples.jsonl lines
    ("empty samples.jsonl", raw_samples(b""), "validate", 1, [S, "no samples"]),
    ("empty samples.jsonl, eval", raw_samples(b"\n\n"), "eval", 1, [S, "no samples"]),
    ("duplicate sample id", sample(1, id="s0"), "validate", 1, [f"{S}:2", "key 'id'", "duplicate id 's0': also on line 1"]),
    ("id not a string", sample(0, id=5), "validate", 1, [f"{S}:1", "key 'id'", "non-empty string"]),
    ("id missing", sample(1, id=...), "validate", 1, [f"{S}:2", "key 'id'", "missing"]),
    ("no query and no sensors", sample(1, query=...), "validate", 1, [f"{S}:2", "'query' or 'sensors'"]),
    ("query null", sample(1, query=None), "validate", 1, [f"{S}:2", "key 'query'", "'query' or 'sensors'"]),
    ("sensors empty, no query", sample(1, query=..., sensors={}), "validate", 1, [f"{S}:2", "'query' or 'sensors'"]),
    ("sensors a list", sample(1, sensors=[]), "validate", 1, [f"{S}:2", "key 'sensors'", "must be an object"]),
    ("pose x a string", sample(0, pose={"x": "1", "y": 2, "yaw": 0}), "validate", 1, [f"{S}:1", "key 'pose.x'"]),
    ("pose NaN", raw_samples(b'{"id": "a", "map": "maps/town.png", "query": "queries/s0.png", '
                             b'"pose": {"x": NaN, "y": 0, "yaw": 0}}\n'), "validate", 1, [f"{S}:1", "key 'pose.x'"]),
    ("rel_pose yaw Infinity", raw_samples(
        b'{"id": "a", "map": "maps/town.png", "query": "queries/s0.png", "history": [{"query": '
        b'"queries/s0_prev.png", "rel_pose": {"x": 0, "y": 0, "yaw": Infinity}}]}\n'), "validate", 1,
     [f"{S}:1", "key 'history[0].rel_pose.yaw'"]),
    ("window NaN", sample(0, window=[1000, 2000, float("nan"), 2200]), "validate", 1, [f"{S}:1", "key 'window[2]'"]),
    ("window outside map", sample(0, window=[0, 0, 500, 500]), "validate", 1, [f"{S}:1", "key 'window'", "not inside"]),
    # probe12: eval localized every sample, then failed scoring: no metrics, and the same on every resume
    ("window outside map, eval", sample(1, window=[0, 0, 500, 500]), "eval", 1,
     [f"{S}:2", "key 'window'", "not inside"]),
    ("window upside down", sample(0, window=[1200, 2000, 1000, 2200]), "validate", 1,
     [f"{S}:1", "key 'window'", "x_max > x_min"]),
    ("context night 'yes'", sample(0, context={"night": "yes"}), "validate", 1, [f"{S}:1", "key 'context.night'"]),
    ("history not a list", sample(0, history={"query": "queries/s0.png"}), "validate", 1, [f"{S}:1", "key 'history'"]),
    ("line is a list", raw_samples(b'[1, 2]\n'), "validate", 1, [f"{S}:1", "must be a JSON object"]),
    ("line is a string", raw_samples(b'"s0"\n'), "validate", 1, [f"{S}:1", "must be a JSON object"]),
    ("malformed JSON line 2", raw_samples(b'{"id": "a", "map": "maps/town.png", "query": "queries/s0.png"}\n{"id": \n'),
     "validate", 1, [f"{S}:2", "malformed JSON"]),
    ("torn line: the column where it ends", raw_samples(b'{"id": "a", "map": "maps/town.png"\n'), "validate", 1,
     [f"{S}:1", "malformed JSON (Expecting ',' delimiter at column 35)"]),   # probe12: said column 1
    ("not UTF-8 on line 2", raw_samples(b'{"id": "a", "map": "maps/town.png", "query": "queries/s0.png"}\n'
                                        b'{"id": "\xff"}\n'), "validate", 1, [f"{S}:2", "not UTF-8"]),
    ("nested 100000 deep", raw_samples(b"[" * 100000 + b"]" * 100000 + b"\n"), "validate", 1,
     [f"{S}:1", "nested too deeply"]),
    ("dataset.json nested 100000 deep", lambda r: (r / "dataset.json").write_text("[" * 100000 + "]" * 100000),
     "validate", 1, ["dataset.json", "nested too deeply"]),          # probe12: was a RecursionError traceback
    ("sidecar nested 100000 deep", lambda r: (r / "maps" / "town.json").write_text("[" * 100000 + "]" * 100000),
     "validate", 1, ["town.json", "nested too deeply"]),
    ("preset file nested 100000 deep", lambda r: (r / "deep.json").write_text("[" * 100000 + "]" * 100000),
     "eval --preset {root}/deep.json", 2, ["deep.json", "nested too deeply"]),
    ("lidar_format bogus", lidar_sample(lidar_format="las"), "validate", 1, [f"{S}:1", "key 'sensors.lidar_format'"]),
    ("T_ego_lidar NaN", lidar_sample(T_ego_lidar=[[float("nan")] * 4] * 4), "validate", 1,
     [f"{S}:1", "key 'sensors.T_ego_lidar'"]),
    # the right result: what a careful editor writes is still a valid dataset
    ("BOM", lambda r: (r / S).write_bytes(b"\xef\xbb\xbf" + (r / S).read_bytes()), "validate", 0, []),
    ("CRLF", lambda r: (r / S).write_bytes((r / S).read_bytes().replace(b"\n", b"\r\n")), "validate", 0, []),
    ("blank lines", lambda r: (r / S).write_bytes(b"\n" + (r / S).read_bytes().replace(b"\n", b"\n\n")), "validate", 0, []),
    # dataset.json
    ("classes duplicated", header(classes=["a", "a"]), "validate", 1, ["dataset.json", "key 'classes'", "distinct"]),
    ("classes 9", header(classes=[f"c{i}" for i in range(9)]), "validate", 1, ["dataset.json", "key 'classes'", "1-8"]),
    ("classes not strings", header(classes=[1, 2]), "validate", 1, ["dataset.json", "key 'classes'"]),
    ("grid_cells 0", header(grid_cells=0), "validate", 1, ["dataset.json", "key 'grid_cells'"]),
    ("grid_cells 2.5", header(grid_cells=2.5), "validate", 1, ["dataset.json", "key 'grid_cells'"]),
    ("version 2", header(version=2), "validate", 1, ["dataset.json", "key 'version'"]),
    ("dataset.json missing", lambda r: (r / "dataset.json").unlink(), "validate", 1, ["dataset.json", "not found"]),
    ("dataset folder missing", lambda r: None, "validate-missing", 1, ["dataset folder not found"]),
    ("bev --id unknown", lambda r: None, "bev-unknown-id", 1, [S, "key 'id'", "no sample with id 'nope'"]),
    # the query size is checked against the retriever the user picked
    ("coarse_resolution 3 m, eval", lambda r: None, "eval --set retriever.options.coarse_resolution=3", 1,
     [f"{S}:1", "key 'query'", "whole multiple of 3 m"]),
    ("coarse_resolution 3 m, validate", lambda r: None, "validate --set retriever.options.coarse_resolution=3", 1,
     [f"{S}:1", "key 'query'", "whole multiple of 3 m"]),
    ("query 150 x 120, lidar preset", both(image("queries/s0.png", Q150), image("queries/s0_prev.png", Q150)),
     # the lidar preset reads no query (no size error), but these samples have no lidar: eval refuses them,
     # and so does validate since probe17
     "validate --preset lidar", 1, ["key 'sensors'", "segmenter 'lidar' needs sensors.lidar"]),
    ("validate --preset nope", lambda r: None, "validate --preset nope", 2, ["unknown preset 'nope'"]),
    ("validate --set NaN", lambda r: None, "validate --set retriever.options.fine_resolution=NaN", 2,
     ["retriever[pyramid].fine_resolution: nan is out of range"]),
    # probe12: a retriever finer than the query (was a ZeroDivisionError traceback)
    ("coarse_resolution 1e-9, eval", lambda r: None, "eval --set retriever.options.coarse_resolution=1e-9", 1,
     [f"{S}:1", "key 'query'", "finer than the query's 0.5 m pixels"]),
    ("coarse_resolution 0.2, validate", lambda r: None, "validate --set retriever.options.coarse_resolution=0.2",
     1, [f"{S}:1", "key 'query'", "finer than the query's 0.5 m pixels"]),
    # probe12: cells finer than a map pixel (was a 74.5 GiB allocation per sample, each an error row)
    ("grid_cells 100000, eval", header(grid_cells=100000), "eval", 1,
     ["dataset.json", "key 'grid_cells'", "finer than the map's 0.5 m pixels"]),
    ("grid_cells 100000, validate", header(grid_cells=100000), "validate", 1,
     ["dataset.json", "key 'grid_cells'", "finer than the map's 0.5 m pixels"]),
    ("cell_m 333 on 500 m windows, validate", lambda r: (r / "dataset.json").write_text(json.dumps(
        {k: v for k, v in json.loads((r / "dataset.json").read_text()).items() if k != "grid_cells"}
        | {"cell_m": 333})), "validate", 1, [f"{S}:1", "key 'window'", "not a whole multiple of cell_m 333 m"]),
    ("cell_m 1e-9, eval", lambda r: (r / "dataset.json").write_text(json.dumps(
        {k: v for k, v in json.loads((r / "dataset.json").read_text()).items() if k != "grid_cells"}
        | {"cell_m": 1e-9})), "eval", 1, ["dataset.json", "key 'cell_m'", "finer than the map's 0.5 m pixels"]),
]


@pytest.mark.parametrize("mutate,command,code,fragments", [p[1:] for p in PROBES], ids=[p[0] for p in PROBES])
def test_probe(tmp_path, capsys, mutate, command, code, fragments):
    root = _hand_made(tmp_path / "ds")
    mutate(root)
    if command == "validate":
        argv = ["validate", str(root)]
    elif command == "validate-shallow":  # no raster is opened
        argv = ["validate", str(root), "--shallow"]
    elif command == "bev-unknown-id":
        argv = ["bev", str(root), "--id", "nope", "--out", str(tmp_path / "bev")]
    elif command == "validate-missing":
        argv = ["validate", str(tmp_path / "nope")]
    elif command.startswith("validate "):
        argv = ["validate", str(root), *command.split()[1:]]
    else:  # eval: a dataset-wide error must stop the run before localizing anything
        argv = ["eval", str(root), "--out", str(tmp_path / "run"), "--quiet", "--no-plots",
                *command.format(root=root).split()[1:]]
    assert main(argv) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for frag in fragments:
        assert frag.format(root=root) in err, err
    if code:
        # one line per error, then the count line (validate) / one line (eval)
        assert all(ln.startswith(("bevclassic", str(tmp_path), "/")) or "error(s) in" in ln
                   for ln in err.strip().splitlines()), err
    if command.startswith("eval") and code:
        assert not (tmp_path / "run" / "predictions.jsonl").exists()


def test_outside_paths_are_refused_when_loading_and_allowed_explicitly(tmp_path, capsys):
    root = _hand_made(tmp_path / "ds")
    sample(0, query=outside_file)(root)
    with pytest.raises(DatasetError, match=r"samples\.jsonl:1, key 'query': path '\.\./outside/x\.png' leads outside"):
        Dataset(root)
    ds = Dataset(root, allow_outside=True)
    assert ds.load_query(ds["s0"]).shape == (200, 200)
    assert main(["validate", str(root), "--allow-outside-paths"]) == 0
    assert "format v1, valid" in capsys.readouterr().out


def test_map_error_is_reported_once_for_all_its_samples(tmp_path):
    from bevclassic.dataset import validate_dataset

    root = _hand_made(tmp_path / "ds")
    sample(1, query="queries/s0.png")(root)
    image("maps/town.png", np.zeros((400, 500), np.uint8))(root)
    _, errors, _ = validate_dataset(root)
    assert len(errors) == 1 and "used by 2 samples" in errors[0], errors


def test_duplicate_prediction_ids_name_the_file_and_both_lines(tmp_path):
    p = tmp_path / "predictions.jsonl"
    p.write_text('{"id": "a", "ok": false}\n{"id": "b", "ok": false}\n{"id": "a", "ok": false}\n')
    with pytest.raises(InputError, match=r"predictions\.jsonl:3, key 'id': duplicate id 'a': also on line 1"):
        read_predictions(p)


def test_preflight_reads_headers_not_pixels(tmp_path, monkeypatch):
    """Dataset-wide checks decode one map and one query, not every query."""
    import bevclassic.dataset as D

    root = _hand_made(tmp_path / "ds")
    lines = _lines(root)
    _write_lines(root, lines + [dict(lines[1], id=f"x{i}") for i in range(20)])
    decoded = []
    real = D.reader.read_bitmask_png  # the reader's decoder
    monkeypatch.setattr(D.reader, "read_bitmask_png", lambda p, *a, **k: decoded.append(p) or real(p, *a, **k))
    D.Dataset(root).preflight(query_resolutions_m=(4.0,))
    assert len(decoded) == 2, decoded


# --- train-retriever: every option is checked before a dataset is read -------------------
@pytest.mark.parametrize("argv,fragment", [
    (["--lr", "-1"], "train-retriever.lr: -1.0 is out of range (allowed: in (0, inf))"),
    (["--lr", "nan"], "train-retriever.lr: nan is out of range"),
    (["--lr", "inf"], "train-retriever.lr: inf is out of range"),
    (["--batch-size", "0"], "train-retriever.batch_size: 0 is out of range (allowed: in [1, inf))"),
    (["--epochs", "0"], "train-retriever.epochs: 0 is out of range (allowed: in [1, inf))"),
    (["--windows-per-sample", "0"], "train-retriever.windows_per_sample: 0"),
    (["--threads", "-2"], "--threads must be >= 0"),
    (["--set", "model.dim=0"], "train-retriever.model.dim: 0"),
    (["--set", "sigma_d=0"], "train-retriever.sigma_d: 0.0 is out of range (allowed: in (0, inf))"),
    (["--set", "weight_decay=-1e-4"], "train-retriever.weight_decay: -0.0001"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_train_retriever_refuses_bad_options_up_front(tmp_path, capsys, argv, fragment):
    pytest.importorskip("torch")
    model = tmp_path / "m.pt"
    assert main(["train-retriever", str(tmp_path / "not-read"), "--out", str(model), "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err and "not found" not in err, err
    assert not model.exists()


def test_train_config_built_in_code_is_checked_too():
    pytest.importorskip("torch")
    from bevclassic.errors import ConfigError
    from bevclassic.learned.train import TrainConfig

    with pytest.raises(ConfigError, match=r"TrainConfig\.batch_size: 0"):
        TrainConfig(batch_size=0)


# --- predictions.jsonl (read by eval on resume, eval-compare and metrics) ----------------
@pytest.mark.parametrize("lines,match", [
    (['{"id": "a", "ok": false}', '{"id": "a", "ok": false}'], r":2, key 'id': duplicate id 'a': also on line 1"),
    (['{"id": "a", "score": NaN}'], r":1, key 'score': must be a finite number, got nan"),
    (['{"id": "a", "time_s": Infinity}'], r":1, key 'time_s': must be a finite number"),
    (['{"id": "a", "pose": {"x": 1, "y": NaN, "yaw": 0}}'], r":1, key 'pose\.y'"),
    (['{"id": "a", "cell": [1.5, 2]}'], r":1, key 'cell'"),
    (['{"id": "a", "p_2m": 1.5}'], r":1, key 'p_2m': must be a number in \[0, 1\]"),
    (['{"id": "a", "p_2m": NaN}'], r":1, key 'p_2m'"),
    (['{"id": "a", "hypotheses": [{"pose": {"x": 0, "y": 0, "yaw": 0}}]}'], r":1, key 'hypotheses\[0\]\.p_2m'"),
    (['{"id": 7}'], r":1, key 'id'"),
    (['[]'], r":1: each line must be a JSON object"),
    (['{"id": "a", "ok": "yes"}'], r":1, key 'ok'"),
    (['{"id": "a", "hypotheses": {}}'], r":1, key 'hypotheses': must be a list"),   # probe12: was no hypotheses
    (['{"id": "a", "hypotheses": 0}'], r":1, key 'hypotheses': must be a list"),
    (['{"id": "a", "time_s": -0.5}'], r":1, key 'time_s': must be >= 0"),   # probe12: was averaged into timing
], ids=lambda v: v[0][:40] if isinstance(v, list) else None)
def test_bad_prediction_lines_name_file_line_and_key(tmp_path, lines, match):
    p = tmp_path / "predictions.jsonl"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=match):
        read_predictions(p)


def test_validate_caps_the_errors_it_prints(tmp_path, capsys):
    root = _hand_made(tmp_path / "ds")
    lines = _lines(root)
    _write_lines(root, [dict(lines[1], id=f"x{i}", window=[0, 0, 10, 10]) for i in range(60)])
    assert main(["validate", str(root), "--max-errors", "5"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 6 and err[-1].endswith("60 error(s) in " + str(root) + " (55 more not shown; --max-errors 0 shows all)")


def test_eval_preflight_checks_only_the_samples_it_runs(tmp_path, capsys):
    root = _hand_made(tmp_path / "ds")
    sample(1, query="queries/q150.png")(root)
    image("queries/q150.png", Q150)(root)
    assert main(["eval", str(root), "--out", str(tmp_path / "r"), "--quiet", "--no-plots"]) == 1
    assert f"{S}:2, key 'query'" in capsys.readouterr().err
    ds = Dataset(root)
    ds.preflight(ds.samples[:1], query_resolutions_m=(4.0,))  # --limit 1 would not reach line 2


def test_a_missing_query_file_is_a_per_sample_error_not_a_dataset_wide_one(tmp_path, capsys):
    """Preflight stops only what every sample would hit: one missing query becomes that
    sample's ok:false row (re-tried on resume once restored), the others are localized."""
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    root = tmp_path / "ds"
    make_planted_dataset(root, n=3, seed=2)
    (root / "queries" / "s001.png").unlink()
    out = tmp_path / "run"
    assert main(["eval", str(root), "--out", str(out), "--quiet", "--no-plots", *PLANTED_SET]) == 0
    preds = read_predictions(out / "predictions.jsonl")
    assert sorted(preds) == ["s000", "s001", "s002"]
    assert not preds["s001"].ok and "raster file not found" in preds["s001"].extra["reason"]


def test_raster_guard_covers_segmenters_towns_and_search_canvases():
    """The one raster-size guard also stands before the lidar/camera BEV canvases, a synthetic town
    and an aligner's search canvas, whose sizes come from user options (size_m, resolution,
    town size, cell size): each is refused before allocating, naming what and the limit."""
    from bevclassic import registry
    from bevclassic.raster import RasterTooLargeError
    from bevclassic.synth.town import make_town

    for name in ("lidar", "camera"):
        with pytest.raises(RasterTooLargeError, match=f"{name} BEV of 2000 m"):
            registry.create("segmenter", name, {"size_m": 2000.0, "resolution": 0.02})
    with pytest.raises(RasterTooLargeError, match="synthetic town"):
        make_town(0, size_m=20000.0, resolution=0.05)
    from bevclassic.alignment._search import class_canvas
    from bevclassic.geometry import MapFrame
    from bevclassic.raster import CLASSES, MapRaster

    window = MapRaster(np.zeros((6, 20, 20), bool), CLASSES, MapFrame((0.0, 0.0, 10.0, 10.0), 0.5))
    with pytest.raises(RasterTooLargeError, match="search canvas"):
        class_canvas(window, CLASSES, (0.0, 0.0, 100000.0, 100000.0), 0.5)


@pytest.mark.parametrize("argv,fragment", [
    (["--window", "300"], "--window 300 m must be wider than twice the position error of +-200 m"),  # traceback
    (["--window", "900", "--town-size", "600"], "--window 900 m is larger than the town (600 m x 600 m)"),
])
def test_synth_window_checks_are_one_line_errors(tmp_path, capsys, argv, fragment):
    assert main(["synth", "--out", str(tmp_path / "d"), "--samples", "2", "-q", *argv]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err
    assert not (tmp_path / "d" / "samples.jsonl").exists()


# --- probe12 ------------------------------------------------------------------------------
def test_a_map_above_the_raster_limit_stops_eval_before_any_sample(tmp_path, capsys, monkeypatch):
    """Every sample would decode the map and fail: eval stops in its preflight (it wrote one
    error row per sample before), validate reports it once."""
    root = _hand_made(tmp_path / "ds")
    monkeypatch.setenv("BEVCLASSIC_MAX_RASTER_MB", "0.5")  # the 600 x 400 map needs ~1.6 MiB
    out = tmp_path / "run"
    assert main(["eval", str(root), "--out", str(out), "--quiet", "--no-plots"]) == 1
    err = capsys.readouterr().err
    assert "town.png" in err and "0.5 MiB raster limit" in err and "Traceback" not in err, err
    assert not (out / "predictions.jsonl").exists()
    assert main(["validate", str(root), "--shallow"]) == 1
    assert "0.5 MiB raster limit" in capsys.readouterr().err


def _predictions(tmp_path, lines):
    p = tmp_path / "predictions.jsonl"
    p.write_text("".join(json.dumps(ln) + "\n" for ln in lines))
    return p


@pytest.mark.parametrize("cell", [[10, 5], [-1, 5], [5, 10]])
def test_a_cell_outside_the_grid_is_an_error_naming_file_line_and_key(tmp_path, cell):
    """s0's grid is 10 x 10 with the truth in (5, 5): [-1, 5] scored as a top-3x3 miss and
    [10, 5] as a plain miss, silently; now it names the prediction's line."""
    from bevclassic.metrics import score_files

    root = _hand_made(tmp_path / "ds")
    pose = {"x": 1100.0, "y": 2100.0, "yaw": 0.0}
    p = _predictions(tmp_path, [{"id": "s1", "cell": [5, 5], "pose": pose},
                                {"id": "s0", "cell": cell, "pose": pose}])
    with pytest.raises(InputError, match=r"predictions\.jsonl:2, key 'cell': .*outside the sample's 10 x 10 grid"):
        score_files(root, p)
    p = _predictions(tmp_path, [{"id": "s0", "cell": [5, 5], "pose": pose}])
    assert score_files(root, p)["splits"]["overall"]["top1x1"] == 0.5  # s1 has no line: a miss


def test_predictions_of_another_dataset_are_an_error_not_all_misses(tmp_path):
    from bevclassic.metrics import score_files

    root = _hand_made(tmp_path / "ds")
    pose = {"x": 1100.0, "y": 2100.0, "yaw": 0.0}
    p = _predictions(tmp_path, [{"id": "s0", "cell": [5, 5], "pose": pose},
                                {"id": "synth0_00001", "cell": [5, 5], "pose": pose}])
    with pytest.raises(InputError, match=r"predictions\.jsonl:2, key 'id': no sample 'synth0_00001' in "):
        score_files(root, p)


@pytest.mark.parametrize("query,fragment", [
    (-np.ones((6, 200, 200), np.float32), r"values in \[0, 1\], got -1"),      # was a 'no structure' decline
    (np.full((6, 200, 200), 255, np.uint8), r"values in \[0, 1\], got .*255"),  # a 0/255 stack
    (np.full((200, 200), 0xC0, np.uint8), r"sets bits above the 6 classes"),     # was read as empty
])
def test_api_refuses_query_values_outside_the_format(query, fragment):
    import bevclassic as bc

    with pytest.raises(ValueError, match=fragment):
        bc.as_query(query)
    with pytest.raises(ValueError, match=fragment.replace("got", "got")):
        bc.as_map(query, resolution=0.5, bounds=(0, 0, 100, 100))


def test_a_point_cloud_of_strings_is_an_error_not_a_traceback(tmp_path, capsys):
    np.save(tmp_path / "s.npy", np.array([["a", "b", "c"]] * 60))
    assert main(["bev", str(tmp_path / "s.npy"), "--out", str(tmp_path / "bev")]) == 1
    err = capsys.readouterr().err
    assert "s.npy" in err and "numbers" in err and "Traceback" not in err, err


@pytest.mark.parametrize("point", [["0", "0"], [True, False]])
def test_geojson_coordinates_must_be_numbers(tmp_path, point):
    from bevclassic.vector.geojson import read_geojson

    ring = [point, [100, 0], [100, 100], [0, 100], [0, 0]]
    p = tmp_path / "m.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "drivable_area"},
         "geometry": {"type": "Polygon", "coordinates": [ring]}}]}))
    with pytest.raises(InputError, match=r"m\.geojson, key 'features\[0\]': .*not numbers"):
        read_geojson(p)


def test_osm_lanes_out_of_range_is_noted_like_a_bad_width(tmp_path):
    """lanes=100000 (or "2;3") silently fell back to the class's width; width=-5 was noted."""
    from bevclassic.vector import read_vector_map

    p = tmp_path / "m.osm"
    p.write_text("<?xml version='1.0'?><osm version='0.6'>"
                 "<node id='1' lat='49.0' lon='8.4'/><node id='2' lat='49.0' lon='8.401'/>"
                 "<way id='10'><nd ref='1'/><nd ref='2'/><tag k='highway' v='residential'/>"
                 "<tag k='lanes' v='100000'/></way></osm>")
    notes = read_vector_map(p, "osm").notes
    assert any("ignored lanes='100000' (not 1..12): 1x" in n for n in notes), notes


def test_localize_refuses_a_folder_it_did_not_write(tmp_path, capsys):
    """localize --out wrote composite.png, query.png ... over a user's files (and into an eval run
    folder); now a non-empty folder without bundle.json is refused before any work, and its own
    bundle folder is rewritten."""
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    root = tmp_path / "ds"
    make_planted_dataset(root, n=1, seed=2)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "composite.png").write_text("my picture")
    argv = ["localize", str(root), "--id", "s000", "-q", *PLANTED_SET]
    assert main([*argv, "--out", str(mine)]) == 1
    err = capsys.readouterr().err
    assert "is not a localize bundle" in err and "composite.png" in err and "Traceback" not in err, err
    assert (mine / "composite.png").read_text() == "my picture" and len(list(mine.iterdir())) == 1
    bundle = tmp_path / "bundle"
    assert main([*argv, "--out", str(bundle)]) == 0
    assert main([*argv, "--out", str(bundle)]) == 0  # its own folder: written again


def test_bev_refuses_a_folder_it_did_not_write(tmp_path, capsys):
    """bev --out wrote bev.png, bev_color.png ... over a user's files; now refused, its own
    folder (bev.json) rewritten."""
    pts = np.random.default_rng(0).uniform(-20, 20, (500, 4)).astype(np.float32)
    pts[:, 2] = 0.0
    pts[:, 3] = 0.5
    pts.tofile(tmp_path / "a.bin")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "bev.png").write_text("my picture")
    argv = ["bev", str(tmp_path / "a.bin"), "--format", "kitti_bin", "-q"]
    assert main([*argv, "--out", str(mine)]) == 1
    err = capsys.readouterr().err
    assert "is not a bev output folder" in err and "bev.png" in err, err
    assert (mine / "bev.png").read_text() == "my picture"
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0


def test_resume_localizes_again_the_samples_that_changed_since_their_prediction(tmp_path, capsys):
    """A dataset rewritten in place (synth --overwrite --town-size 800: same ids, new poses)
    resumed every old prediction and scored it against the new truth (R@1m 100 % -> 0 %, no
    word). Now a sample whose line or files changed is localized again, the others resume."""
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    root = tmp_path / "ds"
    make_planted_dataset(root, n=4, seed=2)
    out = tmp_path / "run"
    argv = ["eval", str(root), "--out", str(out), "--quiet", "--no-plots", *PLANTED_SET]
    assert main(argv) == 0
    capsys.readouterr()
    first = {ln for ln in (out / "predictions.jsonl").read_text().splitlines()}
    lines = _lines(root)
    lines[1]["pose"]["x"] += 50.0                                  # s001: new ground truth
    _write_lines(root, lines)
    q = root / lines[2]["query"]                                   # s002: its query file rewritten
    q.write_bytes(q.read_bytes())
    os.utime(q, ns=(1, 1))
    assert main(argv) == 0
    printed = capsys.readouterr()
    assert "2 localized now, 2 resumed" in printed.out, printed
    assert "2 sample(s) changed since their prediction was written" in printed.err, printed.err
    ids = [json.loads(t)["id"] for t in (out / "predictions.jsonl").read_text().splitlines()]
    assert sorted(ids) == ["s000", "s001", "s002", "s003"]
    kept = {ln for ln in first if json.loads(ln)["id"] in ("s000", "s003")}
    assert kept <= set((out / "predictions.jsonl").read_text().splitlines())  # byte for byte
    assert main(argv) == 0
    assert "0 localized now, 4 resumed" in capsys.readouterr().out


# CorruptionLevel.from_file reads a level file with config.from_mapping (as a preset file): "0.5" is the
# number 0.5 and "no" false there, as everywhere in the configs; the messages name the file and the field
@pytest.mark.parametrize("override,fragment", [
    ({"marking_drop": "half"}, "level.json.marking_drop: expected a number, got 'half'"),  # was a '<=' TypeError
    ({"marking_drop": 1.5}, "level.json.marking_drop: 1.5 is out of range (allowed: in [0, 1])"),
    ({"occlusion_sectors": [3, 1]}, "occlusion_sectors: [low, high] needs low <= high, got [3, 1]"),  # traceback
    ({"spurious_radius_m": 5}, "level.json.spurious_radius_m: expected a list, got 5"),  # traceback
    ({"occlusion_blob_m": [5, -1]}, "level.json.occlusion_blob_m[1]: -1.0 is out of range"),  # traceback
    ({"ego_footprint": "maybe"}, "level.json.ego_footprint: expected true/false, got 'maybe'"),  # was true
    ({"morph_px": -3}, "level.json.morph_px: -3 is out of range (allowed: in [0, 100])"),  # taken silently
    ({"morph_px": 1.5}, "level.json.morph_px: expected an integer, got 1.5"),
    ({"marking_piece_m": 0}, "level.json.marking_piece_m: 0.0 is out of range (allowed: in (0, inf]"),
    ({"jitter_scale_px": 0}, "level.json.jitter_scale_px: 0.0 is out of range (allowed: in (0, inf]"),
], ids=lambda v: next(iter(v)) if isinstance(v, dict) else None)
def test_synth_level_file_fields_are_checked_by_name(tmp_path, capsys, override, fragment):
    level = tmp_path / "level.json"
    level.write_text(json.dumps({"base": "noisy", **override}))
    out = tmp_path / "d"
    with pytest.raises(SystemExit) as e:  # an argparse type error: usage, exit 2
        main(["synth", "--out", str(out), "--samples", "2", "-q", "--level", str(level)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert fragment in err and "level.json" in err and "Traceback" not in err, err
    assert not out.exists()


def test_preset_file_must_be_an_object_and_a_run_config_reproduces_the_run(tmp_path, capsys):
    """--preset x.json holding a list was an AttributeError traceback; a run folder's
    config.json (kept "so every number can be reproduced") was refused: unknown key 'preset'."""
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    root = tmp_path / "ds"
    make_planted_dataset(root, n=2, seed=2)
    bad = tmp_path / "list.json"
    bad.write_text("[1, 2]")
    assert main(["eval", str(root), "--out", str(tmp_path / "r0"), "-q", "--preset", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "list.json" in err and "must be a JSON object" in err and "Traceback" not in err, err
    first = tmp_path / "r1"
    assert main(["eval", str(root), "--out", str(first), "-q", "--no-plots", *PLANTED_SET, "--set", "frames=2"]) == 0
    again = tmp_path / "r2"
    assert main(["eval", str(root), "--out", str(again), "-q", "--no-plots",
                 "--preset", str(first / "config.json")]) == 0, capsys.readouterr().err
    a, b = (json.loads((r / "config.json").read_text()) for r in (first, again))
    assert a["localizer"] == b["localizer"] and b["localizer"]["frames"] == 2
    assert (first / "predictions.jsonl").read_text().count("\n") == (again / "predictions.jsonl").read_text().count("\n")


@pytest.mark.parametrize("metrics,key", [
    ([], None),                                                   # was a TypeError traceback
    ({"splits": {}}, "splits.overall"),                           # was a KeyError traceback
    ({"splits": {s: {"n": 1} for s in ("overall", "day", "night", "rain")}}, "splits.overall.top1x1"),
], ids=["a list", "no splits", "split without rates"])
def test_eval_compare_names_the_metrics_file_and_key_it_cannot_read(tmp_path, capsys, metrics, key):
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    root = tmp_path / "ds"
    make_planted_dataset(root, n=2, seed=2)
    good, bad = tmp_path / "good", tmp_path / "bad"
    for run in (good, bad):
        assert main(["eval", str(root), "--out", str(run), "-q", "--no-plots", *PLANTED_SET]) == 0
    (bad / "metrics.json").write_text(json.dumps(metrics))
    capsys.readouterr()
    assert main(["eval-compare", str(good), str(bad)]) == 1
    err = capsys.readouterr().err
    assert str(bad / "metrics.json") in err and "Traceback" not in err, err
    assert (f"key '{key}'" in err) if key else ("must be a JSON object" in err), err


def test_a_line_without_end_is_refused_at_the_line_limit_not_read_whole(tmp_path, monkeypatch):
    """A samples.jsonl that is really a binary file (no newline in gigabytes) was read into
    memory whole before its first line failed; lines are now read up to a cap."""
    import bevclassic._io
    import bevclassic.dataset as D

    monkeypatch.setattr(bevclassic._io, "MAX_LINE_BYTES", 1000)  # the one limit of the JSON-lines reader
    p = tmp_path / "samples.jsonl"
    p.write_bytes(b'{"id": "a"}\n' + b"x" * 5000)
    seen = []
    with pytest.raises(DatasetError, match=r"samples\.jsonl:2: line longer than 1000 bytes"):
        for line, obj in D.read_jsonl(p):
            seen.append(line)
    assert seen == [1]


def test_torn_tail_repair_reads_the_tail_only_and_keeps_every_finished_line(tmp_path, monkeypatch):
    p = tmp_path / "predictions.jsonl"
    done = '{"id": "a", "ok": false}\n'
    p.write_text(done + '{"id": "b", "ok": false, "pad": "' + "x" * 200_000)  # torn, longer than a block
    assert list(read_predictions(p, repair_torn_tail=True)) == ["a"] and p.read_text() == done
    p.write_text(done + '{"id": "b", "ok": false}')  # complete, only its newline missing
    assert list(read_predictions(p, repair_torn_tail=True)) == ["a", "b"] and p.read_text().endswith("}\n")
    import bevclassic._io

    monkeypatch.setattr(bevclassic._io, "MAX_LINE_BYTES", 1000)
    p.write_bytes(done.encode() + b"x" * 5000)  # not ours: refused, not cut
    with pytest.raises(InputError, match="last line longer than 1000 bytes"):
        read_predictions(p, repair_torn_tail=True)
    assert p.stat().st_size == len(done) + 5000


def test_deeply_nested_json_is_one_line_everywhere_it_is_read(tmp_path, capsys):
    """--set values, calibration tables, synth level files and metrics.json nested 100000 deep
    were RecursionError tracebacks (samples.jsonl lines already said "nested too deeply")."""
    deep = "[" * 50000 + "]" * 50000
    (tmp_path / "deep.json").write_text(deep)
    root = _hand_made(tmp_path / "ds")
    ev = ["eval", str(root), "--out", str(tmp_path / "run"), "-q", "--no-plots"]
    for argv, code, fragment in [
        ([*ev, "--set", f"frames={deep}"], 2, "override frames: value nested too deeply"),
        ([*ev, "--set", f"calibration={tmp_path / 'deep.json'}"], 2, "deep.json: JSON nested too deeply"),
    ]:
        assert main(argv) == code
        err = capsys.readouterr().err
        assert fragment in err and "Traceback" not in err, err
    with pytest.raises(SystemExit):
        main(["synth", "--out", str(tmp_path / "s"), "--level", str(tmp_path / "deep.json")])
    assert "deep.json: JSON nested too deeply" in capsys.readouterr().err
    from bevclassic.report import load_run

    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics.json").write_text(deep)
    (tmp_path / "r" / "config.json").write_text("{}")
    with pytest.raises(InputError, match=r"metrics\.json: JSON nested too deeply"):
        load_run(tmp_path / "r")


def _die(ids):  # runs in an eval worker: the process dies as the OOM killer would end it
    os._exit(9)


def test_a_dead_worker_is_one_line_and_the_finished_samples_stay(tmp_path, capsys, monkeypatch):
    """A worker killed mid-run (SIGKILL / out of memory) ended eval with a RuntimeError traceback."""
    import bevclassic.evaluation as E
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    root = tmp_path / "ds"
    make_planted_dataset(root, n=4, seed=2)
    out = tmp_path / "run"
    argv = ["eval", str(root), "--out", str(out), "-q", "--no-plots", *PLANTED_SET]
    assert main([*argv, "--limit", "1"]) == 0
    monkeypatch.setattr(E, "_localize_chunk", _die)
    assert main([*argv, "--workers", "2"]) == 1
    err = capsys.readouterr().err
    assert "bevclassic eval: error: an eval worker process died" in err and "Traceback" not in err, err
    assert len(read_predictions(out / "predictions.jsonl")) == 1


def test_index_out_never_overwrites_a_file_that_is_not_an_index(tmp_path, capsys):
    """`index maps/town.png --out maps/town.png` (or any file of the user's) was 'rebuilt':
    the map replaced by a 59 MB .npz. Now refused; a stale index of ours is still rebuilt."""
    root = _hand_made(tmp_path / "ds")
    png = root / "maps" / "town.png"
    saved = png.read_bytes()
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    for target in (png, notes):
        before = target.read_bytes()
        assert main(["index", str(png), "--out", str(target)]) == 1
        err = capsys.readouterr().err
        assert "is not a map index" in err and str(target) in err and "Traceback" not in err, err
        assert target.read_bytes() == before
    assert png.read_bytes() == saved
    out = tmp_path / "town.npz"
    assert main(["index", str(png), "--out", str(out)]) == 0
    assert main(["index", str(png), "--out", str(out), "--set", "retriever.options.coarse_resolution=8"]) == 0
    assert "rebuilding" in capsys.readouterr().err  # stale (another configuration), ours: rebuilt


def test_frames_beyond_the_samples_history_are_said_not_reported_as_used(tmp_path, capsys):
    """--set frames=4 on samples without history localized each with 1 frame while the report
    and eval-compare said 'frames 4' (a 4-frame run that is not one, no word)."""
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    root = tmp_path / "ds"
    make_planted_dataset(root, n=3, seed=2)
    out = tmp_path / "run"
    assert main(["eval", str(root), "--out", str(out), "-q", "--no-plots", *PLANTED_SET, "--set", "frames=4"]) == 0
    printed = capsys.readouterr()
    assert "frames=4, but 3 of 3 sample(s) were localized with fewer (at most 1)" in printed.err, printed.err
    assert json.loads((out / "metrics.json").read_text())["frames_used"] == {"1": 3}
    assert "frames 4 (used: 1 frame x 3 samples)" in (out / "report.md").read_text()
    assert main(["eval-compare", str(out)]) == 0
    assert "| 4 (used <= 1) |" in capsys.readouterr().out


def test_only_the_history_frames_used_are_decoded(tmp_path, monkeypatch):
    """frames=4 on a sample carrying 200 history frames decoded all 200 (~1 MB each as float
    layers) and kept the last 3."""
    import bevclassic.dataset as D
    from bevclassic.localizer import load_inputs

    root = _hand_made(tmp_path / "ds")
    lines = _lines(root)
    lines[0]["history"] = [{"query": "queries/s0_prev.png", "rel_pose": {"x": -i, "y": 0, "yaw": 0}}
                           for i in range(200, 0, -1)]
    _write_lines(root, lines)
    ds = D.Dataset(root)
    decoded = []
    real = D.reader.read_bitmask_png  # the reader's decoder
    monkeypatch.setattr(D.reader, "read_bitmask_png", lambda p, *a, **k: decoded.append(p) or real(p, *a, **k))
    _, history = load_inputs(ds, ds["s0"], frames=4)
    assert [rel.x for _, rel in history] == [-3.0, -2.0, -1.0]  # the last three, oldest first
    assert len(decoded) == 1 + 3, len(decoded)


def test_synth_refuses_a_non_empty_folder_that_holds_no_dataset(tmp_path, capsys):
    """synth --out PROJECT wrote dataset.json, samples.jsonl, maps/, queries/, town.png among
    the user's files (their town.png overwritten); only a folder holding a dataset was refused."""
    mine = tmp_path / "project"
    (mine / "maps").mkdir(parents=True)
    (mine / "town.png").write_text("my picture")
    (mine / "maps" / "town.png").write_text("my map")
    assert main(["synth", "--out", str(mine), "--samples", "1", "-q"]) == 2
    err = capsys.readouterr().err
    assert "is not empty and holds no dataset" in err and "town.png" in err, err
    assert (mine / "town.png").read_text() == "my picture" and (mine / "maps" / "town.png").read_text() == "my map"
    assert sorted(p.name for p in mine.iterdir()) == ["maps", "town.png"]
    from bevclassic.dataset import DatasetWriter

    with pytest.raises(FileExistsError, match="is not empty and holds no dataset"):
        DatasetWriter(mine)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["synth", "--out", str(empty), "--samples", "1", "-q"]) == 0


def test_an_unknown_class_in_class_weights_is_refused_naming_it(tmp_path, capsys):
    """--set aligner.options.class_weights={"walkwy": 5} ran with the weight ignored (the
    retriever's channels already refused an unknown class)."""
    root = _hand_made(tmp_path / "ds")
    assert main(["eval", str(root), "--out", str(tmp_path / "run"), "-q", "--no-plots",
                 "--set", 'aligner.options.class_weights={"walkwy": 5}']) == 2
    err = capsys.readouterr().err
    assert "class_weights" in err and "unknown class 'walkwy'" in err and "did you mean 'walkway'" in err, err
    assert not (tmp_path / "run").exists()


# --- probe12b -----------------------------------------------------------------------------
def test_the_raster_limit_message_names_what_raises_it_for_this_command(tmp_path, capsys, monkeypatch):
    """eval has no --max-raster-mb: its message named it; now the environment variable only,
    and both where the command has the flag (map render)."""
    root = _hand_made(tmp_path / "ds")
    monkeypatch.setenv("BEVCLASSIC_MAX_RASTER_MB", "0.5")
    assert main(["eval", str(root), "--out", str(tmp_path / "run"), "--quiet", "--no-plots"]) == 1
    err = capsys.readouterr().err
    assert "BEVCLASSIC_MAX_RASTER_MB" in err and "--max-raster-mb" not in err, err
    assert main(["validate", str(root), "--shallow"]) == 1
    err = capsys.readouterr().err
    assert "BEVCLASSIC_MAX_RASTER_MB" in err and "--max-raster-mb" not in err, err
    src = tmp_path / "sq.geojson"
    src.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "drivable_area"},
         "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]}}]}))
    assert main(["map", "render", str(src), "--res", "0.01", "--out", str(tmp_path / "m.png")]) == 1
    err = capsys.readouterr().err
    assert "--max-raster-mb" in err and "BEVCLASSIC_MAX_RASTER_MB" in err, err


def test_validate_json_prints_the_errors_as_json_and_exits_1(tmp_path, capsys):
    root = _hand_made(tmp_path / "ds")
    sample(1, window=[0, 0, 10, 10])(root)
    assert main(["validate", str(root), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["valid"] is False and report["samples"] == 2
    (e,) = report["errors"]
    assert f"{S}:2, key 'window'" in e and "not inside the map bounds" in e
    # a folder that is no dataset at all: still one JSON report
    (tmp_path / "nods").mkdir()
    assert main(["validate", str(tmp_path / "nods"), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["valid"] is False and "dataset.json" in report["errors"][0]
    # a valid dataset: valid true, no errors
    sample(1, window=...)(root)
    assert main(["validate", str(root), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["valid"] is True and report["errors"] == [] and report["warnings"] == []


def test_a_true_pose_outside_its_window_is_a_validate_warning_naming_line_and_key(tmp_path, capsys):
    """The format does not forbid it (only a window outside the map is an error), so it is a
    warning: the dataset stays valid, but the user is told the sample can only score a miss."""
    root = _hand_made(tmp_path / "ds")
    sample(0, pose={"x": 1250.0, "y": 2100.0, "yaw": 0.0})(root)       # window x 1000..1200
    sample(1, pose={"x": 900.0, "y": 2100.0, "yaw": 0.0})(root)        # no window: the map, x 1000..1300
    assert main(["validate", str(root)]) == 0
    cap = capsys.readouterr()
    assert "format v1, valid" in cap.out
    warns = [ln for ln in cap.err.splitlines() if ln.startswith("warning")]
    assert len(warns) == 2, cap.err
    assert f"{S}:1, key 'pose'" in warns[0] and "outside" in warns[0] and "1250" in warns[0]
    assert f"{S}:2, key 'pose'" in warns[1] and "map" in warns[1]
    assert main(["validate", str(root), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["warnings"]) == 2 and report["valid"] is True
    sample(0, pose={"x": 1200.0, "y": 2200.0, "yaw": 0.0})(root)       # on the far corner: inside
    sample(1, pose={"x": 1100.0, "y": 2100.0, "yaw": 0.0})(root)
    assert main(["validate", str(root)]) == 0
    assert "warning" not in capsys.readouterr().err


def test_a_lock_of_another_host_is_not_said_to_be_gone(tmp_path):
    import socket

    from bevclassic._io import FolderLock

    other = {"pid": 4242, "host": socket.gethostname() + "-elsewhere", "started": 0.0, "command": "x"}
    (tmp_path / "run.lock").write_text(json.dumps(other))
    with FolderLock(tmp_path) as lock:
        text = lock.took_over_text
    assert "pid 4242" in text and "gone" not in text and "cannot be checked from here" in text, text
    (tmp_path / "run.lock").write_text(json.dumps(dict(other, host=socket.gethostname())))
    with FolderLock(tmp_path) as lock:
        assert "that process is gone" in lock.took_over_text


def test_workers_beyond_the_cpus_are_capped_with_a_note_and_below_one_refused(tmp_path, capsys, monkeypatch):
    """--workers 1000000 would start one process per chunk (hundreds of ~150 MB interpreters
    on a big dataset, for CPUs that are not there): capped at the CPUs available, and said.
    The library refused workers < 1 only in the CLI: evaluate(workers=0) ran in-process."""
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    from bevclassic import evaluation
    from bevclassic.errors import ConfigError

    root = tmp_path / "ds"
    make_planted_dataset(root, n=40, seed=2)
    seen = []

    def pool(root, cfg, ids, workers, writer, on_result, allow_outside=False):  # in-process, counted
        seen.append(workers)
        evaluation._init_state(root, cfg, allow_outside)
        try:
            for sid in ids:
                writer.write(evaluation._localize_one(sid))
        finally:
            evaluation._STATE.clear()

    monkeypatch.setattr(evaluation, "_run_pool", pool)
    cpus = evaluation.available_cpus()
    assert main(["eval", str(root), "--out", str(tmp_path / "r"), "--quiet", "--no-plots",
                 "--workers", "1000000", *PLANTED_SET]) == 0
    err = capsys.readouterr().err
    assert seen == ([cpus] if cpus > 1 else []) and f"workers 1000000: using {cpus}, the CPUs available" in err, (seen, err)
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["timing"]["last_call"]["workers"] == cpus
    for bad in (0, -3):
        with pytest.raises(ConfigError, match="workers must be >= 1"):
            evaluation.evaluate(root, tmp_path / f"r{bad}", {"retriever": {"name": "test-planted"}}, workers=bad)
        assert not (tmp_path / f"r{bad}").exists()


@pytest.mark.parametrize("address,fragment", [
    ("nope", "expected tcp://HOST:PORT"), ("", "expected tcp://HOST:PORT"), ("tcp://", "expected tcp://HOST:PORT"),
    ("http://127.0.0.1:8786", "'http' is not a scheme Dask speaks"), ("tcp://[::1", "expected tcp://HOST:PORT"),
    ("tcp://127.0.0.1:99999", "port 99999 is not in 1..65535"), ("tcp://127.0.0.1:0", "port 0 is not in 1..65535"),
])
def test_a_malformed_scheduler_address_is_one_line_at_once(tmp_path, capsys, address, fragment):
    """These waited 60 s, then a TimeoutError traceback from inside distributed (99999: a 30 s
    connect timeout): refused before any work, naming the option."""
    import time

    root = _hand_made(tmp_path / "ds")
    t0 = time.perf_counter()
    assert main(["eval", str(root), "--out", str(tmp_path / "run"), "--quiet", "--no-plots",
                 "--scheduler", address]) == 2
    err = capsys.readouterr().err
    assert time.perf_counter() - t0 < 10 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "--scheduler" in err and repr(address) in err and fragment in err, err
    assert not (tmp_path / "run").exists()


def test_well_formed_scheduler_addresses_pass_the_check():
    from bevclassic.dist import check_scheduler_address

    for a in ("tcp://head:8786", "127.0.0.1:8786", "tls://10.0.0.1:8786", "tcp://[::1]:8786", "ws://h-1.x:80"):
        assert check_scheduler_address(a) == a


def test_an_address_that_is_no_dask_scheduler_is_one_line_and_no_hang(tmp_path, capsys):
    """A port that answers, but not as Dask: distributed read the reply as a frame length (a
    MemoryError of 3 EiB) and the traceback escaped; its half-built client then hung 60 s in
    __del__ at exit with a second traceback. Now one line, at once, the client closed."""
    import gc
    import socket
    import threading
    import time

    pytest.importorskip("distributed")
    root = _hand_made(tmp_path / "ds")
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(5)

    def answer():
        while True:
            try:
                c, _ = srv.accept()
                c.sendall(b"HTTP/1.0 200 OK\r\n\r\nhello")
                c.close()
            except OSError:
                return

    threading.Thread(target=answer, daemon=True).start()
    t0 = time.perf_counter()
    try:
        assert main(["eval", str(root), "--out", str(tmp_path / "run"), "--quiet", "--no-plots",
                     "--scheduler", f"tcp://127.0.0.1:{srv.getsockname()[1]}"]) == 1
        gc.collect()  # a half-built client's __del__ would hang here
    finally:
        srv.close()
    err = capsys.readouterr().err
    assert time.perf_counter() - t0 < 15 and len(err.strip().splitlines()) == 1, err
    assert "its answer is not Dask's" in err and "Traceback" not in err, err


@pytest.mark.parametrize("part,name", [("data", "precious.csv"), ("eval", "notes.txt"), ("localize", "mine.png")])
@pytest.mark.parametrize("fresh", [False, True])
def test_demo_never_deletes_a_data_eval_or_localize_folder_it_did_not_write(tmp_path, capsys, part, name, fresh):
    """`demo --out PROJECT` where PROJECT holds only data/ (the user's dataset): the demo took
    data/ for its own cache, found no synth.json and deleted it with its files (eval/ and
    localize/ likewise, --fresh or not). Now refused before anything is touched."""
    out = tmp_path / "project"
    (out / part).mkdir(parents=True)
    (out / part / name).write_text("years of work")
    argv = ["demo", "--out", str(out), "--samples", "2", "--workers", "1", "-q"] + (["--fresh"] if fresh else [])
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert str(out / part) in err and name in err and "Traceback" not in err, err
    assert (out / part / name).read_text() == "years of work"
    assert sorted(p.name for p in out.iterdir()) == [part]


def test_eval_compare_says_when_the_runs_are_of_different_datasets_or_samples(tmp_path, capsys):
    """Runs of two datasets (or of --limit 2 and all of one) were set side by side in one table,
    no word: their rows are not a paired comparison. Now a note on stderr and in --out."""
    from test_cli import PLANTED_SET
    from test_pipeline import make_planted_dataset

    a, b = tmp_path / "a", tmp_path / "b"
    make_planted_dataset(a, n=3, seed=2)
    make_planted_dataset(b, n=3, seed=3)
    runs = {"ra": (a, []), "rb": (b, []), "ra2": (a, ["--limit", "2"]), "ra_again": (a, [])}
    for name, (ds, extra) in runs.items():
        assert main(["eval", str(ds), "--out", str(tmp_path / name), "-q", "--no-plots", *PLANTED_SET, *extra]) == 0
    capsys.readouterr()
    assert main(["eval-compare", str(tmp_path / "ra"), str(tmp_path / "ra_again")]) == 0
    # same dataset, same samples: no pairing note (the planted aligner's p_2m is noted as uncalibrated)
    assert "paired comparison" not in capsys.readouterr().err
    md = tmp_path / "t.md"
    assert main(["eval-compare", str(tmp_path / "ra"), str(tmp_path / "rb"), "--out", str(md)]) == 0
    err = capsys.readouterr().err
    assert "different datasets" in err and str(a) in err and str(b) in err, err
    assert "different datasets" in md.read_text()
    assert main(["eval-compare", str(tmp_path / "ra"), str(tmp_path / "ra2")]) == 0
    err = capsys.readouterr().err
    assert "different samples" in err and "ra2" in err and "limit 2" in err, err


def _calib(tmp_path, mutate):
    """A nuScenes calib_pose.json (the layout nuscenes_rig reads) with one field broken."""
    def eye4():
        return np.eye(4).tolist()

    cams = {n: {"file": f"{n}.jpg", "width": 1600, "height": 900, "cam2img": [[1266, 0, 816], [0, 1266, 491], [0, 0, 1]],
                "cam2ego": [[0, 0, 1, 1.7], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]], "lidar2cam": eye4()}
            for n in ("CAM_FRONT",)}
    d = {"ego2global": eye4(), "lidar": {"file": "l.bin", "lidar2ego": eye4()}, "cameras": cams}
    mutate(d)
    p = tmp_path / "calib_pose.json"
    p.write_text(json.dumps(d))
    return p


def _set(path, value):
    def go(d):
        *head, last = path
        for k in head:
            d = d[k]
        if value is ...:
            del d[last]
        else:
            d[last] = value
    return go


@pytest.mark.parametrize("mutate,key", [
    (_set(["cameras", "CAM_FRONT", "cam2img", 0, 0], float("nan")), "cameras.CAM_FRONT.cam2img"),  # ValueError tb
    (_set(["cameras", "CAM_FRONT", "cam2ego"], [[1, 2], [3, 4]]), "cameras.CAM_FRONT.cam2ego"),
    (_set(["cameras", "CAM_FRONT", "cam2ego"], (2 * np.eye(4)).tolist()), "cameras.CAM_FRONT"),  # no rotation
    (_set(["cameras", "CAM_FRONT", "cam2img"], "K"), "cameras.CAM_FRONT.cam2img"),
    (_set(["cameras", "CAM_FRONT", "width"], "wide"), "cameras.CAM_FRONT.width"),
    (_set(["cameras", "CAM_FRONT", "file"], ...), "cameras.CAM_FRONT.file"),          # KeyError traceback
    (_set(["cameras", "CAM_FRONT", "lidar2cam"], ...), "cameras.CAM_FRONT.lidar2cam"),
    (_set(["cameras", "CAM_FRONT", "lidar2cam", 1, 1], float("nan")), "cameras.CAM_FRONT.lidar2cam"),  # taken
    (_set(["lidar", "lidar2ego"], ...), "lidar.lidar2ego"),
    (_set(["ego2global", 0, 3], float("nan")), "ego2global"),                             # taken silently
    (_set(["cameras"], []), "cameras"),                                                   # AttributeError
    (_set(["lidar"], None), "lidar"),
], ids=["K NaN", "T 2x2", "T scaled", "K a string", "width a string", "no file", "no lidar2cam", "lidar2cam NaN",
        "no lidar2ego", "ego2global NaN", "cameras a list", "lidar null"])
def test_a_camera_calibration_file_names_the_field_it_cannot_use(tmp_path, mutate, key):
    from bevclassic.camera.rig import nuscenes_rig

    p = _calib(tmp_path, mutate)
    with pytest.raises(InputError) as e:
        nuscenes_rig(p, names=("CAM_FRONT",))
    assert e.value.file == str(p) and e.value.key == key, str(e.value)


def test_a_calibration_file_that_is_no_object_is_named(tmp_path):
    from bevclassic.camera.rig import nuscenes_rig

    p = tmp_path / "calib_pose.json"
    p.write_text("[1, 2]")
    with pytest.raises(InputError, match="must be a JSON object"):
        nuscenes_rig(p, names=("CAM_FRONT",))
    assert nuscenes_rig(_calib(tmp_path, lambda d: None), names=("CAM_FRONT",))["cameras"]["CAM_FRONT"].K[0, 0] == 1266


def test_map_render_says_when_the_window_was_grown_to_whole_pixels(tmp_path, capsys):
    """--window 0 0 100 0.1 at 0.5 m rendered [0, 0, 100, 0.5] (0 0 0.4 0.4: one pixel) with only the new
    bounds printed; now a note says the window was grown and from what."""
    src = tmp_path / "sq.geojson"
    src.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "drivable_area"},
         "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]}}]}))
    assert main(["map", "render", str(src), "--window", "0", "0", "100", "0.1", "--out", str(tmp_path / "m.png"),
                 "--no-preview"]) == 0
    out = capsys.readouterr().out
    assert "grown outward to whole 0.5 m pixels" in out and "[0, 0, 100, 0.1]" in out, out
    assert main(["map", "render", str(src), "--window", "0", "0", "50", "50", "--out", str(tmp_path / "n.png"),
                 "--no-preview"]) == 0
    assert "grown" not in capsys.readouterr().out
