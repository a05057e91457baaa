"""Session 20's probe (eval/results/probe20_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file and key, or the right result)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from bevclassic.errors import ConfigError, InputError

DATA = Path(os.environ.get("BEVCLASSIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


# --- --set: a mapping option's values are typed, a bare `dict` option must be a mapping ---------------
@pytest.mark.parametrize("kind, name, options, message", [
    # an AttributeError traceback from the aligner's own check ('list' object has no attribute 'items')
    ("aligner", "correlation", {"class_weights": [1, 2]},
     "aligner[correlation].class_weights: expected a mapping, got [1, 2]"),
    ("aligner", "correlation", {"class_weights": "walkway"},
     "aligner[correlation].class_weights: expected a mapping, got 'walkway'"),
    # "retriever[pyramid]: could not convert string to float: 'x'" (no key); true was read as weight 1
    ("retriever", "pyramid", {"channels": {"walkway": "x"}},
     "retriever[pyramid].channels.walkway: expected a number, got 'x'"),
    ("retriever", "pyramid", {"channels": {"walkway": True}},
     "retriever[pyramid].channels.walkway: expected a number, got True"),
    ("retriever", "correlation", {"channels": {"walkway": None}},
     "retriever[correlation].channels.walkway: expected a number, got None"),
])
def test_mapping_options_are_type_checked_with_their_key(kind, name, options, message):
    from bevclassic import registry

    with pytest.raises(ConfigError) as e:
        registry.create(kind, name, options)
    assert str(e.value) == message


def test_mapping_option_values_given_as_text_numbers_are_read():
    from bevclassic import registry

    r = registry.create("retriever", "pyramid", {"channels": {"walkway": "2"}})
    assert r.config.channels["walkway"] == 2.0 and isinstance(r.config.channels["walkway"], float)


# --- plots: the error CDF of a run whose errors are all alike, or all below the axis -------------------
def _cdf_line(monkeypatch, tmp_path, errors):
    import math

    from bevclassic import plots
    from bevclassic.metrics import SampleScore

    drawn = {}

    def keep(fig, path):
        drawn["ax"] = fig.axes[0]
        fig.savefig(path)
        return path
    monkeypatch.setattr(plots, "_save", keep)
    scores = [SampleScore(f"s{i}", False, False, None, None, math.isfinite(e), e, 0.0, 1.0, 0.1)
              for i, e in enumerate(errors)]
    plots.error_cdf(tmp_path / "cdf.png", scores)
    ax = drawn["ax"]
    assert len(ax.lines) == 1 + 4  # the curve, then the four recall thresholds
    x, y = (np.asarray(v, float) for v in ax.lines[0].get_data())
    return ax, x, y


@pytest.mark.parametrize("errors, final", [
    ([0.0] * 5, 1.0),                   # a perfect run: 0 m on a log axis drew nothing (an empty plot)
    ([0.5] * 4 + [float("inf")], 0.8),  # errors all alike: a step curve of one x drew nothing
    ([0.01, 0.3, 2.0, 40.0], 1.0),      # below the axis' 5 cm
])
def test_error_cdf_runs_across_the_axis_and_shows_every_found_sample(monkeypatch, tmp_path, errors, final):
    ax, x, y = _cdf_line(monkeypatch, tmp_path, errors)
    lo, hi = ax.get_xlim()
    assert x[0] == pytest.approx(lo) and x[-1] == pytest.approx(hi)  # from the left edge to the right one
    assert y[0] == 0.0 and y[-1] == pytest.approx(final)
    assert np.all(x >= lo) and np.all(np.diff(y) >= 0)
    assert ax.get_ylim()[1] > 1.0  # a curve at 1.0 lay on the frame, unseen
    # the fraction at 1 m is the run's Recall@1 m
    at_1m = y[np.searchsorted(x, 1.0, side="right") - 1]
    assert at_1m == pytest.approx(np.mean(np.asarray(errors) <= 1.0))


# --- fusion: evidence tables are log-odds of a sane size; the fused posterior never overflows ---------
@pytest.mark.parametrize("entry", [[1e30, -1e30], [1e38, 0.0], [0.0, -31.0]])
def test_fusion_table_entries_past_any_measured_log_odds_are_refused(entry):
    from bevclassic import registry

    with pytest.raises(ConfigError) as e:  # ran: numpy printed "overflow encountered in exp"
        registry.create("segmenter", "fusion", {"night": {"lidar": {"drivable_area": entry}}})
    assert str(e.value).startswith("segmenter[fusion].night.lidar: drivable_area must be natural log-odds "
                                   "within +-30")


def test_fused_evidence_of_strong_sensors_is_a_posterior_without_overflow():
    from bevclassic.fusion.evidence import MAX_LLR, ClassEvidence, fuse_evidence
    from bevclassic.geometry import EgoFrame
    from bevclassic.raster import CLASSES, BEVRaster

    frame = EgoFrame((8, 8), 0.5)
    layers = np.zeros((len(CLASSES), 8, 8), np.float32)
    layers[0, :4] = 1.0  # drivable ahead, none behind, said by all three sensors at full strength
    r = BEVRaster(layers, CLASSES, frame, np.ones((8, 8), bool))
    strong = ClassEvidence(drivable_area=(MAX_LLR, -MAX_LLR))
    names = ("lidar", "camera", "camera_shadow")
    with np.errstate(all="raise"):  # 3 x 30 log-odds: exp(90) is past float32's range
        out = fuse_evidence({n: r for n in names}, {n: strong for n in names})
    d = out.layer("drivable_area")
    assert np.all(d[:4] == 1.0) and np.all(d[4:] < 1e-20) and out.valid.all()


# --- bev: a camera's name (from the dataset) names its picture, and nothing outside --out ---------------
@pytest.fixture(scope="module")
def camera_dataset(tmp_path_factory):
    from bevclassic.synth import write_dataset

    d = tmp_path_factory.mktemp("cams") / "d"
    write_dataset(d, seed=41, samples=1, town_size_m=600.0, query_m=60.0, sensors=("lidar", "camera"))
    return d


def _renamed(src: Path, dst: Path, names: dict[int, str]) -> Path:
    import shutil

    shutil.copytree(src, dst)
    rec = json.loads((dst / "samples.jsonl").read_text().splitlines()[0])
    for j, name in names.items():
        rec["sensors"]["cameras"][j]["name"] = name
    (dst / "samples.jsonl").write_text(json.dumps(rec) + "\n")
    return dst


def test_bev_camera_named_like_a_path_writes_inside_out_only(camera_dataset, tmp_path):
    from bevclassic.cli import main

    work = tmp_path / "work"
    (work / "victim").mkdir(parents=True)
    precious = work / "victim" / "notes.png"
    precious.write_text("precious")
    d = _renamed(camera_dataset, tmp_path / "d", {0: "../../../victim/notes"})
    out = work / "b"
    assert main(["bev", str(d), "--id", "synth41_00000", "--out", str(out), "-q"]) == 0
    # was: save_rgb made b/camera_ipm_.. and wrote the camera's picture over work/victim/notes.png
    assert precious.read_text() == "precious"
    assert sorted(p.name for p in work.iterdir()) == ["b", "victim"]
    assert all(p.is_file() for p in out.iterdir())  # no folder made inside --out either
    listed = json.loads((out / "bev.json").read_text())["files"]
    assert "camera_ipm__.._.._victim_notes.png" in listed
    assert sorted(listed) == sorted(p.name for p in out.glob("*.png"))


def test_bev_cameras_of_one_name_keep_a_picture_each(camera_dataset, tmp_path):
    from bevclassic.cli import main

    cams = json.loads((camera_dataset / "samples.jsonl").read_text().splitlines()[0])["sensors"]["cameras"]
    assert len(cams) >= 3
    d = _renamed(camera_dataset, tmp_path / "d", {j: "cam" for j in range(len(cams) - 1)} | {len(cams) - 1: "blend"})
    out = tmp_path / "b"
    assert main(["bev", str(d), "--id", "synth41_00000", "--out", str(out), "-q"]) == 0
    # was: one camera_ipm_cam.png drawn over by each camera in turn, and "blend" over by the mosaic
    ipm = sorted(p.name for p in out.glob("camera_ipm_*.png"))
    expected = ["camera_ipm_cam.png"] + [f"camera_ipm_cam_{k}.png" for k in range(2, len(cams))]
    assert ipm == sorted(expected + ["camera_ipm_blend.png", "camera_ipm_blend_2.png"])
    pixels = {p.name: __import__("cv2").imread(str(out / p.name)).tobytes() for p in out.glob("camera_ipm_*.png")}
    assert len(set(pixels.values())) == len(pixels)  # a picture each, none a copy of another


# --- retrievers: the counts that size an array at once are bounded ---------------------------------------
@pytest.mark.parametrize("name, options, message", [
    # 16 GB RSS over 68 s for one sample (720 headings correlated at once; the default 8 takes 0.35 GB)
    ("correlation", {"rotation_chunk": 720}, "retriever[correlation].rotation_chunk: 720 is out of range "
                                             "(allowed: in [1, 32])"),
    # every sample an error row "MemoryError: Unable to allocate 6.87 GiB" / "103. GiB" (or that much RSS)
    ("descriptors", {"rings": 100000}, "retriever[descriptors].rings: 100000 is out of range (allowed: in [1, 32])"),
    ("descriptors", {"harmonics": 10 ** 6}, "retriever[descriptors].harmonics: 1000000 is out of range "
                                            "(allowed: in [0, 16])"),
])
def test_retriever_batch_and_descriptor_sizes_are_bounded(name, options, message):
    from bevclassic import registry

    with pytest.raises(ConfigError) as e:
        registry.create("retriever", name, options)
    assert str(e.value) == message


def test_retriever_sizes_at_their_bounds_are_taken():
    from bevclassic import registry

    assert registry.create("retriever", "correlation", {"rotation_chunk": 32}).config.rotation_chunk == 32
    cfg = registry.create("retriever", "descriptors", {"rings": 32, "harmonics": 16}).config
    assert (cfg.rings, cfg.harmonics) == (32, 16)


# --- learned: a file that is no torch checkpoint is said to be one, not torch.load's weights_only advice ----
@pytest.mark.parametrize("content, said", [
    (b'{"model": "m.pt"}\n', "is not a torch file: it begins b'{\"model\"', a JSON file"),
    (b"\x89PNG\r\n\x1a\n" + bytes(40), "is not a torch file: it begins b'\\x89PNG\\r\\n\\x1a\\n', a PNG image"),
    (b"", "is empty (0 bytes): not a torch file"),
    ("cut", "is a torch (zip) file without its end: a truncated file (copy cut short?)"),
])
def test_learned_model_that_is_no_torch_file_is_named_as_such(tmp_path, content, said):
    torch = pytest.importorskip("torch")
    from bevclassic.learned.nets import load_model

    path = tmp_path / "model.pt"
    if content == "cut":
        import io

        buf = io.BytesIO()
        torch.save({"format": "bevclassic-learned-retriever", "w": torch.zeros(20000)}, buf)
        content = buf.getvalue()[:len(buf.getvalue()) // 2]
    path.write_bytes(content)
    with pytest.raises(InputError) as e:
        load_model(path)
    # was: "cannot read a torch file (UnpicklingError: Weights only load failed ... Re-running `torch.load` with
    # `weights_only` set to `False` will likely succeed ...", ten lines; a cut file: "... internal miniz error ..."
    assert e.value.key == "model" and e.value.file == str(path)
    assert str(e.value) == f"{path}, key 'model': {said} (a model file is written by bevclassic train-retriever)"


def test_learned_model_path_that_is_a_folder_is_not_called_missing(tmp_path):
    pytest.importorskip("torch")
    from bevclassic.learned.nets import load_model

    with pytest.raises(InputError) as e:
        load_model(tmp_path)
    assert "is a folder, not a model file" in str(e.value)  # was "model file not found"


def test_torch_load_error_keeps_its_first_line_only():
    from bevclassic.learned.torchfile import load_error_text

    exc = RuntimeError("Weights only load failed.\nRe-running `torch.load` with `weights_only` set to `False` ...")
    assert load_error_text(exc) == "RuntimeError: Weights only load failed."


# --- train-retriever / learned: widths and thread counts are bounded before torch allocates ------------------
@pytest.mark.parametrize("argv, message", [
    # a RuntimeError traceback: "DefaultCPUAllocator: can't allocate memory: you tried to allocate 12000000000000 bytes"
    (["--set", "model.dim=1000000"], "train-retriever.model.dim: 1000000 is out of range (allowed: in [1, 2048])"),
    (["--backbone", "tiny", "--set", "model.tiny_channels=1000000"],
     "train-retriever.model.tiny_channels: 1000000 is out of range (allowed: in [2, 2048])"),
    (["--set", "model.heads=0"], "train-retriever.model.heads: 0 is out of range (allowed: in [1, 64])"),
    # ran: one epoch of one sample took 76 s on 2 cores instead of 0.05 s
    (["--threads", "10000"], "--threads must be at most 256 (0: torch's default), got 10000"),
])
def test_train_retriever_sizes_are_refused_before_any_work(tmp_path, capsys, argv, message):
    pytest.importorskip("torch")
    from bevclassic.cli import main

    out = tmp_path / "m.pt"
    assert main(["train-retriever", str(tmp_path / "no-dataset-read"), "--out", str(out), "--quiet", *argv]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_learned_retriever_threads_are_bounded():
    from bevclassic import registry

    with pytest.raises(ConfigError) as e:
        registry.create("retriever", "learned", {"model": "m.pt", "threads": 1000})
    assert str(e.value) == "retriever[learned].threads: 1000 is out of range (allowed: in [0, 256])"


# --- validate: a history frame placed off the query (a world pose for rel_pose) is said ----------------------
def test_validate_warns_of_history_frames_that_cannot_overlap_the_query(tmp_path):
    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=43, samples=2, frames=3, town_size_m=600.0, query_m=60.0)
    lines = [json.loads(t) for t in (d / "samples.jsonl").read_text().splitlines()]
    _, errors, summary = validate_dataset(d)
    assert not errors and summary["warnings"] == []  # odometry a few metres apart: nothing to say
    rec = lines[1]
    # the earlier frame's world pose written where its pose relative to now goes
    rec["history"][0]["rel_pose"] = {"x": rec["pose"]["x"] - 5.0, "y": rec["pose"]["y"], "yaw": rec["pose"]["yaw"]}
    (d / "samples.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    _, errors, summary = validate_dataset(d)
    # was: "valid", no word, while eval --set frames=3 fused a frame that added nothing and counted it as used
    assert not errors and len(summary["warnings"]) == 1
    w = summary["warnings"][0]
    assert w.startswith(f"{d / 'samples.jsonl'}:2, key 'history[0].rel_pose': puts this earlier frame ")
    assert "nothing it observed reaches the current query's canvas" in w and "not a world pose" in w


# --- synth --level: kernel radii and shape counts are bounded ---------------------------------------------------
@pytest.mark.parametrize("field, value, message", [
    # a cv2.error traceback asking 34 GB for one kernel (radii in px at 0.5 m/px)
    ("morph_px", 100000, ".morph_px: 100000 is out of range (allowed: in [0, 100])"),
    ("smear_px", 100000, ".smear_px: 100000 is out of range (allowed: in [0, 100])"),
    # each ran past a minute for one sample (a Poisson mean of 1e9 shapes drawn one by one)
    ("spurious_blobs", 1e9, ".spurious_blobs: 1000000000.0 is out of range (allowed: in [0, 1000])"),
    ("false_dashes", 1e9, ".false_dashes: 1000000000.0 is out of range (allowed: in [0, 1000])"),
    ("erase_blobs", 1e9, ".erase_blobs: 1000000000.0 is out of range (allowed: in [0, 1000])"),
    ("occlusion_blobs", 1e8, ".occlusion_blobs: 100000000.0 is out of range (allowed: in [0, 1000])"),
    ("occlusion_sectors", [10 ** 6, 10 ** 6], ".occlusion_sectors[0]: 1000000 is out of range (allowed: in [0, 1000])"),
])
def test_synth_level_file_sizes_are_refused_up_front(tmp_path, capsys, field, value, message):
    from bevclassic.cli import main

    level = tmp_path / "lv.json"
    level.write_text(json.dumps({"base": "noisy", field: value}))
    out = tmp_path / "d"
    with pytest.raises(SystemExit) as e:
        main(["synth", "--out", str(out), "--samples", "1", "--level", str(level), "-q"])
    assert e.value.code == 2
    assert f"{level}{message}" in capsys.readouterr().err and not out.exists()  # the file and the field


def test_synth_level_at_its_bounds_in_rain_is_drawn():
    from bevclassic.synth.corrupt import MAX_SHAPES, NOISY, CorruptionLevel, for_context
    from dataclasses import replace

    lv = replace(NOISY, name="most", spurious_blobs=MAX_SHAPES)
    assert isinstance(lv, CorruptionLevel)
    # rain draws half as many spurious blobs again: capped at the bound, not a ValueError mid-dataset
    assert for_context(lv, rain=True).spurious_blobs == MAX_SHAPES


# --- presets --write: an edited preset (or someone's file of that name) is not written over -------------------
def test_presets_write_keeps_a_file_that_is_not_the_preset(tmp_path, capsys):
    from bevclassic.cli import main
    from bevclassic.presets import PRESETS

    folder = tmp_path / "mine"
    folder.mkdir()
    tuned = '{"note": "my tuned fast preset"}\n'
    (folder / "fast.json").write_text(tuned)
    # was: rc 0 and fast.json replaced without a word (the mirror is there for users to edit)
    assert main(["presets", "--write", str(folder)]) == 1
    err = capsys.readouterr().err
    assert "fast.json already there and not the preset" in err and "--overwrite" in err
    assert (folder / "fast.json").read_text() == tuned and sorted(p.name for p in folder.iterdir()) == ["fast.json"]
    assert main(["presets", "--write", str(folder), "--overwrite"]) == 0
    assert {p.stem for p in folder.iterdir()} == set(PRESETS)
    assert json.loads((folder / "fast.json").read_text()) == PRESETS["fast"]
    # a mirror that already holds the presets is rewritten as before, without --overwrite
    assert main(["presets", "--write", str(folder)]) == 0
    assert main(["presets", "--overwrite"]) == 2


# --- eval: another tool's predictions taken into a run folder are said to be so ---------------------------------
def test_eval_says_which_predictions_it_took_from_the_folder(tmp_path):
    import bevclassic as bc
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=44, samples=3, town_size_m=600.0)
    samples = [json.loads(t) for t in (d / "samples.jsonl").read_text().splitlines()]
    out = tmp_path / "r"
    out.mkdir()
    # another tool's lines (the format's keys only) for two of the three samples
    theirs = [{"id": s["id"], "cell": [0, 0], "pose": s["pose"], "ok": True, "time_s": 0.01} for s in samples[:2]]
    (out / "predictions.jsonl").write_text("".join(json.dumps(t) + "\n" for t in theirs))
    notes: list[str] = []
    run = bc.evaluate(d, out, bc.preset("fast"), plots=False, on_note=notes.append)
    # was: "preset fast: 1 localized now, 2 resumed" and a report of preset fast, no word of whose lines they were
    assert (run.new, run.skipped) == (1, 2)
    said = [n for n in notes if "were there before this run" in n]
    assert said == ["2 line(s) of predictions.jsonl were there before this run (the folder had no config.json): "
                    "scored as they are, as if localized by preset 'fast' (the report and config.json name this "
                    "run's config, not what wrote them)"]
    assert run.metrics["splits"]["overall"]["recall_m"]["1"] >= 2 / 3  # their exact poses are scored
    notes.clear()
    bc.evaluate(d, out, bc.preset("fast"), plots=False, on_note=notes.append)  # a resume of its own run: nothing
    assert not [n for n in notes if "were there before" in n]


# --- eval: bevclassic's own keys in a line it did not write (another tool's, a hand edit) are not a traceback ----
@pytest.fixture(scope="module")
def two_samples(tmp_path_factory):
    from bevclassic.synth import write_dataset

    d = tmp_path_factory.mktemp("two") / "d"
    write_dataset(d, seed=45, samples=2, town_size_m=600.0)
    return d


@pytest.mark.parametrize("extra", [
    {"stage_s": [1, 2]},               # AttributeError: 'list' object has no attribute 'items'
    {"stage_s": {"align": "x"}},       # TypeError: the resolved dtypes are not compatible with add.reduce
    {"cpu_s": "x"},                    # ValueError: could not convert string to float: 'x'
    {"cell_scores": [1, 2, 3]},        # TypeError: 'int' object is not iterable (in the heat-map plot)
    {"cell_scores": "abc"},            # ValueError: could not convert string to float: 'a'
    {"cell_scores": [[1, 2], [3]]},    # ValueError: ... inhomogeneous shape
])
def test_eval_scores_lines_whose_extension_keys_are_not_its_own(two_samples, tmp_path, extra):
    import bevclassic as bc

    samples = [json.loads(t) for t in (two_samples / "samples.jsonl").read_text().splitlines()]
    out = tmp_path / "r"
    out.mkdir()
    lines = [dict({"id": s["id"], "cell": [0, 0], "pose": s["pose"], "ok": True, "time_s": 0.5, "p_2m": 0.9},
                  **extra) for s in samples]
    (out / "predictions.jsonl").write_text("".join(json.dumps(t) + "\n" for t in lines))
    run = bc.evaluate(two_samples, out, bc.preset("fast"), plots=True)
    assert run.new == 0 and run.metrics["splits"]["overall"]["recall_m"]["1"] == 1.0
    assert run.metrics["timing"]["mean_time_s"] == pytest.approx(0.5)
    assert run.metrics["timing"]["mean_cpu_ms"] is None and run.metrics["timing"]["stage_mean_ms"] == {}
    assert (out / "report.md").is_file() and (out / "error_cdf.png").is_file()
    assert not (out / "score_heatmaps.png").exists()  # no usable score grid: no heat map


def test_eval_heat_map_reads_a_rectangle_of_scores_with_nulls(two_samples, tmp_path):
    import bevclassic as bc

    samples = [json.loads(t) for t in (two_samples / "samples.jsonl").read_text().splitlines()]
    out = tmp_path / "r"
    out.mkdir()
    grid = [[0.5] * 10 for _ in range(10)]
    grid[3][4] = None
    lines = [{"id": s["id"], "cell": [0, 0], "pose": s["pose"], "ok": True, "time_s": 0.5, "cell_scores": grid,
              "cpu_s": 0.25, "stage_s": {"align": 0.125, "retrieve": None}} for s in samples]
    (out / "predictions.jsonl").write_text("".join(json.dumps(t) + "\n" for t in lines))
    run = bc.evaluate(two_samples, out, bc.preset("fast"), plots=True)
    assert (out / "score_heatmaps.png").is_file()
    assert run.metrics["timing"]["mean_cpu_ms"] == pytest.approx(250.0)
    assert run.metrics["timing"]["stage_mean_ms"] == {"align": pytest.approx(125.0)}


def test_validate_warns_of_lidar_sweeps_placed_by_a_world_pose(camera_dataset, tmp_path):
    import shutil

    from bevclassic.dataset import validate_dataset

    d = tmp_path / "d"
    shutil.copytree(camera_dataset, d)
    rec = json.loads((d / "samples.jsonl").read_text().splitlines()[0])
    lidar = rec["sensors"]["lidar"]
    rec["sensors"]["lidar_history"] = [
        {"lidar": lidar, "rel_pose": {"x": rec["pose"]["x"], "y": rec["pose"]["y"], "yaw": 0.0}},  # a world pose
        {"lidar": lidar, "rel_pose": {"x": -1.0, "y": 0.0, "yaw": 0.0}},                          # odometry
        {"lidar": lidar}]                                                                           # placed by ICP
    (d / "samples.jsonl").write_text(json.dumps(rec) + "\n")
    _, errors, summary = validate_dataset(d, deep=False)
    # was: valid, no word; the lidar segmenter accumulated a sweep whose points all fell off its BEV
    assert not errors and len(summary["warnings"]) == 1
    w = summary["warnings"][0]
    assert w.startswith(f"{d / 'samples.jsonl'}:1, key 'sensors.lidar_history[0].rel_pose': puts this earlier sweep ")
    assert "(over 250 m; odometry between sweeps is metres)" in w and "not a world pose" in w


# --- validate: a camera frame of another convention (upside down, looking at the sky) is said ------------------
def test_validate_warns_of_cameras_of_another_axes_convention(camera_dataset, tmp_path):
    import shutil

    from bevclassic.dataset import validate_dataset

    d = tmp_path / "d"
    shutil.copytree(camera_dataset, d)
    rec = json.loads((d / "samples.jsonl").read_text().splitlines()[0])
    cams = rec["sensors"]["cameras"]
    _, errors, summary = validate_dataset(d)
    assert not errors and summary["warnings"] == []  # the simulated rig: OpenCV axes, nothing to say
    # camera 0 in OpenGL axes (y up, looking along -z): y and z flipped; camera 1 in CARLA axes (z up)
    t0 = np.array(cams[0]["T_ego_cam"])
    t0[:3, 1:3] *= -1
    cams[0]["T_ego_cam"] = t0.tolist()
    cams[1]["T_ego_cam"] = [[0, 1, 0, 1.5], [-1, 0, 0, 0], [0, 0, 1, 1.6], [0, 0, 0, 1]]
    (d / "samples.jsonl").write_text(json.dumps(rec) + "\n")
    _, errors, summary = validate_dataset(d)
    # was: valid without a word; the IPM projected the sky onto the ground behind the car
    assert not errors and len(summary["warnings"]) == 2
    w0, w1 = summary["warnings"]
    assert w0.startswith(f"{d / 'samples.jsonl'}:1, key 'sensors.cameras[0].T_ego_cam': camera {cams[0]['name']}: "
                         f"the image's downward axis (camera +y) points up in the ego frame")
    assert "OpenGL / Blender" in w0
    assert "key 'sensors.cameras[1].T_ego_cam'" in w1 and "points 90 deg above the horizon: it sees no ground" in w1


@pytest.mark.parametrize("overrides, message", [
    # "localizer.aligner: StageConfig.__init__() missing 1 required positional argument: 'name'"
    (["aligner=null"], "localizer.aligner: expected a mapping of options, got None"),
    # ran with the night tables replaced by ContextEvidence()'s defaults: the day's tables, no word
    (["segmenter.name=fusion", "segmenter.options.night=null"],
     "segmenter[fusion].night: expected a mapping of options, got None"),
])
def test_null_for_a_group_of_options_is_refused(overrides, message):
    from bevclassic.config import apply_overrides, parse_overrides
    from bevclassic.localizer import Localizer
    from bevclassic.presets import preset

    with pytest.raises(ConfigError) as e:
        Localizer(apply_overrides(preset("fast"), parse_overrides(overrides)))
    assert str(e.value) == message


def test_index_names_a_retriever_without_map_index_as_the_config_does(tmp_path, capsys):
    from bevclassic.cli import main

    assert main(["index", str(tmp_path), "--set", "retriever.name=descriptors"]) == 2
    err = capsys.readouterr().err
    # was: "retriever DescriptorRetriever is prepared per window ..." (a class name nobody typed)
    assert "retriever 'descriptors' is prepared per window and has no map index" in err
    assert "retrievers with one: " in err and "pyramid" in err.split("retrievers with one: ")[1]


# --- eval / validate: a learned model of other grid cells than the dataset's is said before any work -------------
def test_learned_model_of_other_cells_is_refused_before_the_run(two_samples, tmp_path, capsys):
    pytest.importorskip("torch")
    from bevclassic.cli import main
    from bevclassic.learned.nets import CrossAttentionRetriever, ModelConfig, save_model
    from bevclassic.raster import CLASSES

    model = tmp_path / "m.pt"
    save_model(model, CrossAttentionRetriever(ModelConfig(backbone="pool", cells=4, dim=32, heads=8), CLASSES))
    argv = ["--preset", "learned", "--set", f"retriever.options.model={model}"]
    out = tmp_path / "r"
    # was: every sample an error row ("InputError: key 'grid_cells': the model predicts a 4 x 4 grid ..."), the run
    # scored 0 % (and validate --preset said "valid")
    assert main(["eval", str(two_samples), "--out", str(out), "-q", "--no-plots", *argv]) == 1
    err = capsys.readouterr().err
    said = ("dataset.json, key 'grid_cells': retriever 'learned': the model predicts a 4 x 4 grid but the dataset "
            "asks for 10 x 10 (grid_cells / cell_m), for 2 of 2 sample(s) (first: id 'synth45_00000')")
    assert said in err and "nothing was localized" in err and not out.exists()
    assert main(["validate", str(two_samples), *argv]) == 1
    err = capsys.readouterr().err
    assert said in err and "eval with this config would localize nothing" in err


# --- validate: a long history is decoded one frame at a time ------------------------------------------------------
def test_validate_memory_does_not_grow_with_the_history(tmp_path):
    import tracemalloc

    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    def peak_mb(frames: int) -> float:
        d = tmp_path / f"d{frames}"
        write_dataset(d, seed=46, samples=1, frames=frames, town_size_m=600.0)
        tracemalloc.start()
        try:
            _, errors, summary = validate_dataset(d)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert not errors and summary["optional_fields"]["history"] == 1
        return peak / 2 ** 20

    few, many = peak_mb(3), peak_mb(200)
    # was: every frame of the sample held at once, about 1 MB each (1.1 GB of RSS for 1000 frames)
    assert many < few + 20, (few, many)


def test_eval_refuses_a_history_frame_of_another_size_as_validate_does(tmp_path):
    import cv2

    import bevclassic as bc
    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=47, samples=1, frames=2, town_size_m=600.0)
    rec = json.loads((d / "samples.jsonl").read_text())
    h = rec["history"][0]
    for key in ("query", "query_valid"):
        if h.get(key):
            a = cv2.imread(str(d / h[key]), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(d / h[key]), cv2.resize(a, (100, 100), interpolation=cv2.INTER_NEAREST))
    said = "key 'history[0].query': history raster shape (100, 100) != query shape (200, 200)"
    _, errors, _ = validate_dataset(d)
    assert len(errors) == 1 and said in errors[0]  # the format: a raster of the wrong shape is an error
    # was: eval fused the frame without a word (as a 50 m frame at the sample's 0.5 m/px), where validate refused it
    run = bc.evaluate(d, tmp_path / "r", bc.preset("fast") | {"frames": 2}, plots=False)
    assert run.errors == 1
    line = json.loads((tmp_path / "r" / "predictions.jsonl").read_text())
    assert said in line["reason"] and "samples.jsonl:1" in line["reason"]
    # with one frame the history is not read, so not refused
    assert bc.evaluate(d, tmp_path / "r1", bc.preset("fast"), plots=False).errors == 0


def test_eval_compare_names_are_stripped_and_none_is_blank(tmp_path, capsys):
    from bevclassic.cli import main

    runs = []
    for name in ("r1", "r2"):
        (tmp_path / name).mkdir()
        runs.append(str(tmp_path / name))
    # was: "a, " gave a row without a name (",b" was refused); names are checked before any run is read
    assert main(["eval-compare", *runs, "--names", "a, "]) == 2
    assert "--names must name each run once, got 'a, '" in capsys.readouterr().err


def test_report_lists_the_most_common_reasons_first_and_at_most_twenty(two_samples):
    from bevclassic.dataset import Dataset
    from bevclassic.metrics import score
    from bevclassic.report import render_report

    metrics, _ = score(Dataset(two_samples), {})
    # another tool's reasons, each with its own score: one table row per declined sample
    metrics["failures"] = {f"no match (score 0.{i:04d})": 1 for i in range(500)} | {"query empty": 7}
    text = render_report(metrics, config={"segmenter": {"name": "query"}, "retriever": {"name": "r"},
                                          "aligner": {"name": "a"}, "frames": 1, "top_k": 1},
                         label="x", dataset="d")
    table = text.split("## Not localized (ok: false)")[1].strip().splitlines()
    rows = [r for r in table if r.startswith("| ") and not r.startswith("| reason")]
    # was: 501 rows in name order
    assert rows[0] == "| query empty | 7 |" and len(rows) == 21
    assert rows[-1] == "| ... 481 other reasons (metrics.json failures) | 481 |"


def test_bev_history_below_zero_names_the_option(tmp_path, capsys):
    from bevclassic.cli import main

    with pytest.raises(SystemExit) as e:
        main(["bev", str(tmp_path), "--id", "x", "--out", str(tmp_path / "b"), "--history", "-3"])
    # was: "segmenter[lidar].max_history: -3 is out of range", an option the user did not give, after the data
    assert e.value.code == 2
    assert "argument --history: expected a non-negative integer, got '-3'" in capsys.readouterr().err


def test_hypotheses_picture_draws_the_best_few_of_many(monkeypatch, tmp_path):
    import math

    from bevclassic import plots
    from bevclassic.dataset import Hypothesis, Prediction
    from bevclassic.geometry import Pose2D
    from bevclassic.metrics import SampleScore

    drawn = {}

    def keep(fig, path):
        drawn["fig"] = fig
        return path
    monkeypatch.setattr(plots, "_save", keep)
    truth = Pose2D(100.0, 200.0, 0.0)
    hyps = tuple(Hypothesis(Pose2D(100.0 + k, 200.0, 0.0), 0.5) for k in range(3000))  # another tool's line
    answer = Pose2D(160.0, 200.0, 0.0)
    score = SampleScore("s0", False, False, None, None, True, 60.0, 0.0, 1.0, 0.1, p_2m=0.95, pose_error_m=60.0,
                        truth=truth, hypotheses=hyps)
    pred = Prediction("s0", None, answer, p_2m=0.95, hypotheses=hyps)
    assert plots.hypotheses_picture(tmp_path / "h.png", [score], {"s0": pred}) is not None
    ax = drawn["fig"].axes[0]
    # was: 3000 arrows and labels (9 s for one sample); now the answer, the best ten and the truth
    assert len(ax.patches) == 1 + 10 + 1 + 1  # arrows + the 2 m circle
    assert "(+2990 more)" in ax.get_title()
    assert not math.isnan(ax.get_xlim()[0])


def test_eval_json_carries_the_remarks(two_samples, tmp_path, capsys):
    from bevclassic.cli import main

    samples = [json.loads(t) for t in (two_samples / "samples.jsonl").read_text().splitlines()]
    out = tmp_path / "r"
    out.mkdir()
    lines = [{"id": s["id"], "cell": [0, 0], "pose": s["pose"], "ok": True, "time_s": 0.5} for s in samples]
    (out / "predictions.jsonl").write_text("".join(json.dumps(t) + "\n" for t in lines))
    assert main(["eval", str(two_samples), "--out", str(out), "--json", "--no-plots", "-q"]) == 0
    cap = capsys.readouterr()
    report = json.loads(cap.out)
    # was: the remark on stderr only; a script reading stdout saw nothing of it
    assert len(report["notes"]) == 1 and report["notes"][0].startswith("2 line(s) of predictions.jsonl were there")
    assert report["notes"][0] in cap.err


def test_presets_takes_one_of_write_show_json(tmp_path, capsys):
    from bevclassic.cli import main

    with pytest.raises(SystemExit) as e:  # was: the mirror written, --show ignored without a word
        main(["presets", "--write", str(tmp_path / "m"), "--show", "fast"])
    assert e.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_backbone_weights_for_a_backbone_without_weights_is_refused(tmp_path, capsys):
    pytest.importorskip("torch")
    from bevclassic import registry
    from bevclassic.cli import main
    from bevclassic.learned.nets import CrossAttentionRetriever, ModelConfig, save_model
    from bevclassic.raster import CLASSES

    # was: trained (a pool model), the path read by nothing and not even checked
    assert main(["train-retriever", str(tmp_path / "unread"), "--out", str(tmp_path / "m.pt"), "--quiet",
                 "--backbone-weights", "/nonexistent.pth"]) == 2
    assert "--backbone-weights applies to --backbone dinov2 (this run's backbone: pool)" in capsys.readouterr().err
    model = tmp_path / "pool.pt"
    save_model(model, CrossAttentionRetriever(ModelConfig(backbone="pool", dim=32, heads=8), CLASSES))
    with pytest.raises(ConfigError) as e:  # was: localized, the option ignored
        registry.create("retriever", "learned", {"model": str(model), "backbone_weights": "/nonexistent.pth"})
    assert "retriever[learned].backbone_weights applies to a model of the dinov2 backbone" in str(e.value)
    assert "has the pool backbone" in str(e.value)
