"""Session 15's probe (eval/results/probe15_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file / line / key, or the right files)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.errors import InputError


# --- the map checks read sweeps through the one point reader (its cap, its record checks) ---------
def _nuscenes_sample(tmp_path, points: np.ndarray, nfeat=5):
    d = tmp_path / "sample"
    d.mkdir(parents=True)
    points.astype("<f4").tofile(d / "LIDAR_TOP.pcd.bin")
    eye = np.eye(4).tolist()
    (d / "calib_pose.json").write_text(json.dumps({"ego2global": eye, "lidar": {
        "file": "LIDAR_TOP.pcd.bin", "num_pts_feats": nfeat, "lidar2ego": eye}}))
    return d


def _sweep(n, rng):
    pts = np.zeros((n, 5))
    pts[:, :2] = rng.uniform(-20, 20, (n, 2))
    pts[:, 3] = rng.uniform(0, 255, n)
    pts[:, 4] = rng.integers(0, 32, n)
    return pts


def test_nuscenes_ground_points_keeps_the_point_cap_and_names_a_bad_file(tmp_path):
    from bevclassic.lidar import io as LIO
    from bevclassic.vector.checks import nuscenes_ground_points

    rng = np.random.default_rng(0)
    d = _nuscenes_sample(tmp_path, _sweep(300, rng))
    xy, E = nuscenes_ground_points(d)
    assert xy.shape == (300, 2) and np.allclose(E, np.eye(4))  # z = 0: every point on the ground
    LIO.set_max_points(100)
    try:
        with pytest.raises(InputError) as e:
            nuscenes_ground_points(d)
        assert "above the limit of 100 points" in str(e.value) and "LIDAR_TOP.pcd.bin" in str(e.value)
    finally:
        LIO.set_max_points(None)
    # a file that is not whole records: named, not a numpy reshape traceback
    with open(d / "LIDAR_TOP.pcd.bin", "ab") as f:
        f.write(b"\0\0\0\0")
    with pytest.raises(InputError, match="not a multiple of the nuscenes_bin record size"):
        nuscenes_ground_points(d)
    (d / "LIDAR_TOP.pcd.bin").unlink()
    with pytest.raises(InputError, match="lidar file not found"):
        nuscenes_ground_points(d)
    d2 = _nuscenes_sample(tmp_path / "b", _sweep(300, rng), nfeat=3)
    with pytest.raises(InputError, match="num_pts_feats 3"):
        nuscenes_ground_points(d2)


def test_av2_ground_points_keeps_the_point_cap(tmp_path, monkeypatch):
    from bevclassic.lidar import io as LIO
    from bevclassic.vector import checks

    log = tmp_path / "log"
    (log / "derived").mkdir(parents=True)
    rng = np.random.default_rng(1)
    xyz = np.c_[rng.uniform(-20, 20, (300, 2)), np.zeros(300)].astype(np.float32)
    ground = np.arange(300) % 2 == 0
    np.savez(log / "derived" / "7.npz", xyz=xyz, intensity=np.full(300, 9, np.float32), is_ground=ground)
    monkeypatch.setattr("bevclassic.builders.av2.read_av2_poses", lambda logdir: {7: np.eye(4)})
    xy, T, how = checks.av2_ground_points(log, 7)
    assert how == "is_ground" and len(xy) == 150 and np.allclose(xy, xyz[ground, :2], atol=1e-5)
    LIO.set_max_points(100)
    try:
        with pytest.raises(InputError, match="above the limit of 100 points"):
            checks.av2_ground_points(log, 7)
    finally:
        LIO.set_max_points(None)


# --- a bad limit in the environment: one error before the samples, in the library as in the CLI ---
@pytest.fixture(scope="module")
def town3(tmp_path_factory):
    from bevclassic.cli import main

    root = tmp_path_factory.mktemp("town3") / "d3"
    assert main(["synth", "--out", str(root), "--samples", "3", "--town-size", "800", "--seed", "34", "-q"]) == 0
    return root


@pytest.mark.parametrize("var", ["BEVCLASSIC_INDEX_CACHE_MAX_GB", "BEVCLASSIC_MAX_POINTS",
                                 "BEVCLASSIC_MAX_RASTER_MB"])
def test_library_evaluate_says_a_bad_limit_once_before_the_samples(tmp_path, town3, monkeypatch, var):
    """bc.evaluate ran every sample into the error row "InputError: key 'BEVCLASSIC_INDEX_CACHE_MAX_GB' ..."
    (the CLI alone checked the variables up front)."""
    import bevclassic as bc
    from bevclassic.cli import main

    monkeypatch.setenv("BEVCLASSIC_INDEX_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv(var, "-3")
    with pytest.raises(InputError) as e:
        bc.evaluate(town3, tmp_path / "run", plots=False)
    assert f"key '{var}'" in str(e.value) and "'-3'" in str(e.value)
    assert not (tmp_path / "run").exists()
    # the CLI says it through the same check: a usage error (exit 2), no run folder
    assert main(["eval", str(town3), "--out", str(tmp_path / "run"), "-q", "--no-plots"]) == 2
    assert not (tmp_path / "run").exists()


# --- index --prune names a folder that is not there ----------------------------------------------
def test_prune_refuses_an_out_that_is_not_a_folder_and_says_when_no_cache_exists(tmp_path, town3, monkeypatch,
                                                                                   capsys):
    from bevclassic.cli import main

    monkeypatch.delenv("BEVCLASSIC_INDEX_CACHE", raising=False)
    for out, what in ((tmp_path / "typo", "does not exist"), (town3 / "town.png", "is a file")):
        assert main(["index", str(town3), "--prune", "--out", str(out)]) == 2
        assert f"--prune --out {out} {what}" in capsys.readouterr().err
    assert not (tmp_path / "typo").exists()
    monkeypatch.setenv("BEVCLASSIC_INDEX_CACHE", str(tmp_path / "nocache"))
    assert main(["index", str(town3), "--prune"]) == 0
    assert "0 index file(s)" in (out := capsys.readouterr().out) and "no such folder: nothing cached yet" in out


# --- dataset.json: grid_cells is required (unless cell_m), version is the number 1 ----------------
def _header_only(tmp_path, **header):
    from test_dataset import _hand_made

    root = tmp_path / "hm"
    _hand_made(root)
    d = json.loads((root / "dataset.json").read_text())
    for k, v in header.items():
        if v is None:
            d.pop(k)
        else:
            d[k] = v
    (root / "dataset.json").write_text(json.dumps(d))
    return root


def test_a_header_without_grid_cells_or_cell_m_is_an_error_not_a_10x10_grid(tmp_path):
    """A third-party header that left out grid_cells was scored on a 10 x 10 grid its author never chose."""
    from bevclassic.dataset import Dataset
    from bevclassic.errors import DatasetError

    with pytest.raises(DatasetError) as e:
        Dataset(_header_only(tmp_path, grid_cells=None))
    assert "key 'grid_cells'" in str(e.value) and "missing required key" in str(e.value)
    assert "dataset.json" in str(e.value)
    ds = Dataset(_header_only(tmp_path / "c", grid_cells=None, cell_m=50))  # cell_m in its place: read
    assert ds.header.cell_m == 50
    with pytest.raises(DatasetError, match="key 'version'.*unsupported format version True"):
        Dataset(_header_only(tmp_path / "v", version=True))


# --- a transposed sensor matrix is refused, not half applied ------------------------------------
T_EGO_LIDAR = [[1, 0, 0, 0.9], [0, 1, 0, 0], [0, 0, 1, 1.8], [0, 0, 0, 1]]  # the format document's example
K_FRONT = [[1266, 0, 816], [0, 1266, 491], [0, 0, 1]]


def _sensor_dataset(tmp_path, T, K=K_FRONT):
    from test_dataset import _hand_made

    root = tmp_path / "sens"
    (root / "sensors").mkdir(parents=True)
    np.zeros((100, 4), "<f4").tofile(root / "sensors" / "s0.bin")
    (root / "sensors" / "s0.jpg").write_bytes(b"")
    line = {"id": "s0", "map": "maps/town.png", "pose": {"x": 1100.0, "y": 2100.0, "yaw": 0.0},
            "sensors": {"lidar": "sensors/s0.bin", "lidar_format": "kitti_bin", "T_ego_lidar": T,
                        "cameras": [{"name": "CAM_FRONT", "image": "sensors/s0.jpg", "K": K,
                                     "T_ego_cam": np.eye(4).tolist()}]}}
    return _hand_made(root, sample_lines=[line])


def test_a_transposed_T_ego_lidar_or_K_is_an_error_naming_line_and_key(tmp_path):
    """Column-major 4x4s put the 0.9 m / 1.8 m mounting offset in the last row, which applying the matrix
    to points ignores: the sweep sat 1.8 m too low, silently (a transposed K likewise lost cx, cy)."""
    from bevclassic.dataset import validate_dataset

    T_t = np.array(T_EGO_LIDAR).T.tolist()
    _, errors, _ = validate_dataset(_sensor_dataset(tmp_path / "a", T_t))
    assert len(errors) == 1, errors
    msg = str(errors[0])
    assert "samples.jsonl:1" in msg and "key 'sensors.T_ego_lidar'" in msg
    assert "last row is [0.9, 0.0, 1.8, 1.0], not [0, 0, 0, 1]: a transposed matrix?" in msg
    _, errors, _ = validate_dataset(_sensor_dataset(tmp_path / "b", T_EGO_LIDAR, K=np.array(K_FRONT).T.tolist()))
    assert len(errors) == 1 and "key 'sensors.cameras[0].K'" in str(errors[0]) and "transposed" in str(errors[0])
    _, errors, _ = validate_dataset(_sensor_dataset(tmp_path / "c", T_EGO_LIDAR))  # the document's example
    assert errors == []


def test_bev_and_the_point_reader_refuse_a_transposed_T(tmp_path, capsys):
    from bevclassic.camera.rig import Camera
    from bevclassic.cli import main
    from bevclassic.lidar.io import read_point_cloud

    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(-20, 20, (500, 2)), np.full(500, -1.8), rng.uniform(0, 1, 500)].astype("<f4")
    pts.tofile(tmp_path / "c.bin")
    T_t = np.array(T_EGO_LIDAR, float).T
    assert read_point_cloud(tmp_path / "c.bin", T=np.array(T_EGO_LIDAR, float)).xyz[:, 2] == pytest.approx(0, abs=1e-5)
    with pytest.raises(InputError, match="T_ego_lidar last row is .*transposed"):
        read_point_cloud(tmp_path / "c.bin", T=T_t)
    assert main(["bev", str(tmp_path / "c.bin"), "--out", str(tmp_path / "b"), "-q",
                 "--T", json.dumps(T_t.tolist())]) != 0
    assert "transposed matrix" in capsys.readouterr().err
    assert not (tmp_path / "b" / "bev.png").exists()
    with pytest.raises(ValueError, match="T_ego_cam last row"):
        Camera("CAM_FRONT", np.array(K_FRONT, float), T_t, (1600, 900))


# --- a file read as the wrong NumPy format is said so, not "pickled data ... load it unsafely" ----
@pytest.mark.parametrize("fmt", ["npy", "npz"])
def test_a_non_numpy_file_read_as_npy_or_npz_says_wrong_format_not_pickle(tmp_path, fmt):
    from bevclassic.lidar.io import read_point_cloud

    path = tmp_path / "sweep.bin"
    np.zeros((100, 4), "<f4").tofile(path)
    with pytest.raises(InputError) as e:
        read_point_cloud(path, fmt)
    msg = str(e.value)
    assert "pickle" not in msg and "unsafely" not in msg
    assert "wrong --format / lidar_format?" in msg and "key 'lidar_format'" in msg and "sweep.bin" in msg
    np.save(tmp_path / "ok.npy", np.zeros((100, 3), np.float32) + [1, 2, 3])  # a real .npy still reads
    assert read_point_cloud(tmp_path / "ok.npy").xyz[0].tolist() == [1, 2, 3]


# --- a 400-digit JSON integer is a number out of range, not an OverflowError traceback -----------
HUGE = "1" + "0" * 400


def test_a_json_integer_past_float_range_names_file_line_and_key(tmp_path, capsys):
    from bevclassic.cli import main
    from bevclassic.dataset import read_predictions, validate_dataset
    from bevclassic.errors import ConfigError
    from test_dataset import _hand_made

    root = _hand_made(tmp_path / "ds")
    lines = (root / "samples.jsonl").read_text().splitlines()
    lines[1] = lines[1].replace('"x": 1150.0', f'"x": {HUGE}')
    (root / "samples.jsonl").write_text("\n".join(lines) + "\n")
    _, errors, _ = validate_dataset(root)
    assert [str(e).split(str(root))[-1] for e in errors] == [
        "/samples.jsonl:2, key 'pose.x': must be a finite number, got inf"]
    lines[1] = lines[1].replace(f'"x": {HUGE}', '"x": 1150.0')
    (root / "samples.jsonl").write_text("\n".join(lines) + "\n")
    side = root / "maps" / "town.json"
    side.write_text(side.read_text().replace("2200]", f"{HUGE}]"))
    _, errors, _ = validate_dataset(root)
    assert any("town.json" in str(e) and "bounds" in str(e) for e in errors), errors
    pred = tmp_path / "predictions.jsonl"
    pred.write_text('{"id": "s0", "cell": [5, 5], "pose": {"x": 1, "y": 2, "yaw": 0}, "ok": true, '
                    f'"score": 1, "time_s": 0.1, "p_2m": {HUGE}}}\n')
    with pytest.raises(InputError, match=r"predictions.jsonl:1, key 'p_2m': must be a number in \[0, 1\], got inf"):
        read_predictions(pred)
    with pytest.raises(ConfigError, match="frames"):
        from bevclassic.presets import resolve
        from bevclassic.config import parse_overrides
        from bevclassic.localizer import Localizer

        Localizer(resolve(None, parse_overrides([f"frames={HUGE}"]))[1])


# --- bc.localize: grid_cells finer than the map's pixels, overrides not a mapping -----------------
def test_api_localize_refuses_cells_finer_than_pixels_and_overrides_that_are_no_mapping(town3):
    import bevclassic as bc
    from bevclassic.dataset import Dataset
    from bevclassic.errors import ConfigError

    ds = Dataset(town3)
    s = ds.samples[0]
    m, q = ds.load_map(s.map), ds.load_query(s)
    r = bc.localize(q, m, window=s.window, grid_cells=10)
    assert r.ok and np.hypot(r.pose.x - s.pose.x, r.pose.y - s.pose.y) < 2
    with pytest.raises(ValueError, match=r"grid_cells: 100000 x 100000 cells cut the 500 m x 500 m window "
                                         r"\[300.0, 0.0, 800.0, 500.0\] into cells of 0.005 m, finer than the map's "
                                         r"0.5 m pixels"):
        bc.localize(q, m, window=s.window, grid_cells=100000)  # was: MemoryError, 74.5 GiB
    assert bc.localize(q, m, window=s.window, grid_cells=1000).cell is not None  # 0.5 m cells: at the limit
    with pytest.raises(ConfigError, match="overrides must be a mapping"):
        bc.localize(q, m, window=s.window, overrides=["frames=2"])  # was: AttributeError 'list' ... 'items'


# --- validate's summary of a cell_m dataset ---------------------------------------------------------
def test_validate_summary_of_a_cell_m_dataset_says_its_cells_not_10x10(tmp_path, capsys):
    from bevclassic.cli import main

    root = _header_only(tmp_path, grid_cells=None, cell_m=50)
    assert main(["validate", str(root)]) == 0
    out = capsys.readouterr().out
    assert "grid      cells of 50 m (cell_m" in out and "10 x 10" not in out
    assert main(["validate", str(root), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["valid"] and report["cell_m"] == 50 and report["grid_cells"] is None
    assert main(["validate", str(_header_only(tmp_path / "g"))]) == 0  # grid_cells 10: as before
    assert "grid      10 x 10 cells" in capsys.readouterr().out


# --- bev: options that do not apply to the input are refused, not ignored --------------------------
def test_bev_refuses_T_or_format_for_a_dataset_sample_and_id_for_a_file(tmp_path, capsys):
    from bevclassic.cli import main

    ds = tmp_path / "ds"
    assert main(["synth", "--out", str(ds), "--samples", "1", "--town-size", "800", "--seed", "37", "-q",
                 "--sensors", "lidar"]) == 0
    sid = json.loads((ds / "samples.jsonl").read_text().splitlines()[0])["id"]
    shifted = json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 5.0], [0, 0, 0, 1]])
    assert main(["bev", str(ds), "--id", sid, "--out", str(tmp_path / "b"), "-q", "--T", shifted]) != 0
    assert "--T applies to a point-cloud file" in capsys.readouterr().err  # was: the sample's T, silently
    assert main(["bev", str(ds), "--id", sid, "--out", str(tmp_path / "b"), "-q", "--format", "kitti_bin"]) != 0
    assert "--format applies to a point-cloud file" in capsys.readouterr().err
    cloud = ds / json.loads((ds / "samples.jsonl").read_text().splitlines()[0])["sensors"]["lidar"]
    assert main(["bev", str(cloud), "--id", sid, "--out", str(tmp_path / "b"), "-q"]) != 0
    assert f"--id {sid} names a sample of a dataset folder" in capsys.readouterr().err
    assert main(["bev", str(cloud), "--history", "5", "--out", str(tmp_path / "b"), "-q"]) != 0
    assert "--history 5 accumulates a dataset sample's sensors.lidar_history" in capsys.readouterr().err
    assert not (tmp_path / "b" / "bev.png").exists()
    assert main(["bev", str(ds), "--id", sid, "--out", str(tmp_path / "b"), "-q"]) == 0
    assert (tmp_path / "b" / "bev.png").is_file()


# --- lidar_history without lidar_format: checked as the reader will read it ---------------------
def test_a_lidar_history_entry_whose_format_cannot_be_told_is_a_validate_error(tmp_path):
    """validate said "valid" and eval failed every such sample ("cannot tell the lidar format ...")."""
    from bevclassic.dataset import validate_dataset
    from test_dataset import _hand_made

    root = tmp_path / "lh"
    (root / "sensors").mkdir(parents=True)
    for name in ("now.bin", "earlier.dat", "earlier.bin"):
        np.zeros((100, 4), "<f4").tofile(root / "sensors" / name)

    def line(hist_file):
        return {"id": "s0", "map": "maps/town.png", "pose": {"x": 1100.0, "y": 2100.0, "yaw": 0.0},
                "sensors": {"lidar": "sensors/now.bin", "lidar_format": "kitti_bin",
                            "lidar_history": [{"lidar": hist_file, "rel_pose": {"x": -5, "y": 0, "yaw": 0}}]}}

    _hand_made(root, sample_lines=[line("sensors/earlier.dat")])
    _, errors, _ = validate_dataset(root)
    assert len(errors) == 1 and "samples.jsonl:1" in errors[0], errors
    assert "key 'sensors.lidar_history[0].lidar_format': missing, and 'sensors/earlier.dat' does not tell it" in errors[0]
    (root / "samples.jsonl").write_text(json.dumps(line("sensors/earlier.bin")) + "\n")  # .bin: kitti_bin
    assert validate_dataset(root)[1] == []


# --- `bevclassic plugins` lists the ranges the options are checked against ------------------------
@pytest.mark.parametrize("kind,name,key,listed,lowest", [
    ("segmenter", "camera", "ipm.max_range_m", "in (0, inf)", 0.01),
    ("segmenter", "camera", "ipm.shadow_step_m", "in (0, inf)", 0.01),
    ("segmenter", "lidar", "bev.ground.plane_iterations", "in [1, inf)", 1),
    ("segmenter", "lidar", "bev.ground.extent_m", "in (0, inf)", 1.0),
    ("segmenter", "lidar", "bev.march.max_range_m", "in (0, inf)", 5.0),
    ("aligner", "orb", "ratio", "in (0, 1]", 1.0),
    ("aligner", "orb", "ransac_px", "in (0, inf)", 0.5),
    ("aligner", "orb", "min_inliers", "in [3, inf)", 3),
    ("aligner", "ecc", "iterations", "in [1, inf)", 1),
    ("aligner", "ecc", "gauss_filter", "in [1, inf)", 1),
    ("retriever", "correlation", "radius_m", "in (0, 1000]", 10.0),  # bounded in session 19 (probe19)
    ("retriever", "descriptors", "radius_m", "in (0, inf)", 10.0),
    ("retriever", "pyramid", "radius_m", "in (0, 1000]", 10.0),
    ("retriever", "pyramid", "max_pairs", "in [1, inf)", 1),
    ("retriever", "pyramid", "place_stride_m", "in (0, inf)", 0.5),
    ("retriever", "pyramid", "place_candidates", "in [1, inf)", 1),
    ("retriever", "pyramid", "place_separation_m", "in (0, inf)", 0.5),
])
def test_plugins_lists_the_range_the_option_is_checked_against(capsys, kind, name, key, listed, lowest):
    """plugins said "in [0, inf)" for these, and 0 was refused ("must be positive", ">= 3", ...); the lidar
    ones at 0 failed later as an "empty raster" InputError instead of a range error."""
    from bevclassic.cli import main
    from bevclassic.errors import ConfigError
    from bevclassic.registry import create

    assert main(["plugins", "--json"]) == 0
    stage = next(s for s in json.loads(capsys.readouterr().out)["stages"] if (s["kind"], s["name"]) == (kind, name))
    assert stage["ranges"][key] == listed

    def opts(v):
        out = cur = {}
        *head, last = key.split(".")
        for p in head:
            cur[p] = {}
            cur = cur[p]
        cur[last] = v
        return out

    create(kind, name, opts(lowest))  # the listed range holds it
    lo = float(listed[4:].split(",")[0])
    with pytest.raises(ConfigError, match="out of range|must be"):
        create(kind, name, opts(type(lowest)(lo - 1) if isinstance(lowest, int) else lo))


# --- bev --camera-size is bounded -------------------------------------------------------------------
@pytest.mark.parametrize("size", ["0", "-5", "100000", "4.5"])
def test_bev_camera_size_outside_its_range_is_a_usage_error(tmp_path, capsys, size):
    """0 / -5 drew 1-pixel camera panels without a word; 100000 died in OpenCV asking 30 GB."""
    from bevclassic.cli import main

    with pytest.raises(SystemExit) as e:
        main(["bev", str(tmp_path / "c.bin"), "--out", str(tmp_path / "b"), "--camera-size", size])
    assert e.value.code == 2
    assert f"argument --camera-size: expected a whole number of pixels in [32, 2048], got '{size}'" in \
        capsys.readouterr().err


# --- --overwrite replaces a dataset, not someone's folder ------------------------------------------
def test_synth_overwrite_refuses_a_folder_that_holds_no_dataset(tmp_path, capsys):
    """`synth --out PROJECT --overwrite` wrote dataset.json, maps/town.png and town.png over a project's
    files of those names (README: folders the command did not write are refused)."""
    from bevclassic.cli import main

    folder = tmp_path / "project"
    (folder / "maps").mkdir(parents=True)
    (folder / "maps" / "town.png").write_bytes(b"my own map")
    (folder / "dataset.json").with_name("notes.txt").write_text("mine")
    args = ["synth", "--out", str(folder), "--samples", "1", "--town-size", "800", "--seed", "38", "-q"]
    assert main(args + ["--overwrite"]) != 0
    assert "is not empty and holds no dataset" in capsys.readouterr().err
    assert (folder / "maps" / "town.png").read_bytes() == b"my own map" and not (folder / "dataset.json").exists()
    ds = tmp_path / "ds"
    assert main(["synth", "--out", str(ds), "--samples", "1", "--town-size", "800", "--seed", "38", "-q"]) == 0
    assert main(["synth", "--out", str(ds), "--samples", "2", "--town-size", "800", "--seed", "39", "-q",
                 "--overwrite"]) == 0  # a dataset: replaced, as before
    assert len((ds / "samples.jsonl").read_text().splitlines()) == 2


# --- bc.evaluate with bc.preset(NAME) records the preset's name; a name string is said how to pass ---
def test_library_evaluate_names_a_builtin_preset_given_as_its_mapping(tmp_path, town3, monkeypatch):
    """bc.evaluate(ds, out, bc.preset("fast")) wrote "preset": "custom" into config.json and the report
    (and eval-compare's rows), so two baselines run this way could not be told apart."""
    import bevclassic as bc
    from bevclassic.errors import ConfigError

    monkeypatch.setenv("BEVCLASSIC_INDEX_CACHE", str(tmp_path / "cache"))
    bc.evaluate(town3, tmp_path / "a", bc.preset("fast"), limit=1, plots=False)
    assert json.loads((tmp_path / "a" / "config.json").read_text())["preset"] == "fast"
    assert (tmp_path / "a" / "report.md").read_text().startswith("# Evaluation: preset `fast`")
    changed = bc.preset("fast")
    changed["frames"] = 2
    bc.evaluate(town3, tmp_path / "b", changed, limit=1, plots=False)
    assert json.loads((tmp_path / "b" / "config.json").read_text())["preset"] == "custom"
    bc.evaluate(town3, tmp_path / "c", changed, label="fast-2f", limit=1, plots=False)
    assert json.loads((tmp_path / "c" / "config.json").read_text())["preset"] == "fast-2f"
    with pytest.raises(ConfigError, match=r"a preset by name is bc.preset\('accurate'\)"):
        bc.evaluate(town3, tmp_path / "d", "accurate")
    assert not (tmp_path / "d").exists()


# --- a FIFO named like a lock file does not hang the pruning ----------------------------------------
@pytest.mark.skipif(not hasattr(__import__("os"), "mkfifo"), reason="no FIFOs here")
def test_prune_is_not_stopped_by_a_fifo_or_folder_named_like_a_lock(tmp_path):
    """Opening the FIFO for writing waited for a reader forever: `index FOLDER --prune` hung (and every
    eval's save prunes its folder)."""
    import os
    import subprocess
    import sys

    folder = tmp_path / "cache"
    folder.mkdir()
    os.mkfifo(folder / "a-0123456789abcdef0123.npz.lock")
    (folder / "b-0123456789abcdef0123.npz.lock").mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    r = subprocess.run([sys.executable, "-m", "bevclassic", "index", str(folder), "--prune"], capture_output=True,
                       text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    assert "0 index file(s)" in r.stdout
    assert (folder / "a-0123456789abcdef0123.npz.lock").exists()  # not ours to remove: left alone


# --- train-retriever keeps its finished epochs when stopped -------------------------------------
def test_train_retriever_interrupted_keeps_the_last_finished_epoch(tmp_path, town3, monkeypatch, capsys):
    """Ctrl-C (or SIGTERM: "finished work is kept") at epoch 178 of 1000 left no file: every epoch lost."""
    pytest.importorskip("torch")
    import torch

    from bevclassic.cli import main
    from bevclassic.learned import train as T
    from bevclassic.learned.nets import load_model

    real, calls = T._batch_loss, {"n": 0}

    def stop_in_epoch_4(*a, **k):  # d3: one batch an epoch (3 samples x 4 windows < the batch size)
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(T, "_batch_loss", stop_in_epoch_4)
    out = tmp_path / "model.pt"
    assert main(["train-retriever", str(town3), "--out", str(out), "--epochs", "50", "--quiet"]) == 130
    err = capsys.readouterr().err
    partial = tmp_path / "model.pt.partial"
    assert f"stopped in epoch 4 of 50; the model of epoch 3 is kept in {partial}" in err
    assert not out.exists()  # an earlier model at --out would be replaced only by a finished run
    assert torch.load(partial, weights_only=False)["meta"]["epochs_done"] == 3
    load_model(partial)  # a usable model file
    monkeypatch.setattr(T, "_batch_loss", real)
    assert main(["train-retriever", str(town3), "--out", str(out), "--epochs", "2", "--quiet"]) == 0
    assert out.is_file() and not partial.exists()  # a finished run: the model, no partial left


# --- map render stopped halfway leaves no old PNG beside the new sidecar ---------------------------
def test_map_render_stopped_before_its_png_leaves_no_misplaced_base_map(tmp_path, monkeypatch):
    """The old PNG (window A) stayed beside the new sidecar (window B, same size, 100 m east): a base map
    that read fine and was 100 m off."""
    from bevclassic import raster
    from bevclassic.cli import main

    geo = tmp_path / "roads.geojson"
    geo.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "drivable_area"},
         "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [400, 0], [400, 20], [0, 20], [0, 0]]]}}]}))
    out = tmp_path / "maps" / "town.png"
    assert main(["map", "render", str(geo), "--out", str(out), "--window", "0", "-50", "100", "50"]) == 0
    real = raster.write_bitmask_png

    def stopped(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(raster, "write_bitmask_png", stopped)
    assert main(["map", "render", str(geo), "--out", str(out), "--window", "100", "-50", "200", "50"]) == 130
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["bounds"] == [100, -50, 200, 50]
    assert not out.exists()  # was: window A's pixels under window B's sidecar
    monkeypatch.setattr(raster, "write_bitmask_png", real)
    assert main(["map", "render", str(geo), "--out", str(out), "--window", "100", "-50", "200", "50"]) == 0
    assert out.is_file()


# --- dataset builders: counts and seeds are checked by the parser, not a traceback after the map ----
@pytest.mark.parametrize("argv,expected", [
    (["from-map", "MAP", "--samples", "1", "--frames", "0"], "argument --frames: expected a positive integer, got '0'"),
    (["from-map", "MAP", "--samples", "1", "--seed", "-1"], "argument --seed: expected a non-negative integer, got '-1'"),
    (["from-map", "MAP", "--samples", "0"], "argument --samples: expected a positive integer, got '0'"),
    (["av2", "LOG", "--history", "-1"], "argument --history: expected a non-negative integer, got '-1'"),
    (["nuscenes", "--dataroot", "R", "--max-samples", "0"], "argument --max-samples: expected a positive integer"),
])
def test_dataset_builders_check_counts_and_seeds_before_any_work(tmp_path, capsys, argv, expected):
    """--frames 0 / --seed -1: a ValueError traceback after the map was read and dataset.json, from_map.json and
    samples.jsonl.part written; av2 --history -1 built a dataset without history, silently."""
    from bevclassic.cli import main

    with pytest.raises(SystemExit) as e:
        main(["dataset", *argv, "--out", str(tmp_path / "ds")])
    assert e.value.code == 2 and expected in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


def test_synth_sensors_must_name_one(tmp_path, capsys):
    from bevclassic.cli import main

    with pytest.raises(SystemExit):
        main(["synth", "--out", str(tmp_path / "s"), "--sensors", ","])
    assert "argument --sensors: expected one or more of lidar, camera" in capsys.readouterr().err


def test_demo_seed_below_zero_is_a_usage_error(tmp_path, capsys):
    """demo --seed -1: a ValueError traceback from the town writer."""
    from bevclassic.cli import main

    with pytest.raises(SystemExit) as e:
        main(["demo", "--out", str(tmp_path / "d"), "--samples", "1", "--seed", "-1"])
    assert e.value.code == 2 and "argument --seed: expected a non-negative integer, got '-1'" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


# --- a sweep with no ground cell near the sensor; a sweep in millimetres ---------------------------
def test_ground_estimate_without_any_ground_cell_and_a_sweep_in_millimetres(tmp_path):
    """Every point beyond the ground surface's 75 m: UnboundLocalError 'keep' (a traceback from `bev`); a
    sweep in millimetres (an .npy, no layout check) went the same way instead of being named."""
    from bevclassic.lidar.ground import estimate_ground
    from bevclassic.lidar.io import read_point_cloud

    rng = np.random.default_rng(4)
    ang, r = rng.uniform(0, 2 * np.pi, 3000), rng.uniform(100, 400, 3000)
    xyz = np.c_[r * np.cos(ang), r * np.sin(ang), np.full(3000, -1.8)]
    g = estimate_ground(xyz)
    assert not g.support.any() and np.allclose(g.height, -1.8, atol=0.05)  # the plane, no own support
    pts = np.c_[rng.uniform(-30, 30, (500, 2)), np.full(500, -1.8), rng.uniform(0, 1, 500)]
    np.save(tmp_path / "m.npy", pts)
    assert len(read_point_cloud(tmp_path / "m.npy")) == 500
    pts[:, :3] *= 1000
    np.save(tmp_path / "mm.npy", pts)
    with pytest.raises(InputError, match=r"500 of 500 points lie more than 500 m from the sensor .*millimetres"):
        read_point_cloud(tmp_path / "mm.npy")


# --- a camera image or validity mask is sized from its header before it is decoded -----------------
def test_camera_image_and_query_valid_are_sized_before_decoding(tmp_path, monkeypatch):
    """A 30000 x 30000 JPEG of 14 MB decoded to 2.7 GB (then an RGB copy) before anything looked at it; a
    validity mask was decoded whole before its size was compared with the query's."""
    import cv2

    from bevclassic import raster
    from bevclassic.camera.rig import read_image
    from bevclassic.dataset import Dataset
    from bevclassic.errors import DatasetError
    from test_dataset import _hand_made

    img = tmp_path / "cam.jpg"
    cv2.imwrite(str(img), np.zeros((600, 1000, 3), np.uint8))
    assert read_image(img).shape == (600, 1000, 3)
    raster.set_max_raster_mb(1)  # 1000 x 600 x 6 bytes = 3.4 MiB
    try:
        with pytest.raises(raster.RasterTooLargeError, match=r"camera image cam.jpg would be 1000 x 600 px"):
            read_image(img, key="sensors.cameras[0].image")
    finally:
        raster.set_max_raster_mb(None)
    root = _hand_made(tmp_path / "ds")
    cv2.imwrite(str(root / "queries" / "big_valid.png"), np.ones((2000, 3000), np.uint8))
    lines = [json.loads(t) for t in (root / "samples.jsonl").read_text().splitlines()]
    lines[1]["query_valid"] = "queries/big_valid.png"
    (root / "samples.jsonl").write_text("\n".join(json.dumps(t) for t in lines) + "\n")
    ds = Dataset(root)
    real = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda p, *a: (_ for _ in ()).throw(AssertionError("decoded"))
                        if str(p).endswith("big_valid.png") else real(p, *a))
    with pytest.raises(DatasetError, match=r"samples.jsonl:2, key 'query_valid': validity mask shape \(2000, 3000\) "
                                           r"!= query shape \(200, 200\)"):
        ds.load_query(ds["s1"])


# --- an output or cache folder behind a dangling symlink ---------------------------------------------
def test_a_dangling_symlink_as_out_or_index_cache_is_named(tmp_path, town3, monkeypatch, capsys):
    """mkdir said "File exists: PATH" (eval, localize, synth, bev, index); as BEVCLASSIC_INDEX_CACHE every run
    built the index again without a word."""
    import os

    from bevclassic.cli import main

    link = tmp_path / "link"
    os.symlink(tmp_path / "nowhere" / "deep", link)
    why = f"{link} is a symlink to {tmp_path / 'nowhere' / 'deep'}, which does not exist"
    assert main(["eval", str(town3), "--out", str(link), "-q", "--no-plots"]) != 0
    assert why in capsys.readouterr().err
    assert main(["synth", "--out", str(link / "ds"), "--samples", "1", "-q"]) != 0
    assert why in capsys.readouterr().err
    monkeypatch.setenv("BEVCLASSIC_INDEX_CACHE", str(link))
    assert main(["index", str(town3)]) == 2
    assert why in capsys.readouterr().err
    assert main(["eval", str(town3), "--out", str(tmp_path / "run"), "-q", "--no-plots", "--limit", "1"]) == 0
    err = capsys.readouterr().err
    assert f"the map index cache {link} cannot be written ({why}" in err


def test_a_dangling_symlink_on_the_way_to_an_out_file_is_named(tmp_path, town3, capsys):
    import os

    from bevclassic.cli import main

    link = tmp_path / "link"
    os.symlink(tmp_path / "nowhere", link)
    why = f"{link} is a symlink to {tmp_path / 'nowhere'}, which does not exist"
    assert main(["index", str(town3 / "maps" / "town.png"), "--out", str(link / "town.npz")]) == 2
    assert why in capsys.readouterr().err  # before the build, not "File exists" after it
    assert main(["eval-compare", str(town3), "--out", str(link / "t.md")]) != 0
    assert why in capsys.readouterr().err
    geo = tmp_path / "roads.geojson"
    geo.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"layer": "drivable_area"},
         "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [400, 0], [400, 20], [0, 20], [0, 0]]]}}]}))
    assert main(["dataset", "from-map", str(geo), "--samples", "1", "--out", str(link / "ds")]) != 0
    assert why in capsys.readouterr().err


@pytest.mark.skipif(not hasattr(__import__("os"), "mkfifo"), reason="no FIFOs here")
def test_a_fifo_named_like_a_query_png_is_an_error_not_a_hang(tmp_path):
    """validate opened it to read the PNG header and waited for a writer forever."""
    import os
    import subprocess
    import sys

    from test_dataset import _hand_made

    root = _hand_made(tmp_path / "ds")
    (root / "queries" / "s0.png").unlink()
    os.mkfifo(root / "queries" / "s0.png")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    r = subprocess.run([sys.executable, "-m", "bevclassic", "validate", str(root)], capture_output=True, text=True,
                       timeout=60, env=env)
    assert r.returncode == 1
    assert "samples.jsonl:1, key 'query': not a regular file (a folder, a FIFO or a device)" in r.stderr


def test_localize_says_when_it_fused_fewer_frames_than_asked(tmp_path, town3, capsys):
    """`localize --set frames=3` on a sample without history printed nothing about it (eval does say so)."""
    from bevclassic.cli import main

    sid = json.loads((town3 / "samples.jsonl").read_text().splitlines()[0])["id"]
    assert main(["localize", str(town3), "--id", sid, "--out", str(tmp_path / "b"), "--set", "frames=3"]) == 0
    assert "  frames    1 of 3 fused (fewer than asked: the sample's history is shorter, a history frame cannot reach" \
        in capsys.readouterr().out
    assert main(["localize", str(town3), "--id", sid, "--out", str(tmp_path / "b")]) == 0
    assert "frames" not in capsys.readouterr().out.split("top-1 cell")[0]  # frames=1: nothing to say


def test_demo_help_says_what_a_rerun_reuses(tmp_path, capsys):
    """--help said "--fresh: delete OUT first (default: resume)": a re-run does not resume the evaluation (it
    deletes eval/ and runs it again, reusing only the generated dataset), and --fresh deletes only its parts."""
    from bevclassic.cli import main

    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--samples", "1", "--workers", "1", "-q"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "generating a synthetic town" not in printed  # the dataset is reused
    assert json.loads((out / "eval" / "metrics.json").read_text())["n_samples"] == 1
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: resume)" not in text and "the evaluation always runs again" in text


def test_eval_compare_names_a_hand_edited_value_in_metrics_json(tmp_path, town3, monkeypatch, capsys):
    """A string where eval writes a number ("top1x1": "x") was a ValueError traceback from the table."""
    import bevclassic as bc
    from bevclassic.cli import main

    monkeypatch.setenv("BEVCLASSIC_INDEX_CACHE", str(tmp_path / "cache"))
    bc.evaluate(town3, tmp_path / "run", limit=1, plots=False)
    assert main(["eval-compare", str(tmp_path / "run")]) == 0
    capsys.readouterr()
    path = tmp_path / "run" / "metrics.json"
    m = json.loads(path.read_text())
    m["splits"]["overall"]["top1x1"] = "x"
    path.write_text(json.dumps(m))
    assert main(["eval-compare", str(tmp_path / "run")]) != 0
    assert "metrics.json, key 'splits.overall.top1x1': must be a number (or null), got 'x'" in capsys.readouterr().err
    m["splits"]["overall"]["top1x1"] = 1.0
    path.write_text(json.dumps(m))
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    cfg["localizer"] = 5
    (tmp_path / "run" / "config.json").write_text(json.dumps(cfg))
    assert main(["eval-compare", str(tmp_path / "run")]) != 0  # was: AttributeError 'int' ... 'get'
    assert "config.json, key 'localizer': must be an object of localizer options, got 5" in capsys.readouterr().err


# --- probe15's found-and-left, fixed by the lead -----------------------------------------------------
def _tiny_dataset(tmp_path):
    from bevclassic.dataset import DatasetWriter, Sample
    from bevclassic.geometry import EgoFrame, Pose2D
    from bevclassic.raster import render_query

    from test_retrieval import toy_town

    town = toy_town(seed=5, size_m=200.0)
    with DatasetWriter(tmp_path / "ds", classes=town.classes, grid_cells=4) as w:
        rel = w.add_map("town", town)
        pose = Pose2D(101.0, 98.0, 0.7)
        q, _ = w.write_query("q0", render_query(town, pose, EgoFrame((120, 120), 0.5)))
        w.add_sample(Sample(id="q0", map=rel, window=(40.0, 40.0, 160.0, 160.0), pose=pose, query=q))
    return tmp_path / "ds"


def test_eval_limit_zero_and_prune_with_build_flags_are_usage_errors(tmp_path, capsys):
    """eval --limit 0 wrote a report of dashes and exited 0; index --prune ignored --preset / --set /
    --force without a word (a user might read --prune --preset lidar as 'prune the lidar indexes')."""
    from bevclassic.cli import main

    ds = _tiny_dataset(tmp_path)
    assert main(["eval", str(ds), "--out", str(tmp_path / "r"), "--limit", "0", "-q"]) == 2
    assert "--limit must be >= 1" in capsys.readouterr().err and not (tmp_path / "r").exists()
    for extra in (["--preset", "lidar"], ["--set", "frames=2"], ["--force"]):
        assert main(["index", str(ds), "--prune", *extra]) == 2
        assert f"--prune builds nothing, so {extra[0]}" in capsys.readouterr().err
    assert main(["index", str(ds), "--prune"]) == 0


def test_a_dataset_given_by_its_json_file_says_to_give_the_folder(tmp_path):
    from bevclassic.dataset import Dataset
    from bevclassic.errors import DatasetError

    ds = _tiny_dataset(tmp_path)
    with pytest.raises(DatasetError, match=r"is a file; a dataset is its folder") as e:
        Dataset(ds / "dataset.json")
    assert str(ds) in str(e.value)


def test_a_truncated_npy_sweep_says_truncated(tmp_path):
    from bevclassic.lidar.io import read_point_cloud

    a = np.zeros((300, 4), np.float32)
    np.save(tmp_path / "s.npy", a)
    data = (tmp_path / "s.npy").read_bytes()
    (tmp_path / "s.npy").write_bytes(data[:len(data) // 2])
    with pytest.raises(InputError, match="truncated file") as e:
        read_point_cloud(tmp_path / "s.npy")
    assert "s.npy" in str(e.value) and "mmap length" not in str(e.value)


def test_av2_ground_height_surface_is_size_checked_before_it_is_read(tmp_path, monkeypatch):
    from bevclassic.vector import checks

    log = tmp_path / "log"
    (log / "map").mkdir(parents=True)
    (log / "map" / "x_Sim2_city.json").write_text(json.dumps({"R": [1, 0, 0, 1], "t": [0, 0], "s": 1.0}))
    # a header promising 200,000 x 200,000 float32 (160 GB), with no data behind it
    header = {"descr": "<f4", "fortran_order": False, "shape": (200_000, 200_000)}
    with open(log / "map" / "x_ground_height_surface____.npy", "wb") as f:
        np.lib.format.write_array_header_1_0(f, header)
        f.write(b"\0" * 64)
    city = np.zeros((10, 3))
    with pytest.raises(InputError, match="ground-height surface") as e:
        checks._near_ground_surface(log, city, 0.3)
    assert "ground_height_surface" in str(e.value)
    np.save(log / "map" / "x_ground_height_surface____.npy", np.zeros((4, 4, 2), np.float32))
    with pytest.raises(InputError, match="one 2-D array"):
        checks._near_ground_surface(log, city, 0.3)
    np.save(log / "map" / "x_ground_height_surface____.npy", np.zeros((40, 40), np.float32))
    assert checks._near_ground_surface(log, city, 0.3).shape == (10,)
