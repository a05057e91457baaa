"""Session 19's tidy-up (eval/results/tidy19_notes.md): defects earlier sessions noticed and left, each
test asserting what a user now sees."""
from __future__ import annotations

import json

import numpy as np
import pytest

from test_dataset import _hand_made


# --- grid_cells / cell_m: one validator, each caller naming the value its own way ------------------
@pytest.mark.parametrize("given, field, problem", [
    ({"grid_cells": 0}, "grid_cells", "must be a positive integer"),
    ({"grid_cells": 2.5}, "grid_cells", "must be a positive integer"),
    ({"grid_cells": True}, "grid_cells", "must be a positive integer"),
    ({"grid_cells": "10"}, "grid_cells", "must be a positive integer"),
    ({"cell_m": -5}, "cell_m", "must be a positive number of metres, got -5"),
    ({"cell_m": "50"}, "cell_m", "must be a positive number of metres, got '50'"),
    ({"cell_m": True}, "cell_m", "must be a positive number of metres, got True"),
    ({"grid_cells": 10, "cell_m": 50}, "cell_m", "give grid_cells or cell_m, not both"),
])
def test_one_grid_check_for_the_reader_the_writer_and_localize(tmp_path, given, field, problem):
    """The reader said "must be positive, got -5" (cell_m) where the writer said "cell_m must be a positive
    number of metres", bc.localize "grid_cells: cells must be a positive integer or (rows, cols)" where the
    writer said "grid_cells must be a positive integer": four checks, four wordings."""
    import bevclassic as bc
    from bevclassic.dataset import Dataset, DatasetWriter
    from bevclassic.errors import DatasetError

    root = tmp_path / "d"
    _hand_made(root)
    head = json.loads((root / "dataset.json").read_text())
    head.pop("grid_cells")
    (root / "dataset.json").write_text(json.dumps(head | given))
    with pytest.raises(DatasetError) as read:
        Dataset(root)
    assert read.value.file == str(root / "dataset.json") and read.value.key == field
    with pytest.raises(ValueError) as wrote:
        DatasetWriter(tmp_path / "w", **given)
    assert not (tmp_path / "w").exists()
    q = np.zeros((6, 200, 200), np.float32)
    q[0, 90:110] = 1
    m = np.zeros((6, 400, 400), np.float32)
    m[0, 150:250] = 1
    with pytest.raises(ValueError) as called:
        bc.localize(q, m, resolution=0.5, bounds=(0, 0, 200, 200), **given)
    # the same problem, each naming the value as its user wrote it: dataset.json's key, the argument
    assert problem in read.value.reason
    assert str(wrote.value) == f"{field}: {read.value.reason}"
    # bc.localize also takes a (rows, cols) grid (the format's grid_cells is one number), and says so
    assert str(called.value) == str(wrote.value).replace("integer,", "integer or (rows, cols),")


def test_a_whole_float_grid_is_a_grid_everywhere():
    """JSON's 10.0 was read as 10 by the dataset reader and writer, refused by bc.localize and SearchGrid."""
    import bevclassic as bc
    from bevclassic.grid import SearchGrid

    assert SearchGrid((0, 0, 100, 100), 10.0).cells == 10
    assert SearchGrid((0, 0, 100, 100), (np.float64(2.0), 4)).cells == (2, 4)
    q = np.zeros((6, 200, 200), np.float32)
    q[0, 90:110] = 1
    m = np.zeros((6, 400, 400), np.float32)
    m[0, 150:250] = 1
    r = bc.localize(q, m, resolution=0.5, bounds=(0, 0, 200, 200), grid_cells=4.0)
    assert r.retrieval.cell_scores.shape == (4, 4)
    with pytest.raises(ValueError, match=r"^cells: must be a positive integer or \(rows, cols\), got 0$"):
        SearchGrid((0, 0, 100, 100), 0)


# --- report.md and eval-compare say which cells top-1x1 is measured on ------------------------------
def _one_window_each(root, window):
    """_hand_made's two samples, both searched in ``window`` (None: the whole 300 m x 200 m map)."""
    lines = [json.loads(t) for t in (root / "samples.jsonl").read_text().splitlines()]
    for ln in lines:
        ln.pop("window", None)
        if window is not None:
            ln["window"] = window
    (root / "samples.jsonl").write_text("".join(json.dumps(ln) + "\n" for ln in lines))


def test_the_report_gives_the_size_of_grid_cells_cells(tmp_path):
    import bevclassic as bc

    root = tmp_path / "d"
    _hand_made(root)
    _one_window_each(root, [1000, 2000, 1200, 2200])
    bc.evaluate(root, tmp_path / "r", plots=False)
    # "Each window cut into 10 x 10 cells (dataset.json grid_cells)": the paper's 50 m cells beside cells
    # of a size the report did not give
    text = (tmp_path / "r" / "report.md").read_text()
    assert "Each window cut into 10 x 10 cells of 20 m (dataset.json grid_cells)" in text
    _one_window_each(root, None)  # 30 m x 20 m cells of the whole map
    bc.evaluate(root, tmp_path / "r2", plots=False)
    assert "10 x 10 cells of 20-30 m (dataset.json grid_cells)" in (tmp_path / "r2" / "report.md").read_text()


def test_eval_compare_says_the_runs_grids_differ(tmp_path, capsys):
    import bevclassic as bc
    from bevclassic.cli import main

    for name, window in (("d20", [1000, 2000, 1200, 2200]), ("d10", [1000, 2000, 1100, 2100])):
        _hand_made(tmp_path / name)
        _one_window_each(tmp_path / name, window)
        bc.evaluate(tmp_path / name, tmp_path / f"r{name}", plots=False)
    head = json.loads((tmp_path / "d10" / "dataset.json").read_text())
    del head["grid_cells"]
    (tmp_path / "dm").mkdir()
    _hand_made(tmp_path / "dm" / "d")
    (tmp_path / "dm" / "d" / "dataset.json").write_text(json.dumps(head | {"cell_m": 50}))
    _one_window_each(tmp_path / "dm" / "d", [1000, 2000, 1200, 2200])
    bc.evaluate(tmp_path / "dm" / "d", tmp_path / "rm", plots=False)
    # the same grid_cells on windows of 200 m and 100 m: cells of 20 m and 10 m side by side, no word
    assert main(["eval-compare", str(tmp_path / "rd20"), str(tmp_path / "rd10")]) == 0
    err = capsys.readouterr().err
    assert ("note: the runs' top-1x1 / top-3x3 are measured on different grids (rd20: 10 x 10 cells of 20 m "
            "(grid_cells); rd10: 10 x 10 cells of 10 m (grid_cells)): those columns are not comparable") in err
    # grid_cells beside cell_m
    assert main(["eval-compare", str(tmp_path / "rd20"), str(tmp_path / "rm"), "--out", str(tmp_path / "t.md")]) == 0
    assert "(rd20: 10 x 10 cells of 20 m (grid_cells); rm: cells of 50 m (cell_m))" in capsys.readouterr().err
    assert "rm: cells of 50 m (cell_m)" in (tmp_path / "t.md").read_text()
    # one grid twice: no grid note
    import shutil

    shutil.copytree(tmp_path / "rd20", tmp_path / "again")
    assert main(["eval-compare", str(tmp_path / "rd20"), str(tmp_path / "again")]) == 0
    assert "different grids" not in capsys.readouterr().err


# --- --json: every exit prints one JSON object on stdout -------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["eval", "D", "--out", "R", "--json", "--workers", "two"], "argument --workers: invalid int value: 'two'"),
    (["validate", "D", "--json", "--nope"], "unrecognized arguments: --nope"),
    (["eval", "D", "--js", "--limit"], "argument --limit: expected one argument"),  # argparse's --json prefix
    (["eval", "--json"], "the following arguments are required: dataset, --out"),
])
def test_json_usage_errors_print_one_object(tmp_path, capsys, argv, message):
    """argparse's usage errors printed the usage and message on stderr and nothing on stdout: a script
    reading eval --json's stdout got an empty string to parse."""
    from bevclassic.cli import main

    argv = [str(tmp_path / a) if a in ("D", "R") else a for a in argv]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    out, err = capsys.readouterr()
    assert json.loads(out) == {"error": message, "exit_code": 2}
    assert f": error: {message}" in err and err.startswith("usage: bevclassic ")  # argparse's own lines kept
    with pytest.raises(SystemExit):
        main([a for a in argv if a not in ("--json", "--js")])
    assert capsys.readouterr().out == ""  # without --json, stdout stays empty


@pytest.mark.parametrize("stop, code, message", [
    ("ctrl-c", 130, "interrupted"),
    ("sigterm", 143, "terminated (SIGTERM); finished work is kept"),
])
def test_json_interrupted_eval_prints_one_object_and_keeps_its_lines(tmp_path, capsys, monkeypatch, stop,
                                                                      code, message):
    import os
    import signal

    from bevclassic.cli import main
    from bevclassic.localizer import Localizer

    _hand_made(tmp_path / "d")
    real, calls = Localizer.localize, []

    def second_call_stops(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            if stop == "ctrl-c":
                raise KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGTERM)  # the command's handler raises where Python runs next
        return real(self, *a, **k)

    monkeypatch.setattr(Localizer, "localize", second_call_stops)
    assert main(["eval", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--json", "--quiet"]) == code
    out, err = capsys.readouterr()
    assert json.loads(out) == {"error": message, "exit_code": code}  # one object, nothing else on stdout
    assert f"bevclassic eval: {message}" in err
    lines = (tmp_path / "r" / "predictions.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["ok"]  # the sample finished before the stop is kept


def test_json_on_a_defect_prints_an_object_beside_the_traceback(tmp_path, capsys, monkeypatch):
    """A defect's traceback stays on stderr (exit 1), and a script reading --json's stdout gets an object."""
    import bevclassic.evaluation
    from bevclassic.cli import main

    _hand_made(tmp_path / "d")

    def broken(*a, **k):
        raise ZeroDivisionError("a defect")

    monkeypatch.setattr(bevclassic.evaluation, "evaluate", broken)
    with pytest.raises(ZeroDivisionError):
        main(["eval", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--json", "--quiet"])
    assert json.loads(capsys.readouterr().out) == {"error": "internal error: ZeroDivisionError: a defect",
                                                   "exit_code": 1}


# --- demo builds its localizer once --------------------------------------------------------------
def test_demo_builds_its_localizer_once(tmp_path, monkeypatch):
    """The demo built one Localizer to check the preset and another for the bundle, and evaluate two
    more of the one it was given (each building every stage); now the checked one is passed through:
    to evaluate, whose in-process run localizes with it, and to the bundle."""
    import inspect

    from bevclassic.cli import main
    from bevclassic.localizer import Localizer

    real, built_by_demo = Localizer.__init__, []

    def counting(self, *a, **k):
        built_by_demo.append(inspect.stack(context=0)[1].filename)
        real(self, *a, **k)

    monkeypatch.setattr(Localizer, "__init__", counting)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--samples", "2", "--workers", "1", "-q"]) == 0
    assert len(built_by_demo) == 1, built_by_demo
    bundle = json.loads((out / "localize" / "bundle.json").read_text())
    run = json.loads((out / "eval" / "config.json").read_text())
    assert bundle["config"]["localizer"] == run["localizer"]  # the one config, in both


# --- save_model: a temp name of its own -----------------------------------------------------------
def test_save_model_writes_through_a_temp_name_of_its_own(tmp_path, monkeypatch):
    """save_model wrote MODEL.tmp and moved it into place: a file of that name (another training's temp
    file into the same --out, or the user's) was overwritten and moved, and a failed write left it."""
    torch = pytest.importorskip("torch")
    from pathlib import Path

    from bevclassic.learned.nets import CrossAttentionRetriever, ModelConfig, load_model, save_model
    from bevclassic.raster import CLASSES

    small = ModelConfig(backbone="tiny", resolution=4.0, query_size_m=40.0, dim=32, heads=8, cells=4,
                        tiny_channels=16)
    path = tmp_path / "m.pt"
    (tmp_path / "m.pt.tmp").write_bytes(b"not ours")
    save_model(path, CrossAttentionRetriever(small, CLASSES), meta={"n": 1})
    assert load_model(path).meta == {"n": 1}
    assert (tmp_path / "m.pt.tmp").read_bytes() == b"not ours"
    before = path.read_bytes()

    def half_then_full_disk(obj, f, *a, **k):  # part of the file, then the disk is full
        (open(f, "wb") if isinstance(f, (str, Path)) else f).write(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", half_then_full_disk)
    with pytest.raises(OSError, match="No space left"):
        save_model(path, CrossAttentionRetriever(small, CLASSES), meta={"n": 2})
    assert path.read_bytes() == before  # the earlier model stays whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt", "m.pt.tmp"]  # no half-written temp left


def test_localization_result_repr_is_short_and_says_the_answer(tmp_path):
    """A notebook printing a result got every field (the retrieval's cell scores and debug arrays, the
    query raster: ~17 KB); the repr gives the answer and the big fields' sizes."""
    import bevclassic as bc
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=3, samples=1, level="clean")
    ds = Dataset(tmp_path / "d")
    sample = next(iter(ds))
    res = Localizer(resolve("fast")[1]).localize_sample(ds, sample)
    text = repr(res)
    assert len(text) < 400, text
    assert text.startswith(f"LocalizationResult(ok={res.ok}, pose=({res.pose.x:.2f}, {res.pose.y:.2f}, ")
    assert f"p_2m={res.p_2m:.3f}" in text and f"cell={res.cell}" in text
    rows, cols = res.retrieval.cell_scores.shape
    assert f"on {rows}x{cols} cells" in text and f"{len(res.aligned)} aligned" in text
    assert "x".join(map(str, res.query.layers.shape)) in text


def test_one_predicate_says_whether_a_configuration_estimates_p_2m():
    """'calibration none' was tested as a string in five places (the bundle, eval's lines and its
    scoring, localize's UNRATED, the table paths); one predicate takes a config or its mapping."""
    from bevclassic import integrity
    from bevclassic.localizer import LocalizerConfig

    assert integrity.estimates_p_2m(LocalizerConfig()) and integrity.estimates_p_2m({})
    assert integrity.estimates_p_2m({"calibration": "/some/table.json"})
    assert not integrity.estimates_p_2m(LocalizerConfig.from_mapping({"calibration": "none"}))
    assert not integrity.estimates_p_2m({"calibration": "none"})
    assert integrity.table_paths(LocalizerConfig.from_mapping({"calibration": "none"})) == (None, None, None)


def test_metrics_json_records_the_cells_size_of_the_scored_samples(tmp_path):
    """metrics.json's grid gives the cells' edge over the run's samples, so report.md and eval-compare
    need not read the dataset again (which took all samples, not a --limit run's)."""
    import bevclassic as bc
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=3, samples=2, level="clean")
    run = bc.evaluate(tmp_path / "d", tmp_path / "r", plots=False)
    assert run.metrics["grid"] == {"grid_cells": 10, "cell_edge_m": [50.0, 50.0]}
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["grid"]["cell_edge_m"] == [50.0, 50.0]


def test_localization_result_repr_of_a_declined_result(tmp_path):
    """The repr of a result without a pose (declined below min_confidence) says so and why."""
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "d", seed=3, samples=1, level="clean")
    ds = Dataset(tmp_path / "d")
    res = Localizer({**resolve("fast")[1], "min_confidence": 1.0}).localize_sample(ds, next(iter(ds)))
    assert not res.ok and res.pose is None
    text = repr(res)
    assert len(text) < 400 and "pose=None" in text and "reason='declined: confidence" in text, text


def test_bev_builds_the_camera_segmenter_once_and_hands_it_to_the_hook(tmp_path, monkeypatch):
    """--camera-set was parsed into a fusion segmenter twice (checked in bev before any work, then built
    again inside the camera hook): the one built in bev, with the options given, is the hook's."""
    import bevclassic.cli.bev as bev
    from bevclassic.cli import main

    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (500, 4)).astype(np.float32)
    pts[:, 2], pts[:, 3] = 0.0, 0.5
    pts.tofile(tmp_path / "a.bin")
    real_load, got = bev._load_input, []

    def load(args):  # a sample with cameras (the hook below stands for bevclassic.camera's)
        inputs, name = real_load(args)
        inputs.sensors["cameras"] = [{"image": "front.jpg"}]
        return inputs, name

    def panels(inputs, out, *, lidar=None, args=None, segmenter=None):
        got.append(segmenter)
        return []

    monkeypatch.setattr(bev, "_load_input", load)
    arguments, _ = bev._camera_hooks()  # the camera package's --camera-set
    monkeypatch.setattr(bev, "_camera_hooks", lambda: (arguments, panels))
    assert main(["bev", str(tmp_path / "a.bin"), "--format", "kitti_bin", "-q", "--out", str(tmp_path / "o"),
                 "--camera-set", "camera.ipm.max_range_m=30"]) == 0
    (seg,) = got
    assert seg is not None and seg.config.camera.ipm.max_range_m == 30.0
