"""Session 21: the frames a localization fused are the frames that could add evidence; the ECE's sampling
noise; a blank calibration; a picture on a full disk."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.raster import CLASSES, BEVRaster


def _localizer(frames: int):
    from bevclassic.localizer import Localizer, LocalizerConfig
    from bevclassic.presets import resolve

    return Localizer(LocalizerConfig.from_mapping(resolve("fast", {"frames": frames})[1]))


def _frame(seed: int, valid: np.ndarray | None = None) -> BEVRaster:
    frame = EgoFrame.square(100.0, 0.5)
    layers = (np.random.default_rng(seed).random((len(CLASSES), *frame.shape)) > 0.7).astype(np.float32)
    return BEVRaster(layers, CLASSES, frame, valid)


@pytest.mark.parametrize("rel, used", [(Pose2D(5.0, 0.0, 0.0), 2), (Pose2D(-99.0, 0.0, 0.0), 2),
                                       (Pose2D(-101.0, 0.0, 0.0), 1), (Pose2D(300.0, -40.0, 1.0), 1),
                                       (Pose2D(0.0, 0.0, np.pi / 4), 2)])
def test_a_history_frame_counts_only_where_it_can_overlap(rel, used):
    loc = _localizer(3)
    current, earlier = _frame(0), _frame(1)
    fused, n = loc.fuse_history(current, [(earlier, rel)])
    assert n == used
    if used == 1:  # nothing of the earlier frame reaches the current canvas: the current frame as it is
        assert fused is current
    else:
        assert not np.array_equal(fused.layers, current.layers)


def test_the_earlier_frames_observed_box_decides_not_its_canvas():
    # the earlier frame observed only its rear 10 m; placed 60 m behind, its canvas overlaps the current
    # one but what it observed does not
    loc = _localizer(2)
    valid = np.zeros(EgoFrame.square(100.0, 0.5).shape, bool)
    valid[180:, :] = True  # rows 180-199: ego x in (-50, -40] m
    earlier = _frame(1, valid)
    current = _frame(0)
    assert loc.fuse_history(current, [(earlier, Pose2D(-60.0, 0.0, 0.0))])[1] == 1
    assert loc.fuse_history(current, [(earlier, Pose2D(-5.0, 0.0, 0.0))])[1] == 2


@pytest.mark.parametrize("seen_rows", [slice(0, 0), slice(0, 20)])
def test_history_fills_what_the_current_frame_did_not_observe(seen_rows):
    # a dropout (nothing observed now) or a current frame that saw only its front 10 m: an earlier frame
    # 60 m behind covers the rest of the canvas, and fusion keeps it
    from bevclassic.segmentation.query import accumulate_frames

    loc = _localizer(2)
    shape = EgoFrame.square(100.0, 0.5).shape
    valid = np.zeros(shape, bool)
    valid[seen_rows] = True
    current, earlier = _frame(0, valid), _frame(1)
    rel = Pose2D(-60.0, 0.0, 0.0)
    fused, n = loc.fuse_history(current, [(earlier, rel)])
    assert n == 2
    assert fused.valid.sum() > valid.sum() + 4000
    np.testing.assert_array_equal(fused.layers, accumulate_frames(current, [(earlier, rel)]).layers)


@pytest.mark.parametrize("yaw, used", [(np.pi / 2, 2), (-np.pi / 2, 1)])
def test_the_earlier_frame_is_turned_the_way_fusion_turns_it(yaw, used):
    # the earlier frame observed only its front 10 m (ego x in [40, 50) m, rows 0-19); placed 45 m to the right
    # of the current ego (y = -45) and turned by yaw (counter-clockwise), its strip lies across the current ego
    # (+90 deg: facing left, y in [-5, 5]) or 40-50 m further right, off the canvas (-90 deg). A wrong sense of
    # rotation swaps them.
    loc = _localizer(2)
    shape = EgoFrame.square(100.0, 0.5).shape
    valid = np.zeros(shape, bool)
    valid[:20, :] = True
    earlier = _frame(1, valid)
    current = _frame(0)
    rel = Pose2D(0.0, -45.0, yaw)
    fused, n = loc.fuse_history(current, [(earlier, rel)])
    assert n == used
    from bevclassic.segmentation.query import accumulate_frames

    # what fusion itself does with the frame agrees: it adds evidence exactly when it is counted
    added = accumulate_frames(current, [(earlier, rel)])
    assert (not np.array_equal(added.layers, current.layers * current.valid)) == (used == 2)


def test_frames_counts_the_most_recent_history_only():
    loc = _localizer(2)  # one history frame: the most recent, even when it cannot overlap and an older one can
    current = _frame(0)
    history = [(_frame(1), Pose2D(-5.0, 0.0, 0.0)), (_frame(2), Pose2D(400.0, 0.0, 0.0))]
    assert loc.fuse_history(current, history)[1] == 1
    assert _localizer(1).fuse_history(current, history) == (current, 1)


def test_ece_if_calibrated_replays_the_ece_of_calibrated_outcomes():
    from bevclassic import metrics

    p = np.random.default_rng(1).random(120)
    sims = metrics.ece_if_calibrated(p, draws=300, seed=4)
    draws = np.random.default_rng(4).random((300, 120)) < p  # the same outcome draws, one ECE each
    np.testing.assert_allclose(sims, [metrics.ece(p, h) for h in draws], atol=1e-12)
    # certain probabilities have no sampling noise; no samples, no replays
    assert not metrics.ece_if_calibrated(np.array([0.0, 1.0, 1.0])).any()
    assert metrics.ece_if_calibrated(np.zeros(0)).size == 0


def test_ece_if_calibrated_tells_noise_from_miscalibration():
    from bevclassic import metrics

    rng = np.random.default_rng(2)
    p = rng.uniform(0.2, 0.8, 200)
    sims = metrics.ece_if_calibrated(p)
    calibrated = rng.random(200) < p
    over = rng.random(200) < p - 0.15  # every probability 0.15 too high
    assert metrics.ece(p, calibrated) < np.percentile(sims, 95)
    assert metrics.ece(p, over) > np.percentile(sims, 99)
    # more samples, less noise
    assert np.median(metrics.ece_if_calibrated(np.tile(p, 10))) < 0.5 * np.median(sims)


@pytest.fixture(scope="module")
def lidar_history_dataset(tmp_path_factory):
    from bevclassic.synth import write_dataset

    out = tmp_path_factory.mktemp("lidar3") / "d"
    write_dataset(out, seed=3, samples=1, level="noisy", frames=3, sensors=("lidar",), town_size_m=600.0)
    return out


@pytest.mark.parametrize("options, used", [({}, 3), ({"max_history": 1}, 2), ({"max_history": 0}, 1)])
def test_a_lidar_bev_counts_the_sweeps_it_accumulated(lidar_history_dataset, options, used):
    # the lidar segmenter accumulates the sample's sensors.lidar_history itself (up to max_history, whatever
    # `frames` says); frames_used said 1 for every such BEV, and eval that it was localized with fewer
    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer, LocalizerConfig
    from bevclassic.presets import resolve

    ds = Dataset(lidar_history_dataset)
    sample = ds.samples[0]
    assert len(sample.sensors["lidar_history"]) == 2
    cfg = resolve("lidar", {"segmenter": {"options": options}} if options else None)[1]
    result = Localizer(LocalizerConfig.from_mapping(cfg)).localize_sample(ds, sample)
    assert result.frames_used == used


def test_validate_warns_by_the_rule_the_localizer_counts_by(tmp_path):
    # a history frame 60 m behind that observed only its own rear 10 m: its canvas is within reach of the query
    # (validate's old rule, the rasters' half-diagonals, said nothing), but nothing it observed reaches the
    # query's canvas, so the localizer neither fuses nor counts it; validate now says so
    import json

    import cv2

    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=43, samples=1, frames=2, town_size_m=600.0)
    rec = json.loads((d / "samples.jsonl").read_text())
    hist = rec["history"][0]
    rel = dict(hist["rel_pose"])
    assert validate_dataset(d)[2]["warnings"] == []
    hist["rel_pose"] = {"x": -60.0, "y": 0.0, "yaw": 0.0}
    (d / "samples.jsonl").write_text(json.dumps(rec) + "\n")
    assert validate_dataset(d)[2]["warnings"] == []  # the whole earlier frame observed: it reaches
    valid_key = next(k for k in hist if k.endswith("valid"))
    mask_path = d / hist[valid_key]
    mask = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
    mask[: mask.shape[0] - 20] = 0  # observed: only the rear 10 m (the last 20 rows at 0.5 m/px)
    cv2.imwrite(str(mask_path), mask)
    w = validate_dataset(d)[2]["warnings"]
    assert len(w) == 1 and "history[0].rel_pose" in w[0] and "reaches the current query's canvas" in w[0]
    hist["rel_pose"] = rel
    (d / "samples.jsonl").write_text(json.dumps(rec) + "\n")
    assert validate_dataset(d)[2]["warnings"] == []


def test_a_blank_calibration_is_refused_naming_the_key():
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import resolve

    # `--set calibration=$TABLE` with TABLE unset: read as the path "." ("p_2m table not found: .")
    for blank in ("", "  "):
        with pytest.raises(ValueError, match="calibration: must be 'auto', 'none' or the path of a p_2m table"):
            LocalizerConfig.from_mapping(resolve("fast", {"calibration": blank})[1])


_SAVE_RGB = """
import resource, sys
import numpy as np
from bevclassic.viz import save_rgb

img = (np.random.default_rng(0).random((300, 300, 3)) * 255).astype(np.uint8)  # noise: a PNG of some 270 KB
save_rgb(sys.argv[1], img[:4, :4])
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
try:
    save_rgb(sys.argv[1], img)
except OSError as e:
    print("OSError", e)
"""


def test_a_picture_that_does_not_fit_is_an_error_naming_it_and_the_old_one_is_kept(tmp_path):
    # localize bundles, synth's town.png and eval's pictures go through viz.save_rgb, which said "could not
    # write ..." with no reason and could leave a torn PNG (probe21)
    import os
    import subprocess

    import cv2

    path = tmp_path / "pic.png"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run([sys.executable, "-c", _SAVE_RGB, str(path)], capture_output=True, text=True, env=env,
                          timeout=120)
    assert done.stdout.startswith("OSError [Errno 27] File too large") and str(path) in done.stdout, done.stderr
    assert cv2.imread(str(path)).shape == (4, 4, 3)  # the earlier picture, whole


# --- review21b ------------------------------------------------------------------------------------------------
def test_validate_names_a_history_frame_that_observed_nothing_by_its_mask(tmp_path):
    import json

    import cv2

    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=43, samples=1, frames=2, town_size_m=600.0)
    hist = json.loads((d / "samples.jsonl").read_text())["history"][0]
    mask_path = d / hist["query_valid"]
    cv2.imwrite(str(mask_path), np.zeros_like(cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)))
    # a drop-out frame: its 3.8 m odometry pose was blamed as "not a world pose"
    (w,) = validate_dataset(d)[2]["warnings"]
    assert "key 'history[0].query_valid': observed nothing" in w and "rel_pose" not in w


def test_a_plot_is_written_in_the_format_its_suffix_names(tmp_path):
    import matplotlib

    from bevclassic import plots

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for suffix, magic in ((".svg", b"<?xml"), (".png", b"\x89PNG"), (".pdf", b"%PDF")):
        fig = plt.figure()
        path = plots._save(fig, tmp_path / f"p{suffix}")
        assert path.read_bytes().startswith(magic), suffix  # an .svg held PNG bytes


def test_ece_if_calibrated_keeps_its_memory_bounded():
    import tracemalloc

    from bevclassic import metrics

    p = np.random.default_rng(3).random(200_000)
    tracemalloc.start()  # numpy reports its buffers to tracemalloc: the peak of this call alone
    try:
        sims = metrics.ece_if_calibrated(p, draws=50)
        peak_mb = tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()
    assert len(sims) == 50 and np.all(sims < 0.01)  # 200,000 calibrated samples: almost no noise
    assert peak_mb < 80  # drawn in blocks of ~32 MB (all 50 replays at once: 50 x 200,000 x 17 bytes, 162 MB)


def test_window_frame_refuses_text_and_bools_as_the_other_window_readers_do():
    from bevclassic.errors import InputError
    from bevclassic.vector.rasterize import window_frame

    assert window_frame([0, 0, 100, 50], 0.5).bounds == (0.0, 0.0, 100.0, 50.0)
    for bad in ("1289", [0, 0, True, 10]):  # "1289" was read as the bounds (1, 2, 8, 9)
        with pytest.raises(InputError, match="window must be 4 finite numbers"):
            window_frame(bad, 0.5)


@pytest.mark.parametrize("label", ["ours\u00a0v2", "run \u2009 b", "dev \U0001F469\u200d\U0001F4BB"])
def test_evaluate_takes_a_label_with_spaces_and_emoji_of_other_kinds(tmp_path, label):
    import bevclassic as bc
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=2, samples=1, town_size_m=600.0)
    run = bc.evaluate(d, tmp_path / "r", label=label, plots=False)
    assert label in (tmp_path / "r" / "report.md").read_text(encoding="utf-8") and run.metrics


def test_write_mirror_names_its_argument_not_the_cli_flag(tmp_path):
    from bevclassic.errors import InputError
    from bevclassic.presets import write_mirror

    (tmp_path / "f").write_text("x")
    with pytest.raises((InputError, ValueError)) as e:
        write_mirror(tmp_path / "f")
    assert "--write" not in str(e.value) and "folder" in str(e.value)


def test_a_fifo_where_samples_jsonl_goes_is_said_to_be_one(tmp_path):
    import os

    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=2, samples=1, town_size_m=600.0)
    (d / "samples.jsonl").unlink()
    os.mkfifo(d / "samples.jsonl")
    _, errors, _ = validate_dataset(d)  # was "samples.jsonl: file not found", of a path that is there
    assert any("is not a regular file (a FIFO or a device)" in e for e in errors), errors


def test_validate_json_keeps_its_report_shape_for_an_empty_path(capsys):
    import json

    from bevclassic.cli import main

    # a script reading report["valid"] got {"error": ..., "exit_code": 2} (review21b)
    assert main(["validate", "", "--json"]) == 2
    report = json.loads(capsys.readouterr().out)
    assert report["valid"] is False and report["exit_code"] == 2 and "empty path" in report["errors"][0]
