"""Session 18's probe (eval/results/probe18_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the key, or the right result)."""
from __future__ import annotations

import json

import pytest

from test_dataset import _hand_made


# --- validate --set checks the whole config, as eval does ------------------------------------------
@pytest.mark.parametrize("override, named", [
    ("aligner.options.corridor_reach_m=500", "corridor_reach_m: 500.0 is out of range"),
    ("aligner.name=nope", "unknown aligner 'nope'"),
    ("aligner.options.nope=1", "unknown key 'nope'"),
])
def test_validate_refuses_the_stage_options_eval_refuses(tmp_path, capsys, override, named):
    from bevclassic.cli import main

    root = tmp_path / "d"
    _hand_made(root)
    # validate said "format v1, valid" (exit 0) with the option eval then refused (exit 2)
    assert main(["eval", str(root), "--out", str(tmp_path / "r"), "--set", override]) == 2
    assert named in capsys.readouterr().err
    assert main(["validate", str(root), "--set", override]) == 2
    out, err = capsys.readouterr()
    assert named in err and "valid" not in out
    assert main(["validate", str(root)]) == 0  # the dataset itself is valid


# --- DatasetWriter: the header it writes is one its reader takes -----------------------------------
def test_dataset_writer_refuses_a_grid_its_reader_refuses_and_writes_cell_m(tmp_path):
    from bevclassic.dataset import Dataset, DatasetWriter

    for i, bad in enumerate([0, 2.7, True, "10"]):
        # 0 wrote "grid_cells": 0 (Dataset then refused it), 2.7 wrote 2, True wrote 1
        with pytest.raises(ValueError, match="grid_cells: must be a positive integer"):
            DatasetWriter(tmp_path / f"g{i}", grid_cells=bad)
        assert not (tmp_path / f"g{i}").exists()
    for i, bad in enumerate([0, -50, float("nan"), "50"]):
        with pytest.raises(ValueError, match="cell_m: must be a positive number"):
            DatasetWriter(tmp_path / f"c{i}", cell_m=bad)
    # the pair the reader refuses (grid_cells was dropped without a word), and a whole float as the reader reads it
    with pytest.raises(ValueError, match="not both"):
        DatasetWriter(tmp_path / "both", grid_cells=20, cell_m=50)
    assert not (tmp_path / "both").exists()
    with DatasetWriter(tmp_path / "f10", grid_cells=10.0):
        pass
    assert json.loads((tmp_path / "f10" / "dataset.json").read_text())["grid_cells"] == 10
    # the format's cells of a fixed edge: the tests wrote dataset.json by hand to get them
    _hand_made(tmp_path / "src")
    src = Dataset(tmp_path / "src")
    with DatasetWriter(tmp_path / "city", cell_m=50) as w:
        rel = w.add_map("town", src.load_map("maps/town.png"))
        q, valid = w.write_query("s1", src.load_query(src["s1"]))
        w.add_sample({"id": "s1", "map": rel, "pose": src["s1"].pose.to_dict(), "query": q})
    head = json.loads((tmp_path / "city" / "dataset.json").read_text())
    assert head["cell_m"] == 50.0 and "grid_cells" not in head
    ds = Dataset(tmp_path / "city")
    assert ds.grid(ds["s1"]).shape == (4, 6)  # the 300 m x 200 m map in 50 m cells
    # a window (or, without one, the whole map) that cells of that edge do not tile was written, and the
    # reader then refused the dataset (review18b): now refused where it is added, naming the sample
    with DatasetWriter(tmp_path / "c70", cell_m=70) as w:
        rel = w.add_map("town", src.load_map("maps/town.png"))
        q, valid = w.write_query("s1", src.load_query(src["s1"]))
        base = {"map": rel, "pose": src["s1"].pose.to_dict(), "query": q}
        with pytest.raises(ValueError, match="sample 'whole': .* is not a whole multiple of cell_m 70"):
            w.add_sample({"id": "whole", **base})
        w.add_sample({"id": "tiled", **base, "window": [1000.0, 2000.0, 1140.0, 2140.0]})
    ds = Dataset(tmp_path / "c70")
    assert [s.id for s in ds.samples] == ["tiled"] and ds.grid(ds["tiled"]).shape == (2, 2)


# --- overrides from Python: the dotted keys of --set, as the refusal of a list says ----------------
def test_overrides_take_dotted_keys_as_set_does(tmp_path):
    from bevclassic.errors import ConfigError
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    # "unknown key 'aligner.name'; did you mean 'aligner'?", though the message for a list of "k=v"
    # strings asks for "a mapping of dotted keys to values"
    _, cfg = resolve("fast", {"aligner.name": "orb"})
    assert cfg["aligner"]["name"] == "orb" and "corridor_reach_m" not in cfg["aligner"]["options"]
    _, cfg = resolve("fast", {"aligner.options.corridor_reach_m": 60, "frames": 2})
    assert cfg["aligner"]["name"] == "correlation" and cfg["aligner"]["options"]["corridor_reach_m"] == 60
    assert cfg["frames"] == 2
    with pytest.raises(ConfigError, match="corridor_reach_m: 500.0 is out of range"):
        Localizer(resolve("fast", {"aligner.options.corridor_reach_m": 500})[1])
    # nested and dotted keys together merge, and the caller's own dict is left as it was
    mine = {"aligner": {"options": {"corridor_below": 0.5}}, "aligner.options.corridor_margin": 0.01}
    _, cfg = resolve("fast", mine)
    assert cfg["aligner"]["options"]["corridor_below"] == 0.5
    assert cfg["aligner"]["options"]["corridor_margin"] == 0.01
    assert mine == {"aligner": {"options": {"corridor_below": 0.5}}, "aligner.options.corridor_margin": 0.01}
    with pytest.raises(ConfigError, match="empty key part"):
        resolve("fast", {"aligner..name": "orb"})
    with pytest.raises(ConfigError, match="conflicts with an earlier one"):
        resolve("fast", {"frames": 2, "frames.x": 1})


# --- bc.localize: the format's cell_m (cells of a fixed edge) ---------------------------------------
def test_localize_cuts_the_window_into_cells_of_cell_m(tmp_path):
    import bevclassic as bc

    _hand_made(tmp_path / "d")
    ds = bc.Dataset(tmp_path / "d")
    s, m = ds["s1"], ds.load_map("maps/town.png")  # 300 m x 200 m map
    # a dataset.json with cell_m had no counterpart here: localize() got an unexpected keyword 'cell_m'
    r = bc.localize(ds.load_query(s), m, cell_m=50)
    assert r.retrieval.cell_scores.shape == (4, 6)
    r = bc.localize(ds.load_query(s), m, window=(1000, 2000, 1300, 2100), cell_m=25)
    assert r.retrieval.cell_scores.shape == (4, 12)
    assert bc.localize(ds.load_query(s), m, grid_cells=(4, 6)).retrieval.cell_scores.shape == (4, 6)
    with pytest.raises(ValueError, match="give grid_cells or cell_m, not both"):
        bc.localize(ds.load_query(s), m, grid_cells=10, cell_m=50)
    with pytest.raises(ValueError, match="edge 200 m is not a whole multiple of cell_m 70 m"):
        bc.localize(ds.load_query(s), m, cell_m=70)
    with pytest.raises(ValueError, match="cell_m: cells of 0.1 m are finer than the map's 0.5 m pixels"):
        bc.localize(ds.load_query(s), m, cell_m=0.1)
    with pytest.raises(ValueError, match="cell_m: must be a positive number"):
        bc.localize(ds.load_query(s), m, cell_m="50")


# --- eval-compare on a run stopped before scoring -------------------------------------------------
def test_eval_compare_says_a_stopped_run_is_not_scored_yet(tmp_path, capsys):
    from bevclassic.cli import main
    import bevclassic as bc

    root = tmp_path / "d"
    _hand_made(root)
    n = [0]

    def stop(pred):  # Ctrl-C after the first sample's line
        n[0] += 1
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        bc.evaluate(root, tmp_path / "r", plots=False, on_result=stop)
    assert (tmp_path / "r" / "predictions.jsonl").read_text().count("\n") == 1
    # it said "not an eval run folder: metrics.json not found" of the folder eval had just written
    assert main(["eval-compare", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert "not scored yet" in err and "run the same eval command again" in err and "not an eval run" not in err
    bc.evaluate(root, tmp_path / "r", plots=False)
    assert main(["eval-compare", str(tmp_path / "r")]) == 0
    assert "| r | fast |" in capsys.readouterr().out
    # a folder that is no run folder is still said to be one
    (tmp_path / "x").mkdir()
    assert main(["eval-compare", str(tmp_path / "x")]) == 1
    assert "not an eval run folder" in capsys.readouterr().err
    # one that does not exist (a typo) was "missing/metrics.json: not an eval run folder: metrics.json not found"
    assert main(["eval-compare", str(tmp_path / "r"), str(tmp_path / "missing")]) == 1
    assert f"{tmp_path / 'missing'}: no such run folder" in capsys.readouterr().err
    assert main(["eval-compare", str(tmp_path / "r" / "report.md")]) == 1
    assert "report.md: is a file, not an eval run folder" in capsys.readouterr().err


# --- report.md says which cells top-1x1 is measured on --------------------------------------------
def test_the_report_names_the_grid_its_top1_is_measured_on(tmp_path):
    import bevclassic as bc

    root = tmp_path / "d"
    _hand_made(root)
    run = bc.evaluate(root, tmp_path / "r", plots=False)
    # the cells' size, from the run's samples
    assert run.metrics["grid"] == {"grid_cells": 10, "cell_edge_m": [20.0, 30.0]}
    text = (tmp_path / "r" / "report.md").read_text()
    assert "Each window cut into 10 x 10 cells of 20-30 m (dataset.json grid_cells)" in text  # 200 m and 300 m x 200 m
    head = json.loads((root / "dataset.json").read_text())
    del head["grid_cells"]
    head["cell_m"] = 100  # the 300 m x 200 m map: 2 x 3 cells, set beside the paper's 50 m ones without a word
    (root / "dataset.json").write_text(json.dumps(head))
    run = bc.evaluate(root, tmp_path / "r100", plots=False)
    assert json.loads((tmp_path / "r100" / "metrics.json").read_text())["grid"] == {"cell_m": 100.0, "cell_edge_m": [100.0, 100.0]}
    assert "Cells of 100 m (dataset.json cell_m)" in (tmp_path / "r100" / "report.md").read_text()


# --- help texts say what the options take ---------------------------------------------------------
def test_help_texts_name_what_the_options_take(capsys):
    from bevclassic.cli import build_parser

    def help_of(*cmd):
        with pytest.raises(SystemExit):
            build_parser().parse_args([*cmd, "--help"])
        return " ".join(capsys.readouterr().out.split())

    # --preset RUN_FOLDER works for all three (presets.resolve); only eval's help said so
    for cmd in ("localize", "index"):
        assert "an eval run folder (its config.json)" in help_of(cmd)
    assert "its stages' options, the query sizes its retriever needs, the sensors its segmenter needs" in \
        help_of("validate")
    demo = help_of("demo")  # --level, --seed and --workers had no help at all
    assert "(default noisy)" in demo and "seed (default 7)" in demo and "eval processes" in demo
    assert "the split whose numbers the table shows" in help_of("eval-compare")


# --- demo: the preset checked before the town is built (or --fresh deletes the last one) -----------
def test_demo_checks_its_preset_before_any_work(tmp_path, capsys):
    from bevclassic.cli import main

    out = tmp_path / "demo"
    # it built the synthetic town, then said "unknown preset 'nope'" (exit 1)
    assert main(["demo", "--out", str(out), "--samples", "2", "--preset", "nope", "-q"]) == 2
    assert "unknown preset 'nope'" in capsys.readouterr().err and not out.exists()
    (out / "data").mkdir(parents=True)
    (out / "data" / "synth.json").write_text("{}")  # the demo's own cache, from an earlier run
    (out / "data" / "kept").write_text("x")
    for bad in (["--preset", "nope"], ["--preset", str(tmp_path / "missing.json")]):
        assert main(["demo", "--out", str(out), "--samples", "2", "--fresh", *bad, "-q"]) == 2
        capsys.readouterr()
        assert (out / "data" / "kept").read_text() == "x"  # --fresh deleted data/ before the preset failed


# --- bev --camera-set without cameras: refused, not ignored -----------------------------------------
def test_bev_camera_set_on_a_sweep_without_cameras_is_refused(tmp_path, capsys):
    import numpy as np

    from bevclassic.cli import main

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-20, 20, (4000, 2)), rng.uniform(-1.8, -1.6, 4000)].astype(np.float32)
    np.save(tmp_path / "sweep.npy", pts)
    out = tmp_path / "o"
    # the option (here a typo) was dropped without a word and the lidar BEV written, exit 0
    assert main(["bev", str(tmp_path / "sweep.npy"), "--out", str(out), "--camera-set", "camera.ipm.max_rnge_m=30",
                 "-q"]) == 2  # a usage error, as a bad --camera-set key is (review18b: it was exit 1)
    err = capsys.readouterr().err
    assert "--camera-set camera.ipm.max_rnge_m=30 applies to a sample with sensors.cameras" in err
    assert not out.exists()
    assert main(["bev", str(tmp_path / "sweep.npy"), "--out", str(out), "-q"]) == 0
    assert (out / "bev.png").is_file()


# --- bev: a bad --set / --camera-set is a usage error said before any work -------------------------
def test_bev_option_errors_are_usage_errors_before_any_picture(tmp_path, capsys):
    from bevclassic.cli import main
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=41, samples=1, town_size_m=600.0, query_m=60.0, sensors=("lidar", "camera"))
    sid = "synth41_00000"
    out = tmp_path / "o"
    # --camera-set nope=1 failed in the camera section after the lidar BEV's pictures were written (an
    # incomplete bev.json left behind), exit 1
    assert main(["bev", str(d), "--id", sid, "--out", str(out), "--camera-set", "nope=1", "-q"]) == 2
    assert "segmenter[fusion]: unknown key 'nope'" in capsys.readouterr().err and not out.exists()
    assert main(["bev", str(d), "--id", sid, "--out", str(out), "--set", "bev.nope=1", "-q"]) == 2  # was 1
    assert "segmenter[lidar].bev: unknown key 'nope'" in capsys.readouterr().err and not out.exists()


# --- calibration "none": no p_2m written, so no integrity metric from a probability never estimated ----
def test_an_uncalibrated_run_writes_no_p_2m_and_scores_no_integrity(tmp_path):
    import bevclassic as bc
    from bevclassic.dataset import read_predictions
    from bevclassic.presets import resolve

    root = tmp_path / "d"
    _hand_made(root)
    (root / "queries" / "s0_prev.png").unlink()  # s1 localizes; s0 raises (its history frame is gone)
    _, cfg = resolve("fast", {"calibration": "none", "frames": 2})
    run = bc.evaluate(root, tmp_path / "r", cfg, plots=False)
    preds = read_predictions(tmp_path / "r" / "predictions.jsonl")
    assert run.errors == 1 and preds["s1"].pose is not None
    # every line said "p_2m": 0.0, and the run's integrity read ECE = its hit rate, 0 % covered
    assert all(p.p_2m is None for p in preds.values())
    assert "integrity" not in run.metrics["splits"]["overall"]
    assert "Integrity" not in (tmp_path / "r" / "report.md").read_text()
    run = bc.evaluate(root, tmp_path / "r2", resolve("fast", {"frames": 2})[1], plots=False)  # calibrated: kept
    assert run.metrics["splits"]["overall"]["integrity"]["n_with_p"] == 2


# --- whole numbers written as 10.0 (numpy floats, JavaScript) are whole numbers --------------------
def test_whole_numbers_written_with_a_decimal_point_are_read(tmp_path):
    from bevclassic.dataset import Dataset, read_predictions
    from bevclassic.errors import DatasetError, InputError

    root = tmp_path / "d"
    _hand_made(root)
    head = json.loads((root / "dataset.json").read_text())
    head["grid_cells"] = 10.0  # "must be a positive integer, got 10.0", though version 1.0 was read
    (root / "dataset.json").write_text(json.dumps(head))
    ds = Dataset(root)
    assert ds.header.grid_cells == 10 and isinstance(ds.header.grid_cells, int)
    assert ds.grid(ds["s0"]).shape == (10, 10)
    p = tmp_path / "predictions.jsonl"
    p.write_text(json.dumps({"id": "s0", "cell": [5.0, 5.0], "pose": {"x": 1100, "y": 2100, "yaw": 0}}) + "\n")
    assert read_predictions(p)["s0"].cell == (5, 5)
    for bad in (10.5, -2.0, 0.0):
        head["grid_cells"] = bad
        (root / "dataset.json").write_text(json.dumps(head))
        with pytest.raises(DatasetError, match="grid_cells.*must be a positive integer"):
            Dataset(root)
    p.write_text(json.dumps({"id": "s0", "cell": [5.5, 5], "pose": {"x": 1100, "y": 2100, "yaw": 0}}) + "\n")
    with pytest.raises(InputError, match="must be \\[row, col\\] integers, got \\[5.5, 5\\]"):
        read_predictions(p)


# --- a run folder given where the dataset goes ----------------------------------------------------
def test_a_run_folder_given_as_the_dataset_is_named_as_one(tmp_path, capsys):
    import bevclassic as bc
    from bevclassic.cli import main

    root = tmp_path / "d"
    _hand_made(root)
    bc.evaluate(root, tmp_path / "r", plots=False)
    # `eval r --out r2` (the arguments swapped or mistaken) said only "r/dataset.json: dataset header ... not found"
    assert main(["eval", str(tmp_path / "r"), "--out", str(tmp_path / "r2")]) == 1
    err = capsys.readouterr().err
    assert "is an eval run folder (config.json, predictions.jsonl), not a dataset" in err
    assert f"its dataset is {root.resolve()}" in err or f"its dataset is {root}" in err
    assert not (tmp_path / "r2").exists()


# --- predictions of samples the dataset no longer holds --------------------------------------------
def test_eval_says_when_predictions_name_samples_the_dataset_no_longer_holds(tmp_path):
    import bevclassic as bc
    from bevclassic.dataset import read_predictions

    root = tmp_path / "d"
    _hand_made(root)
    bc.evaluate(root, tmp_path / "r", plots=False)
    lines = (root / "samples.jsonl").read_text().splitlines(keepends=True)
    (root / "samples.jsonl").write_text(lines[0])  # s1 removed from the dataset
    run = bc.evaluate(root, tmp_path / "r", plots=False)
    # "0 localized now, 1 resumed" and nothing else: s1's line stayed, scored by nobody (and
    # metrics.score_files refuses the run's file for it)
    assert run.metrics["n_samples"] == 1
    assert any("1 line(s) of predictions.jsonl name samples the dataset no longer holds (first: s1" in n
               for n in run.notes), run.notes
    assert set(read_predictions(tmp_path / "r" / "predictions.jsonl")) == {"s0", "s1"}  # kept
    # re-scored from its files: refused as predictions of another dataset, unless ids= names the samples
    # to score (review18b: it was refused even then)
    from bevclassic.errors import InputError
    from bevclassic.metrics import score_files

    with pytest.raises(InputError, match="no sample 's1'.*ids= scores the samples it names"):
        score_files(root, tmp_path / "r" / "predictions.jsonl")
    again = score_files(root, tmp_path / "r" / "predictions.jsonl", ids=["s0"])
    assert again["n_samples"] == 1 and again["splits"]["overall"] == run.metrics["splits"]["overall"]


# --- an option of a nested group named where it lives ---------------------------------------------
def test_an_option_of_the_nested_correlation_group_is_named_where_it_lives(tmp_path):
    from bevclassic.errors import ConfigError
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve

    # preset accurate aligns with ecc, which takes the correlation options under `correlation`: the
    # refusal listed only ecc's own keys
    with pytest.raises(ConfigError, match=r"aligner\[ecc\]: unknown key 'corridor_reach_m'; did you mean "
                                          r"'correlation.corridor_reach_m'\?"):
        Localizer(resolve("accurate", {"aligner.options.corridor_reach_m": 60})[1])
    loc = Localizer(resolve("accurate", {"aligner.options.correlation.corridor_reach_m": 60})[1])
    assert loc.aligner.config.correlation.corridor_reach_m == 60


# --- a resumed run whose dataset.json now cuts another grid ----------------------------------------
def test_a_changed_grid_localizes_again_instead_of_scoring_old_cells_on_it(tmp_path):
    import bevclassic as bc
    from bevclassic.dataset import read_predictions

    root = tmp_path / "d"
    _hand_made(root)
    first = bc.evaluate(root, tmp_path / "r", plots=False)
    digests = {k: p.extra["sample_digest"] for k, p in read_predictions(tmp_path / "r" / "predictions.jsonl").items()}
    assert bc.evaluate(root, tmp_path / "r", plots=False).new == 0  # unchanged: resumed
    head = json.loads((root / "dataset.json").read_text())
    for cells in (20, 5):
        head["grid_cells"] = cells
        (root / "dataset.json").write_text(json.dumps(head))
        # 10 -> 20: the old cells scored on the new grid, "0 localized now", top-1x1 100 % -> 0 %; 10 -> 5:
        # "cell [5, 1] is outside the sample's 5 x 5 grid" on every resume
        run = bc.evaluate(root, tmp_path / "r", plots=False)
        assert run.new == 2 and run.skipped == 0
        preds = read_predictions(tmp_path / "r" / "predictions.jsonl")
        grid = bc.Dataset(root).grid(bc.Dataset(root)["s0"])
        assert grid.shape == (cells, cells) and all(0 <= p.cell[0] < cells for p in preds.values())
    # the default header hashes as before: lines written before this check resume untouched
    head["grid_cells"] = 10
    (root / "dataset.json").write_text(json.dumps(head))
    again = bc.evaluate(root, tmp_path / "r", plots=False)
    assert again.new == 2
    assert {k: p.extra["sample_digest"] for k, p in read_predictions(tmp_path / "r" / "predictions.jsonl").items()} \
        == digests
    assert again.metrics["splits"]["overall"]["top1x1"] == first.metrics["splits"]["overall"]["top1x1"]


# --- a run resumed across a refit of its p_2m table ------------------------------------------------
def test_a_run_resumed_with_another_p_2m_table_says_so(tmp_path):
    import shutil

    import bevclassic as bc
    from bevclassic.integrity import CALIBRATION_DIR
    from bevclassic.presets import resolve

    root = tmp_path / "d"
    _hand_made(root)
    table = tmp_path / "table.json"
    shutil.copy(CALIBRATION_DIR / "fast.json", table)
    _, cfg = resolve("fast", {"calibration": str(table)})
    bc.evaluate(root, tmp_path / "r", cfg, plots=False, limit=1)
    rec = json.loads((tmp_path / "r" / "config.json").read_text())
    assert set(k for k in rec["versions"] if k.startswith("p_2m")) == {"p_2m table table.json"}
    # refitted under the same name (as eval/fit_p2m.py rewrites bevclassic/calibration/fast.json): the
    # resumed run mixed the two tables' p_2m in one ECE without a word (the config is the same path)
    doc = json.loads(table.read_text())
    doc["intercept"] = float(doc["intercept"]) + 1.0
    table.write_text(json.dumps(doc))
    run = bc.evaluate(root, tmp_path / "r", cfg, plots=False)
    assert run.new == 1 and run.skipped == 1
    assert any("p_2m tables changed since this run folder was started" in n and "p_2m table table.json" in n
               for n in run.notes), run.notes
    # unchanged: nothing said
    assert not bc.evaluate(root, tmp_path / "r", cfg, plots=False).notes
    _, none = resolve("fast", {"calibration": "none"})
    bc.evaluate(root, tmp_path / "r0", none, plots=False)
    assert not any(k.startswith("p_2m") for k in json.loads((tmp_path / "r0" / "config.json").read_text())["versions"])


def test_a_run_folder_older_than_the_table_hashes_resumes_without_a_false_note(tmp_path):
    """review18b: a run folder written before config.json recorded the p_2m tables' hashes was told on its
    first resume that the tables had changed (a key it never recorded counted as a change); now only keys
    both records hold are compared. A calibration-none folder whose lines an older version wrote with
    "p_2m": 0.0 scores no integrity on resume (it reported ECE 1.000)."""
    import bevclassic as bc
    from bevclassic.presets import resolve

    root = tmp_path / "d"
    _hand_made(root)
    _, cfg = resolve("fast")
    bc.evaluate(root, tmp_path / "r", cfg, plots=False)
    path = tmp_path / "r" / "config.json"
    rec = json.loads(path.read_text())
    rec["versions"] = {k: v for k, v in rec["versions"].items() if not k.startswith("p_2m")}
    path.write_text(json.dumps(rec))
    run = bc.evaluate(root, tmp_path / "r", cfg, plots=False)
    assert run.skipped == 2 and not run.notes, run.notes
    assert "earlier_versions" not in json.loads(path.read_text())
    _, none = resolve("fast", {"calibration": "none"})
    bc.evaluate(root, tmp_path / "r0", none, plots=False)
    lines = [json.loads(t) for t in (tmp_path / "r0" / "predictions.jsonl").read_text().splitlines()]
    (tmp_path / "r0" / "predictions.jsonl").write_text("".join(json.dumps({**d, "p_2m": 0.0}) + "\n" for d in lines))
    run = bc.evaluate(root, tmp_path / "r0", none, plots=False)
    assert run.skipped == 2 and "integrity" not in run.metrics["splits"]["overall"]


def test_validate_json_is_one_object_on_a_config_error(tmp_path, capsys):
    """review18b: validate --json with a refused --set left stdout empty (exit 2); now its report's shape."""
    from bevclassic.cli import main

    root = tmp_path / "d"
    _hand_made(root)
    assert main(["validate", str(root), "--json", "--set", "nope=1"]) == 2
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert doc["valid"] is False and doc["exit_code"] == 2 and "unknown key 'nope'" in doc["errors"][0] in err


# --- a p_2m table refitted in this process is read again --------------------------------------------
def test_a_p_2m_table_rewritten_in_this_process_is_read_again(tmp_path):
    import os
    import shutil

    import bevclassic as bc
    from bevclassic.integrity import CALIBRATION_DIR
    from bevclassic.presets import resolve

    root = tmp_path / "d"
    _hand_made(root)
    table = tmp_path / "table.json"
    shutil.copy(CALIBRATION_DIR / "fast.json", table)
    loc = dict(preset=resolve("fast", {"calibration": str(table)})[1])
    s = bc.Dataset(root)["s0"]
    q, m = bc.Dataset(root).load_query(s), bc.Dataset(root).load_map("maps/town.png")
    before = bc.localize(q, m, **loc).p_2m
    doc = json.loads(table.read_text())
    doc["intercept"] = float(doc["intercept"]) - 20.0  # a refit that trusts nothing
    doc["isotonic"] = None
    table.write_text(json.dumps(doc))
    st = os.stat(table)
    os.utime(table, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))  # a later write, whatever the clock's grain
    after = bc.localize(q, m, **loc).p_2m
    # the cached table of the first call answered: the same p_2m after the refit
    assert after < before / 100, (before, after)


# --- bc.Localizer("fast") says how to name a preset -----------------------------------------------
def test_a_localizer_given_a_preset_name_says_how_to_pass_one():
    import bevclassic as bc
    from bevclassic.errors import ConfigError

    # "localizer: expected a mapping of options, got 'fast'": what, not how
    with pytest.raises(ConfigError, match=r"a preset by name is bc.Localizer\(bc.preset\('fast'\)\)"):
        bc.Localizer("fast")
    assert bc.Localizer(bc.preset("fast")).config.aligner.name == "correlation"


def test_the_default_header_keeps_the_sample_digests_of_older_run_folders(tmp_path):
    """The resume digest hashes dataset.json's grid and classes only when they are not the default, so a
    run folder written before that change resumes its lines: for the default header the digest is the
    one b627c3f computed (its formula, written out here: the sample's line, then each file it names with
    its size and time). review18b: the test above compares digests this code computed, which cannot
    catch a change."""
    import hashlib
    import os

    from bevclassic.dataset import Dataset, sample_paths

    def before(ds, sample):  # Dataset.digest as of b627c3f
        h = hashlib.sha1(json.dumps(sample.to_dict(), sort_keys=True, separators=(",", ":"), default=str).encode())
        for rel in [rel for _, rel in sample_paths(sample)] + [os.path.splitext(sample.map)[0] + ".json"]:
            st = os.stat(ds.root / rel)
            h.update(f"\0{rel}\0{st.st_size}\0{st.st_mtime_ns}".encode())
        return h.hexdigest()[:16]

    root = tmp_path / "d"
    _hand_made(root)
    ds = Dataset(root)
    assert {s.id: ds.digest(s) for s in ds.samples} == {s.id: before(ds, s) for s in ds.samples}
    head = json.loads((root / "dataset.json").read_text())
    head["grid_cells"] = 20  # not the default: hashed, so a changed grid re-localizes
    (root / "dataset.json").write_text(json.dumps(head))
    ds = Dataset(root)
    assert all(ds.digest(s) != before(ds, s) for s in ds.samples)
