"""Session 23's structural pass (eval/results/split23_notes.md): one reader, one check, one writer for each
job. Each test fails on the code before its change: a second copy that answered differently."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from _eval_modules import load_eval
from test_dataset import _hand_made


def _run_record(**extra) -> dict:
    return {"preset": "fast", "localizer": {"frames": 1}, "dataset": "/data/town", **extra}


# --- one reader of a run folder's config.json -------------------------------------------------------
def test_a_run_folder_whose_config_has_a_byte_order_mark_is_a_run_folder_everywhere(tmp_path):
    from bevclassic.dataset import Dataset
    from bevclassic.errors import DatasetError
    from bevclassic.evaluation import check_run_folder

    run = tmp_path / "run"
    run.mkdir()
    # an editor's byte-order mark: the run-folder check read config.json as plain UTF-8 and refused the folder
    # ("not a bevclassic run folder") while the config check and the dataset reader read past the mark
    (run / "config.json").write_bytes(b"\xef\xbb\xbf" + json.dumps(_run_record()).encode())
    (run / "report.md").write_text("# a run\n")
    check_run_folder(run)
    from bevclassic.evaluation import read_run_config

    assert read_run_config(run)["dataset"] == "/data/town"
    (run / "predictions.jsonl").write_text("")
    with pytest.raises(DatasetError, match="eval run folder .* its dataset is /data/town"):
        Dataset(run)


@pytest.mark.parametrize("content", [b"[1, 2]", b"{\"localizer\": 5, \"dataset\": \"d\"}", b"{\"dataset\": \"d\"}",
                                     b"{torn", b"\xff\xfe"])
def test_read_run_config_is_none_for_what_no_run_wrote(tmp_path, content):
    from bevclassic.evaluation import is_run_config, read_run_config

    (tmp_path / "config.json").write_bytes(content)
    assert read_run_config(tmp_path) is None
    assert read_run_config(tmp_path / "nowhere") is None
    assert is_run_config(_run_record()) and not is_run_config({"localizer": {}}) and not is_run_config([1])


def test_a_settings_file_error_is_an_input_error_and_a_config_error_naming_file_and_line(tmp_path):
    from bevclassic.config import load_config_json
    from bevclassic.errors import ConfigError, InputError

    bad = tmp_path / "preset.json"
    bad.write_text('{\n  "frames": 2,\n  "aligner": \n}\n')
    with pytest.raises(ConfigError) as e:
        load_config_json(bad)
    assert isinstance(e.value, InputError) and (e.value.file, e.value.line) == (str(bad), 4)
    assert str(e.value).startswith(f"{bad}:4: malformed JSON")
    # a missing file was a bare FileNotFoundError (an OSError, neither of the two)
    with pytest.raises(ConfigError, match="settings file not found") as e:
        load_config_json(tmp_path / "missing.json")
    assert isinstance(e.value, InputError)
    (tmp_path / "folder.json").mkdir()
    with pytest.raises(ConfigError, match="is a folder, not a settings file"):
        load_config_json(tmp_path / "folder.json")


# --- one search-grid check: bc.localize and the dataset reader -----------------------------------------
@pytest.mark.parametrize("kwargs,field,fragment", [
    (dict(window=(900, 2000, 1100, 2200)), "window", "is not inside the map bounds [1000.0, 2000.0, 1300.0, 2200.0]"),
    (dict(window=(1200, 2000, 1000, 2200)), "window", "needs x_max > x_min"),
    (dict(grid_cells=1000), "grid_cells", "1000 x 1000 cells cut the 300 m x 200 m window"),
    (dict(cell_m=70), "window", "edge 200 m is not a whole multiple of cell_m 70 m"),
    (dict(cell_m=0.1), "cell_m", "cells of 0.1 m are finer than the map's 0.5 m pixels"),
])
def test_localize_grid_errors_name_their_argument(tmp_path, kwargs, field, fragment):
    import bevclassic as bc
    from bevclassic.grid import GridSpecError

    ds = bc.Dataset(_hand_made(tmp_path / "d"))
    s = ds["s1"]
    # a plain ValueError before, in words of its own ("window ... is not inside", "cell_m 0.1 cuts the window")
    with pytest.raises(GridSpecError) as e:
        bc.localize(ds.load_query(s), ds.load_map(s.map), **kwargs)
    assert e.value.field == field and fragment in e.value.problem, e.value


def test_the_dataset_reader_says_the_grid_problem_of_bc_localize_with_its_file_and_key(tmp_path):
    import bevclassic as bc
    from bevclassic.errors import DatasetError
    from bevclassic.grid import GridSpecError

    root = _hand_made(tmp_path / "d")
    head = json.loads((root / "dataset.json").read_text())
    head.pop("grid_cells")
    (root / "dataset.json").write_text(json.dumps(dict(head, cell_m=0.1)))
    ds = bc.Dataset(root)
    s = ds["s1"]
    with pytest.raises(GridSpecError) as api:
        bc.localize(ds.load_query(s), ds.load_map(s.map), cell_m=0.1)
    with pytest.raises(DatasetError) as reader:
        ds.grid(s)
    assert (reader.value.file, reader.value.key) == (str(root / "dataset.json"), "cell_m")
    assert reader.value.reason == f"{api.value.problem} (maps/town.png)"


def test_grid_record_cell_edges_are_the_grids_own(tmp_path):
    import bevclassic as bc

    ds = bc.Dataset(_hand_made(tmp_path / "d"))
    assert ds.grid_record() == {"grid_cells": 10, "cell_edge_m": [20.0, 30.0]}
    assert ds.grid(ds["s1"]).cell_size == (30.0, 20.0)


# --- one atomic writer ------------------------------------------------------------------------------
class _TinyIndex:
    method = "tiny"

    def meta(self) -> dict:
        return {"method": self.method}

    def arrays(self) -> dict:
        import numpy as np

        return {"a": np.arange(6, dtype=np.float32).reshape(2, 3)}


def test_save_index_writes_through_the_one_atomic_writer(tmp_path):
    import os
    import stat

    import numpy as np

    from bevclassic.mapindex import is_index_file, save_index

    path = save_index(tmp_path / "m.npz", _TinyIndex(), "k")
    assert is_index_file(path) and np.load(path)["a"].tolist() == [[0, 1, 2], [3, 4, 5]]
    os.chmod(path, 0o600)  # a private cache: mapindex wrote 0644 over it, its own chmod beside _io's
    save_index(path, _TinyIndex(), "k2")
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600


def test_atomic_writer_keeps_the_old_file_and_no_temp_file_when_the_block_fails(tmp_path):
    from bevclassic._io import atomic_writer

    path = tmp_path / "f.bin"
    path.write_bytes(b"old")
    with pytest.raises(OSError, match=r"No space left on device \(nothing written\).*f\.bin"):
        with atomic_writer(path, hint=" (nothing written)") as f:
            f.write(b"new, half")
            raise OSError(28, "No space left on device")
    with pytest.raises(KeyboardInterrupt):
        with atomic_writer(path) as f:
            f.write(b"new, half")
            raise KeyboardInterrupt
    assert path.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]
    with atomic_writer(path, sync=False) as f:
        f.write(b"new")
    assert path.read_bytes() == b"new" and sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]


# --- one process pool, one IoU kernel ----------------------------------------------------------------
def _die_on_two(x):  # runs in a pool worker: the process dies as the OOM killer would end it
    import os

    if x == 2:
        os._exit(9)
    return x


def _square_late_first(item):
    """Item 0 finishes only once the parent has a result in hand (the marker it writes then), whatever the
    machine's load: a sleep of 0.3 s, then a marker written by item 1 itself, were not always enough on two
    busy cores (the parent could still receive item 0 first)."""
    import time

    x, marker = item
    if x == 0 and marker:
        t0 = time.monotonic()
        while not Path(marker).exists() and time.monotonic() - t0 < 60:
            time.sleep(0.01)
    return x * x


def test_the_benchmarks_pool_is_the_librarys_and_a_dead_worker_is_its_error(monkeypatch, tmp_path):
    from bevclassic.errors import WorkerDiedError
    from bevclassic.evaluation import pool_map

    C = load_eval("_common")
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "eval"))  # the workers import it
    assert list(C.pool_map(_square_late_first, [(x, "") for x in range(5)], 2)) == [0, 1, 4, 9, 16]
    # as they finish: item 0 is held until the parent has received another item's result
    marker = tmp_path / "received"
    got = []
    for value in pool_map(_square_late_first, [(x, str(marker)) for x in range(5)], 2, ordered=False):
        got.append(value)
        marker.write_text("one result in")
    assert sorted(got) == [0, 1, 4, 9, 16] and got[0] != 0
    # the benchmarks' own pool raised a RuntimeError of its own words, the library WorkerDiedError
    with pytest.raises(WorkerDiedError, match="a benchmark worker process died"):
        list(C.pool_map(_die_on_two, range(4), 2))


def test_eval_iou_counts_are_the_metrics_ones():
    import numpy as np

    from bevclassic.metrics import iou, iou_counts

    rng = np.random.default_rng(3)
    a, b, region = (rng.random((3, 40, 40)) < 0.4 for _ in range(3))
    both, union = iou_counts(a, b, region)
    assert (both, union) == (int((a & b & region).sum()), int(((a | b) & region).sum()))
    assert load_eval("_common").iou_counts(a, b, region) == (both, union) and iou(a, b, region) == both / union


# --- a camera record is checked once ---------------------------------------------------------------------
@pytest.mark.parametrize("change,key,fragment", [
    (dict(K=[["1266", 0, 816], [0, 1266, 491], [0, 0, 1]]), "sensors.cameras[0].K", "matrix of numbers"),
    (dict(image=""), "sensors.cameras[0].image", "must be a path string"),
    (dict(T_ego_cam=None), "sensors.cameras[0].T_ego_cam", "matrix of numbers"),
])
def test_the_camera_rig_checks_a_camera_record_as_the_dataset_reader_does(tmp_path, change, key, fragment):
    import numpy as np

    from bevclassic.camera.rig import cameras_from_sensors
    from bevclassic.dataset import Sample
    from bevclassic.errors import DatasetError

    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    cam = dict({"name": "front", "image": "front.png", "K": [[1266, 0, 816], [0, 1266, 491], [0, 0, 1]],
                "T_ego_cam": T.tolist()}, **change)
    where = dict(file=tmp_path / "samples.jsonl", line=3)
    with pytest.raises(DatasetError) as reader:
        Sample.from_dict({"id": "a", "map": "m.png", "sensors": {"cameras": [cam]}}, **where)
    # the rig had a second list of required keys and let numeric strings and an empty image through
    with pytest.raises(DatasetError) as rig:
        cameras_from_sensors({"cameras": [cam]}, tmp_path, file_for_errors=where["file"], line=3, load_images=False)
    assert str(rig.value) == str(reader.value) and rig.value.key == key and fragment in rig.value.reason


# --- modules of one idea: the import paths users have keep working -------------------------------------
def test_the_predictions_format_has_its_module_and_keeps_its_old_import_path():
    import bevclassic.dataset as D
    import bevclassic.predictions as P
    from bevclassic import _io

    for name in P.__all__:
        assert getattr(D, name) is getattr(P, name), name
    assert D.read_jsonl is _io.read_jsonl and set(P.__all__) <= set(D.__all__)


def test_the_dataset_package_keeps_every_name_of_the_old_module():
    import bevclassic.dataset as D

    # what README, the CLI, eval scripts and plugins import from bevclassic.dataset (cli/index imports _bounds, _num)
    for name in [*D.__all__, "_bounds", "_num", "load_json", "WRITE_LOCK", "MAX_LINE_BYTES", "PARTIAL_SAMPLES",
                 "inner_file_name", "check_camera_records", "unread_classes_problem"]:
        assert hasattr(D, name), name
    assert {D.Sample.__module__, D.Dataset.__module__, D.validate_dataset.__module__, D.DatasetWriter.__module__} == {
        "bevclassic.dataset.model", "bevclassic.dataset.reader", "bevclassic.dataset.validate",
        "bevclassic.dataset.writer"}


def test_the_p2m_fitting_scripts_call_the_public_fitting_code_of_the_integrity_package():
    import re

    import numpy as np

    from bevclassic import integrity

    eval_dir = Path(__file__).resolve().parents[1] / "eval"
    for name in ("fit_p2m.py", "fit_p2m_area.py"):
        private = re.findall(r"integrity\._\w+", (eval_dir / name).read_text())
        assert not private, (name, private)  # fit_p2m called integrity._isotonic
    fit = load_eval("fit_p2m")
    rng = np.random.default_rng(0)
    p = rng.random(60)
    y = (rng.random(60) < p).astype(float)
    got = fit.cross_fitted_isotonic(p, y)
    assert got.shape == (60,) and np.all((0 < got) & (got < 1))
    x, v = integrity.isotonic_fit(p, y)
    assert np.all(np.diff(v) >= 0) and integrity.model.isotonic_fit is integrity.isotonic_fit
    assert {integrity.evidence.__module__, integrity.P2MModel.__module__, integrity.load_model.__module__} == {
        "bevclassic.integrity.features", "bevclassic.integrity.model", "bevclassic.integrity.tables"}


def test_the_pyramid_indexes_have_their_module_and_keep_their_old_import_path():
    from bevclassic.retrieval import pyramid, pyramid_index

    for name in ("PyramidIndex", "PyramidMapIndex", "LocalCanvas"):
        assert getattr(pyramid, name) is getattr(pyramid_index, name) and getattr(pyramid, name).__module__ == \
            "bevclassic.retrieval.pyramid_index"
    assert pyramid.PyramidRetriever.map_index_class is pyramid_index.PyramidMapIndex


# --- one "finite number" check -------------------------------------------------------------------------
def test_one_finite_number_check_answers_alike_for_the_dataset_the_predictions_and_the_grid():
    import math

    import numpy as np

    from bevclassic.dataset import Sample
    from bevclassic.errors import DatasetError, InputError
    from bevclassic.grid import GridSpecError, grid_spec
    from bevclassic.predictions import Prediction

    good = [2, 0.5, np.int64(3), np.float32(0.25)]
    bad = [True, "0.5", math.nan, math.inf, None, [1]]
    for v in good:
        # numpy's numbers: the grid took them, the dataset reader and the predictions refused np.int64 / float32
        assert Sample.from_dict({"id": "a", "map": "m.png", "query": "q.png", "query_resolution_m": v}
                                ).query_resolution_m == float(v)
        assert Prediction.from_dict({"id": "a", "score": v, "time_s": v, "p_2m": v / 4}).score == float(v)
        assert grid_spec(cell_m=v) == (None, float(v))
    for v in bad:
        with pytest.raises(DatasetError, match="key 'query_resolution_m': must be a finite number"):
            Sample.from_dict({"id": "a", "map": "m.png", "query": "q.png", "query_resolution_m": v}, line=2)
        with pytest.raises(InputError, match="key 'score': must be a finite number"):
            Prediction.from_dict({"id": "a", "score": v})
        if v is not None:  # no cell_m: a square grid
            with pytest.raises(GridSpecError, match="cell_m: must be a positive number of metres"):
                grid_spec(cell_m=v)


def test_is_finite_number():
    import numpy as np

    from bevclassic._checks import finite_number, is_finite_number

    assert [is_finite_number(v) for v in (0, -1.5, np.uint8(7), 10 ** 400, True, np.nan, "1", b"1")] == [
        True, True, True, False, False, False, False, False]
    assert not is_finite_number(0, positive=True) and is_finite_number(1e-300, positive=True)
    with pytest.raises(ValueError, match="x.json:3, key 'k': must be positive, got -2"):
        finite_number(-2, positive=True, key="k", file="x.json", line=3)
