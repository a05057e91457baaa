"""Session 21's probe (eval/results/probe21_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file and key, or the right result)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from bevclassic.errors import ConfigError, InputError

#: the largest double, the "no answer" sentinel of many C and C++ tools
DBL_MAX = sys.float_info.max


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from bevclassic.synth import write_dataset

    d = tmp_path_factory.mktemp("small") / "d"
    write_dataset(d, seed=21, samples=3)
    return d


def _truth_lines(dataset: Path) -> list[dict]:
    """Prediction lines of another tool that found every sample exactly, sure of each."""
    lines = []
    for raw in (dataset / "samples.jsonl").read_text().splitlines():
        s = json.loads(raw)
        lines.append({"id": s["id"], "pose": dict(s["pose"]), "ok": True, "p_2m": 1.0})
    return lines


def _write_lines(path: Path, lines: list[dict]) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "predictions.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))


# --- plots and tables: another tool's pose at DBL_MAX ------------------------------------------------
def test_a_pose_at_dbl_max_is_scored_plotted_and_printed_in_a_few_digits(small_dataset, tmp_path):
    import bevclassic as bc

    lines = _truth_lines(small_dataset)
    for line in lines[:2]:  # a tool writing "not found" as the largest double, sure of it
        line["pose"] = {"x": DBL_MAX, "y": 0.0, "yaw": 0.0}
    out = tmp_path / "r"
    _write_lines(out, lines)
    # robustness.png's axis limit was 1.5 x 1.15 x 1.8e308 = inf: "Axis limits cannot be NaN or Inf"
    # after the run had been scored; hypotheses.png's span likewise
    run = bc.evaluate(small_dataset, out)
    for name in ("robustness.png", "hypotheses.png", "error_cdf.png", "report.md"):
        assert (out / name).stat().st_size > 0, name
    med = run.metrics["splits"]["overall"]["median_error_m"]
    assert med > 1e308
    # the median was printed as its 309 digits in report.md, the CLI's table and eval-compare's
    report = (out / "report.md").read_text()
    assert "Median position error over localized samples: 1.8e+308 m;" in report
    from bevclassic.evaluation import run_summary
    from bevclassic.report import compare_table, load_run

    assert ("median error", "1.8e+308 m") in run_summary(run.metrics)
    assert "| 1.8e+308 m |" in compare_table([("r", *load_run(out))])
    assert max(len(line) for line in report.splitlines()) < 400


# --- a full disk (a file-size limit): the error names the file, nothing written is lost -----------------
def _limited_run(args: list[str], limit_bytes: int):
    import os
    import resource
    import subprocess

    def limit():  # Python ignores SIGXFSZ: a write past the limit raises EFBIG ("File too large")
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    return subprocess.run([sys.executable, "-m", "bevclassic", *args], capture_output=True, text=True,
                          preexec_fn=limit, env=env, timeout=300)


def test_a_full_disk_names_the_file_a_rewrite_could_not_write_and_keeps_the_old_one(small_dataset, tmp_path):
    import bevclassic as bc

    out = tmp_path / "r"
    bc.evaluate(small_dataset, out, plots=False)
    before = {name: (out / name).read_bytes() for name in ("config.json", "metrics.json")}
    assert min(len(b) for b in before.values()) > 4096
    # the resume rewrites config.json (then metrics.json): "bevclassic eval: error: File too large", no file named
    done = _limited_run(["eval", str(small_dataset), "--out", str(out), "--no-plots", "-q"], 4096)
    assert done.returncode == 1
    assert f"File too large (the file there, if any, is unchanged): {out / 'config.json'}" in done.stderr
    assert {name: (out / name).read_bytes() for name in before} == before
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]


def test_a_full_disk_names_the_picture_and_the_index_file(small_dataset, tmp_path):
    out = tmp_path / "r"
    done = _limited_run(["eval", str(small_dataset), "--out", str(out), "-q"], 30 * 1024)  # config.json fits
    assert done.returncode == 1
    # a plot past the limit: "File too large" alone, and (savefig writing in place) a torn PNG could stay
    assert "File too large (the file there, if any, is unchanged): " in done.stderr
    named = Path(done.stderr.strip().rsplit(": ", 1)[-1])
    assert named.parent == out and named.suffix == ".png" and not named.exists()
    assert len((out / "predictions.jsonl").read_text().splitlines()) == 3
    done = _limited_run(["index", str(small_dataset / "maps" / "town.png"), "--out", str(tmp_path / "i.npz")],
                        1 << 20)
    assert done.returncode == 1
    assert f"File too large (nothing written): {tmp_path / 'i.npz'}" in done.stderr
    assert not list(tmp_path.glob("i.npz*"))


_WRITE_QUERY = """
import resource, sys
import numpy as np
from bevclassic.dataset import DatasetWriter
from bevclassic.geometry import EgoFrame
from bevclassic.raster import CLASSES, BEVRaster

w = DatasetWriter(sys.argv[1], grid_cells=10)
valid = np.random.default_rng(0).random((200, 200)) < 0.5  # noise: a PNG of some 5 KB, the query's 100 bytes
query = BEVRaster(np.zeros((len(CLASSES), 200, 200), np.float32), CLASSES, EgoFrame((200, 200), 0.5), valid)
resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))
try:
    print(w.write_query("q", query))
except OSError as e:
    print("OSError", e)
"""


def test_a_dataset_s_validity_mask_that_does_not_fit_is_an_error_naming_it(tmp_path):
    import os
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run([sys.executable, "-c", _WRITE_QUERY, str(tmp_path / "d")], capture_output=True,
                          text=True, env=env, timeout=120)
    # cv2.imwrite's False was not looked at: ('queries/q.png', 'queries/q_valid.png') returned, the mask torn
    assert done.stdout.strip() == (f"OSError [Errno 27] File too large (the file there, if any, is unchanged): "
                                   f"'{tmp_path / 'd' / 'queries' / 'q_valid.png'}'"), done.stderr
    assert sorted(p.name for p in (tmp_path / "d" / "queries").iterdir()) == ["q.png"]


# --- environment variables ----------------------------------------------------------------------------
@pytest.mark.parametrize("value, expected", [
    ("~/bevcache", "HOME/bevcache"),  # quoted in a shell profile: a folder named "~" in the working folder
    ("  ", "DATASET/.cache/index"),    # a folder named by two spaces
    ("", "DATASET/.cache/index"),
    (" /srv/cache ", "/srv/cache"),
])
def test_the_index_cache_variable_is_read_as_a_shell_user_means_it(monkeypatch, tmp_path, value, expected):
    from bevclassic.mapindex import cache_dir

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("BEVCLASSIC_INDEX_CACHE", value)
    want = expected.replace("HOME", str(tmp_path / "home")).replace("DATASET", str(tmp_path / "d"))
    assert cache_dir(tmp_path / "d") == Path(want)


# --- the Python API: a window, bounds or class list given as a string -----------------------------------
@pytest.fixture(scope="module")
def demo_arrays():
    import cv2

    import bevclassic as bc

    root = Path(__file__).resolve().parents[1] / "maps"
    bits = cv2.imread(str(root / "demo_town.png"), cv2.IMREAD_UNCHANGED)
    bounds = json.loads((root / "demo_town.json").read_text())["bounds"]
    town = bc.as_map(bits, resolution=0.5, bounds=bounds)
    return bits, bounds, bc.render_query(town, bc.Pose2D(354.0, 411.0, -1.7)).to_bitmask()


@pytest.mark.parametrize("kwargs, message", [
    # "could not convert string to float: ','"
    ({"window": "50,50,550,550"},
     "window must be 4 finite numbers (x_min, y_min, x_max, y_max), got '50,50,550,550'"),
    # read as (1, 2, 5, 5): searched a 3 m x 3 m window
    ({"window": "1255"}, "window must be 4 finite numbers (x_min, y_min, x_max, y_max), got '1255'"),
    ({"window": 500}, "window must be 4 finite numbers (x_min, y_min, x_max, y_max), got 500"),
    ({"window": (50, 50, True, 550)}, "window must be 4 finite numbers (x_min, y_min, x_max, y_max), got "
                                      "(50, 50, True, 550)"),
    ({"bounds": "0 0 600 600"}, "bounds must be 4 finite numbers (x_min, y_min, x_max, y_max), got '0 0 600 600'"),
    # "duplicate class names in ('d', 'r', 'i', 'v', ...)"; "walk" would have been four classes
    ({"classes": "drivable_area"},
     "classes must be a sequence of class names, got the string 'drivable_area'; one class is ('drivable_area',)"),
])
def test_localize_refuses_a_string_where_numbers_or_names_go(demo_arrays, kwargs, message):
    import bevclassic as bc

    bits, bounds, query = demo_arrays
    args = {"resolution": 0.5, "bounds": bounds, "window": (50, 50, 550, 550), **kwargs}
    with pytest.raises(ValueError) as e:
        bc.localize(query, bits, **args)
    assert str(e.value) == message


def test_a_window_as_a_numpy_array_still_localizes(demo_arrays):
    import bevclassic as bc

    bits, bounds, query = demo_arrays
    r = bc.localize(query, bits, resolution=0.5, bounds=np.asarray(bounds), window=np.array([50, 50, 550, 550]))
    assert r.ok and r.pose.distance(bc.Pose2D(354.0, 411.0, -1.7)) < 0.5


def test_a_validity_mask_with_nan_is_refused_not_read_as_observed(demo_arrays):
    import bevclassic as bc

    bits, bounds, query = demo_arrays
    seen = np.ones(query.shape)
    seen[:, :100] = np.nan  # "not observed" in a float raster; bool(nan) is True: counted as ground seen empty
    with pytest.raises(ValueError, match=r"^valid mask holds NaN or inf; it is True where the ground was observed"):
        bc.localize(query, bits, resolution=0.5, bounds=bounds, window=(50, 50, 550, 550), query_valid=seen)
    r = bc.localize(query, bits, resolution=0.5, bounds=bounds, window=(50, 50, 550, 550),
                    query_valid=np.isfinite(seen))
    assert bc.as_query(query, valid=np.isfinite(seen)).valid[:, :100].sum() == 0 and r.ok


@pytest.mark.parametrize("label", ["mine\nv2", "tab\there", "   ", 5])
def test_evaluate_refuses_a_label_that_is_not_one_printable_line(small_dataset, tmp_path, label):
    import bevclassic as bc

    # "mine\nv2" split report.md's title ("# Evaluation: preset `mine" then "v2`") and eval-compare's row
    with pytest.raises(ConfigError) as e:
        bc.evaluate(small_dataset, tmp_path / "r", label=label, plots=False)
    assert str(e.value) == f"label must be a name on one line (no control characters), got {label!r}"
    assert not (tmp_path / "r").exists()


def test_evaluate_takes_a_label_with_spaces_and_unicode(small_dataset, tmp_path):
    import bevclassic as bc

    bc.evaluate(small_dataset, tmp_path / "r", label="ours v2 (β)", plots=False, limit=1)
    assert (tmp_path / "r" / "report.md").read_text().splitlines()[0] == "# Evaluation: preset `ours v2 (β)`"


# --- dataset.json: classes under other names ------------------------------------------------------------
def _with_classes(src: Path, dst: Path, classes: list[str]) -> Path:
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".cache"))
    header = json.loads((dst / "dataset.json").read_text())
    (dst / "dataset.json").write_text(json.dumps({**header, "classes": classes}))
    return dst


def test_classes_no_retriever_reads_are_warned_of_by_validate_and_eval(small_dataset, tmp_path):
    import bevclassic as bc
    from bevclassic.dataset import validate_dataset

    # another tool's names for the six classes: "valid", then every sample declined "query has no structure"
    d = _with_classes(small_dataset, tmp_path / "d", ["road", "xing", "sidewalk", "stopline", "parking", "lane"])
    _, errors, summary = validate_dataset(d)
    assert errors == []
    expected = (f"{d / 'dataset.json'}, key 'classes': none of the classes 'road', 'xing', 'sidewalk', 'stopline', "
                "'parking', 'lane' is one bevclassic's retrievers read (drivable_area, ped_crossing, walkway, "
                "stop_line, carpark_area, divider): the presets but `learned` (whose model reads the classes it was "
                "trained on) decline every sample ('query has no structure'); rename them in dataset.json if they "
                "are those under other names")
    assert summary["warnings"] == [expected]
    run = bc.evaluate(d, tmp_path / "r", plots=False, limit=1)
    assert run.notes[0] == expected and run.metrics["splits"]["overall"]["n_ok"] == 0
    one = _with_classes(small_dataset, tmp_path / "d1", list(bc.CLASSES[:5]) + ["lane_line"])
    assert validate_dataset(one)[2]["warnings"] == [
        f"{one / 'dataset.json'}, key 'classes': 'lane_line' is not among the classes bevclassic's retrievers read "
        "(drivable_area, ped_crossing, walkway, stop_line, carpark_area, divider): they ignore its layer; rename it "
        "in dataset.json if it is one of those under another name"]
    assert validate_dataset(small_dataset)[2]["warnings"] == []


# --- a folder where a dataset's file goes --------------------------------------------------------------
@pytest.mark.parametrize("rel, message", [
    ("samples.jsonl", "{d}/samples.jsonl: is a folder, not a file"),
    ("dataset.json", "{d}/dataset.json: is a folder, not a dataset header (every dataset needs one)"),
    ("maps/town.png", "{d}/samples.jsonl:1, key 'map': is a folder, not a map raster: {d}/maps/town.png"),
    ("maps/town.json", "{d}/samples.jsonl:1, key 'map': is a folder, not a georeference sidecar: {d}/maps/town.json"),
])
def test_a_folder_where_a_dataset_file_goes_is_said_to_be_one(small_dataset, tmp_path, rel, message):
    import shutil

    from bevclassic.dataset import validate_dataset

    d = tmp_path / "d"
    shutil.copytree(small_dataset, d, ignore=shutil.ignore_patterns(".cache"))
    (d / rel).unlink()
    (d / rel).mkdir()  # an unzip or a copy gone wrong: each was "... not found", of a path that is there
    _, errors, _ = validate_dataset(d)
    assert errors and errors[0].startswith(message.format(d=d))


def test_a_fifo_named_config_json_in_the_run_folder_is_refused_not_waited_on(small_dataset, tmp_path):
    import os

    import bevclassic as bc

    import threading

    out = tmp_path / "r"
    out.mkdir()
    os.mkfifo(out / "config.json")
    raised = []

    def run():
        try:
            bc.evaluate(small_dataset, out, plots=False)
        except InputError as e:
            raised.append(str(e))
    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(30)
    if worker.is_alive():  # the run-folder check opened it to read it, and waited for a writer for ever
        os.close(os.open(out / "config.json", os.O_WRONLY | os.O_NONBLOCK))  # let it go
        pytest.fail("evaluate waited on the FIFO")
    assert raised and raised[0].startswith(f"{out}: folder is not empty and is not a bevclassic run folder")


@pytest.mark.parametrize("resolution, bounds, message", [
    # "layers shape (1200, 1200) != frame shape (6000000...0, 6000000...0)": two 303-digit numbers
    (1e-300, None, "layers are 1200 x 1200 px, but bounds (0.0, 0.0, 600.0, 600.0) at 1e-300 m/px make "
                   "6e+302 x 6e+302 px (they fit those bounds at 0.5 m/px)"),
    (0.5, [0, 0, 100, 100], "layers are 1200 x 1200 px, but bounds (0.0, 0.0, 100.0, 100.0) at 0.5 m/px make "
                            "200 x 200 px (they fit those bounds at 0.0833333 m/px)"),
    (0.5, [0, 0, 600, 300], "layers are 1200 x 1200 px, but bounds (0.0, 0.0, 600.0, 300.0) at 0.5 m/px make "
                            "600 x 1200 px"),
])
def test_a_map_array_of_the_wrong_size_says_the_sizes_and_the_resolution_that_fits(demo_arrays, resolution, bounds,
                                                                                   message):
    import bevclassic as bc

    bits, demo_bounds, _ = demo_arrays
    with pytest.raises(ValueError) as e:
        bc.as_map(bits, resolution=resolution, bounds=bounds or demo_bounds)
    assert str(e.value) == message


@pytest.mark.parametrize("convert, message", [
    (lambda q: q.tolist(), "query: a 2-D array must be a uint8 bitmask (bit i = class i), got a list (read as int64); "
                           "its values are 0-255: np.asarray(a, np.uint8) if they are bitmasks"),
    (lambda q: q.astype(np.int32), "query: a 2-D array must be a uint8 bitmask (bit i = class i), got int32; its "
                                   "values are 0-255: np.asarray(a, np.uint8) if they are bitmasks"),
    # a 16-bit PNG scales the bitmask: no conversion is offered
    (lambda q: q.astype(np.uint16) * 257, "query: a 2-D array must be a uint8 bitmask (bit i = class i), got uint16"),
])
def test_a_bitmask_of_another_integer_type_says_what_it_was(demo_arrays, convert, message):
    import bevclassic as bc

    bits, bounds, query = demo_arrays
    with pytest.raises(ValueError) as e:  # a list: "got int64", a type the caller never wrote
        bc.localize(convert(query), bits, resolution=0.5, bounds=bounds, window=(50, 50, 550, 550))
    assert str(e.value) == message


# --- concurrency: run.lock removed while the run goes on ----------------------------------------------
def test_a_run_whose_lock_file_is_removed_stops_before_a_second_run_can_write_beside_it(small_dataset, tmp_path):
    import bevclassic as bc
    from bevclassic._io import FolderLockedError

    out = tmp_path / "r"

    def remove_lock(pred):  # `rm r/run.lock`, as other tools' stale locks are cleared, while the run goes on
        (out / "run.lock").unlink(missing_ok=True)
    # it went on: a second eval then locked a new run.lock, both appended, and every read of the folder's
    # predictions failed on the ids written twice ("duplicate id ...: two runs wrote into one folder?")
    with pytest.raises(FolderLockedError) as e:
        bc.evaluate(small_dataset, out, plots=False, on_result=remove_lock)
    assert str(e.value).startswith(f"{out / 'run.lock'} was removed or replaced while this run held it: stopped so "
                                   "that two runs do not write into one folder")
    assert len((out / "predictions.jsonl").read_text().splitlines()) == 1
    run = bc.evaluate(small_dataset, out, plots=False)  # the next run resumes the folder
    assert (run.new, run.skipped) == (2, 1)


@pytest.mark.parametrize("kwargs", [{"query_resolution": "0.5"}, {"resolution": "0.5"}, {"query_resolution": True}])
def test_a_resolution_given_as_text_or_a_bool_is_refused(demo_arrays, kwargs):
    import bevclassic as bc

    bits, bounds, query = demo_arrays
    args = {"resolution": 0.5, "bounds": bounds, "window": (50, 50, 550, 550), **kwargs}
    with pytest.raises(ValueError) as e:  # float("0.5") took the text, unlike every number of the format
        bc.localize(query, bits, **args)
    name, value = next(iter(kwargs.items()))  # named as the call names it (probe25: the query's was "resolution")
    hint = " (metres per query pixel)" if name == "query_resolution" else ""
    assert str(e.value) == f"{name} must be a positive finite number{hint}, got {value!r}"


def test_a_resolution_of_a_numpy_type_still_localizes(demo_arrays):
    import bevclassic as bc

    bits, bounds, query = demo_arrays
    r = bc.localize(query, bits, resolution=np.float32(0.5), bounds=bounds, window=(50, 50, 550, 550),
                    query_resolution=np.float64(0.5))
    assert r.ok and r.pose.distance(bc.Pose2D(354.0, 411.0, -1.7)) < 0.5


# --- an empty path: a script's unset variable ----------------------------------------------------------
@pytest.mark.parametrize("argv, name", [
    (["eval", "DATASET", "--out", ""], "--out"),          # wrote a run into the working folder
    (["eval", "DATASET", "--out", "OUT", "--preset", ""], "--preset"),  # ran the default preset
    (["validate", " "], "dataset"),                       # validated the working folder
    (["index", "DATASET", "--out", ""], "--out"),         # taken as not given: the dataset's own cache
    (["presets", "--write", ""], "--write"),              # taken as not given: the list printed
    (["eval-compare", "OUT", ""], "runs"),                # "metrics.json: not an eval run folder"
])
def test_an_empty_path_argument_is_a_usage_error(small_dataset, tmp_path, monkeypatch, capsys, argv, name):
    from bevclassic.cli import main

    monkeypatch.chdir(tmp_path)
    argv = [str(small_dataset) if a == "DATASET" else str(tmp_path / "r") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    assert capsys.readouterr().err.endswith(f"error: argument {name}: an empty path (an unset variable in a "
                                            "script?)\n")
    assert list(tmp_path.iterdir()) == []


def test_the_api_refuses_an_empty_path_too(small_dataset, tmp_path, monkeypatch):
    import bevclassic as bc

    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match=r"^out: an empty path \(an unset variable in a script\?\)$"):
        bc.evaluate(small_dataset, "")
    with pytest.raises(InputError, match=r"^dataset: an empty path"):
        bc.Dataset("")
    assert list(tmp_path.iterdir()) == []


def test_presets_write_to_a_file_says_it_is_one(tmp_path, capsys):
    from bevclassic.cli import main

    notes = tmp_path / "notes.txt"
    notes.write_text("mine\n")
    assert main(["presets", "--write", str(notes)]) == 1  # was "File exists: notes.txt"
    err = capsys.readouterr().err
    assert err == f"bevclassic presets: error: {notes}: --write must be a folder, but this is a file\n"
    assert notes.read_text() == "mine\n"
    assert main(["presets", "--write", str(tmp_path / "pw")]) == 0
    assert json.loads((tmp_path / "pw" / "fast.json").read_text())["retriever"]["name"] == "pyramid"
    assert not list((tmp_path / "pw").glob(".*"))  # written whole: no temp file left


_WRITE_REPORT = """
import json, resource, sys
from pathlib import Path
from bevclassic.report import write_report

out = Path(sys.argv[1])
metrics = json.loads((out / "metrics.json").read_text())
config = json.loads((out / "config.json").read_text())["localizer"]
resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024))
try:
    write_report(out / "report.md", metrics, config=config, label="fast", dataset=sys.argv[2])
except OSError as e:
    print("OSError", e)
"""


def test_a_report_that_does_not_fit_names_itself_and_keeps_the_old_one(small_dataset, tmp_path):
    import os
    import subprocess

    import bevclassic as bc

    out = tmp_path / "r"
    bc.evaluate(small_dataset, out, plots=False)
    before = (out / "report.md").read_text()
    assert len(before) > 1024
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run([sys.executable, "-c", _WRITE_REPORT, str(out), str(small_dataset)], capture_output=True,
                          text=True, env=env, timeout=120)
    # was "OSError [Errno 27] File too large" and report.md cut at 1024 bytes
    assert done.stdout.strip() == (f"OSError [Errno 27] File too large (the file there, if any, is unchanged): "
                                   f"'{out / 'report.md'}'"), done.stderr
    assert (out / "report.md").read_text() == before


def test_a_builder_s_record_that_does_not_fit_names_itself(tmp_path):
    geojson = Path(__file__).resolve().parents[1] / "maps" / "demo_town.geojson"
    out = tmp_path / "d"
    # dataset.json (200 bytes) fits, from_map.json (about 400) does not: "File too large", a record cut at 300 bytes
    done = _limited_run(["dataset", "from-map", str(geojson), "--samples", "1", "--out", str(out)], 300)
    assert done.returncode == 1
    assert f"File too large (the file there, if any, is unchanged): {out / 'from_map.json'}" in done.stderr
    assert not (out / "from_map.json").exists()


@pytest.mark.parametrize("method", ["load_query", "load_window", "grid", "window_bounds", "digest", "load_history"])
def test_a_dataset_method_given_a_sample_id_says_how_to_get_the_sample(small_dataset, method):
    import bevclassic as bc

    ds = bc.Dataset(small_dataset)
    sid = ds.samples[0].id
    with pytest.raises(TypeError) as e:  # "'str' object has no attribute 'query'"
        getattr(ds, method)(sid)
    assert str(e.value) == f"expected a Sample (ds[{sid!r}] is that sample), got str {sid!r}"
    assert getattr(ds, method)(ds[sid]) is not None


def test_evaluate_given_a_preset_file_path_says_how_to_read_it(small_dataset, tmp_path):
    import bevclassic as bc
    from bevclassic.presets import resolve

    preset = Path(__file__).resolve().parents[1] / "eval" / "presets" / "fast.json"
    with pytest.raises(ConfigError) as e:  # "localizer: expected a mapping of options, got PosixPath('...')"
        bc.evaluate(small_dataset, tmp_path / "r", preset, plots=False)
    assert str(e.value) == (f"config must be a mapping of localizer options, got the path {str(preset)!r}; a preset "
                            f"file is bevclassic.presets.resolve({str(preset)!r})[1]")
    assert bc.evaluate(small_dataset, tmp_path / "r", resolve(str(preset))[1], plots=False, limit=1).new == 1


def test_evaluate_refuses_a_limit_of_zero_as_the_cli_does(small_dataset, tmp_path):
    import bevclassic as bc

    # a run of no sample: a report of dashes, no word (the CLI's --limit 0 was refused already)
    with pytest.raises(ConfigError) as e:
        bc.evaluate(small_dataset, tmp_path / "r", limit=0, plots=False)
    assert str(e.value) == "limit must be a whole number >= 1 (or None: every sample), got 0"
    assert not (tmp_path / "r").exists()


def test_a_bundle_folder_whose_marker_is_a_folder_says_so(small_dataset, tmp_path, capsys):
    from bevclassic.cli import main

    out = tmp_path / "b"
    (out / "bundle.json").mkdir(parents=True)  # was "(no bundle.json; it holds bundle.json)"
    assert main(["localize", str(small_dataset), "--id", "synth21_00000", "--out", str(out), "-q"]) == 1
    assert (f"{out}: folder is not empty and is not a localize bundle (bundle.json is not a file; it holds "
            "bundle.json)") in capsys.readouterr().err
