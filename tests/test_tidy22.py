"""Session 22's tidy-up (eval/results/tidy22_notes.md): defects earlier sessions found and left (probe12-21 and
tidy21 notes), each test asserting what a user now sees."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from bevclassic.synth import write_dataset

    d = tmp_path_factory.mktemp("small") / "d"
    write_dataset(d, seed=22, samples=3)
    return d


# --- a run's completion: metrics.json last, and of this call ---------------------------------------------
def test_a_run_stopped_while_its_plots_are_drawn_is_unfinished_until_the_same_eval_finishes_it(
        small_dataset, tmp_path, monkeypatch):
    """probe21: a SIGTERM while the plots were drawn left metrics.json without report.md, and eval-compare read
    the folder as a finished run. metrics.json is now written last; the next eval writes the report."""
    import bevclassic as bc
    import bevclassic.plots
    from bevclassic.errors import InputError
    from bevclassic.report import load_run

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt  # what the CLI's SIGTERM handler raises, mid-way through the plots

    out = tmp_path / "r"
    with monkeypatch.context() as m:
        m.setattr(bevclassic.plots, "write_plots", stopped)
        with pytest.raises(KeyboardInterrupt):
            bc.evaluate(small_dataset, out)
    assert not (out / "report.md").exists()
    with pytest.raises(InputError, match="run the same eval command again"):
        load_run(out)
    run = bc.evaluate(small_dataset, out)
    assert run.new == 0 and (out / "report.md").is_file() and (out / "error_cdf.png").is_file()
    metrics, record = load_run(out)
    assert metrics["call"] == record["call"]["id"] and metrics["splits"]["overall"]["n"] == 3


def test_a_call_stopped_mid_way_is_not_read_as_the_earlier_calls_finished_run(small_dataset, tmp_path,
                                                                               monkeypatch):
    """probe16: a call stopped mid-way kept the earlier call's metrics.json (n 2) beside its own config.json
    (limit None), and eval-compare showed n 2 as this run's."""
    import bevclassic as bc
    import bevclassic.evaluation as E
    from bevclassic.errors import InputError
    from bevclassic.report import load_run

    out = tmp_path / "r"
    bc.evaluate(small_dataset, out, limit=2, plots=False)
    assert load_run(out)[0]["splits"]["overall"]["n"] == 2

    def stopped(sample_id, state=None):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(E, "_localize_one", stopped)
        with pytest.raises(KeyboardInterrupt):
            bc.evaluate(small_dataset, out, plots=False)
    with pytest.raises(InputError, match=r"unfinished: the eval started at .* stopped before it wrote its "
                                         r"metrics.json \(the metrics.json and report.md there, if any, are an "
                                         r"earlier call's\)"):
        load_run(out)
    bc.evaluate(small_dataset, out, plots=False)
    assert load_run(out)[0]["splits"]["overall"]["n"] == 3


# --- a learned model of other classes: refused before any work; the unread-classes note by the stage --------
def _with_classes(src: Path, dst: Path, names) -> Path:
    import shutil

    shutil.copytree(src, dst)
    head = json.loads((dst / "dataset.json").read_text())
    head["classes"] = [names.get(c, c) for c in head["classes"]]
    (dst / "dataset.json").write_text(json.dumps(head))
    return dst


def _model(path: Path, classes) -> Path:
    from bevclassic.learned.nets import CrossAttentionRetriever, ModelConfig, save_model

    save_model(path, CrossAttentionRetriever(ModelConfig(backbone="pool", cells=10, dim=32, heads=8), tuple(classes)))
    return path


def test_a_learned_model_of_other_classes_stops_eval_and_validate_before_any_work(small_dataset, tmp_path, capsys):
    """tidy21: `learned.data.classes_problem` refused each sample as an error row (exit 1 after localizing
    nothing, a run folder of error rows), and validate --preset said nothing. Now it is eval's preflight."""
    pytest.importorskip("torch")
    from bevclassic.cli import main
    from bevclassic.raster import CLASSES

    model = _model(tmp_path / "m.pt", ["lane_line" if c == "divider" else c for c in CLASSES])
    argv = ["--preset", "learned", "--set", f"retriever.options.model={model}"]
    out = tmp_path / "r"
    assert main(["eval", str(small_dataset), "--out", str(out), "-q", "--no-plots", *argv]) == 1
    said = (f"{small_dataset / 'dataset.json'}, key 'classes': retriever 'learned': the model {model} was trained on "
            f"classes drivable_area, ped_crossing, walkway, stop_line, carpark_area, lane_line; the data has no "
            f"'lane_line' (its classes: drivable_area, ped_crossing, walkway, stop_line, carpark_area, divider; the "
            f"model does not read 'divider'): train a model on this data's classes")
    err = capsys.readouterr().err
    assert f"{said}; nothing was localized" in err and not out.exists()
    assert main(["validate", str(small_dataset), *argv]) == 1
    assert f"{said}; eval with this config would localize nothing" in capsys.readouterr().err


def test_the_unread_classes_note_is_left_out_for_a_retriever_that_reads_its_models_classes(small_dataset, tmp_path):
    """review21b: the note ("the presets but `learned` decline every sample; rename them") was left out by the
    retriever's name "learned": the same retriever registered under another name was told to rename classes its
    model reads. The pyramid retriever is still told."""
    pytest.importorskip("torch")
    import bevclassic as bc
    from bevclassic import registry
    from bevclassic.config import parse_overrides
    from bevclassic.learned.retriever import LearnedRetriever
    from bevclassic.presets import resolve

    names = {"drivable_area": "road", "ped_crossing": "xing", "walkway": "sidewalk", "stop_line": "stop",
             "carpark_area": "parking", "divider": "lane"}
    other = _with_classes(small_dataset, tmp_path / "other", names)
    model = _model(tmp_path / "m.pt", names.values())
    registry.register("retriever", "tidy22_learned")(type("Mine", (LearnedRetriever,), {}))
    try:
        _, cfg = resolve("learned", parse_overrides([f"retriever.options.model={model}",
                                                     "retriever.name=tidy22_learned"]))
        run = bc.evaluate(other, tmp_path / "r", cfg, limit=1, plots=False)
    finally:
        registry._registry["retriever"].pop("tidy22_learned")
    assert run.errors == 0 and not [n for n in run.notes if "rename them in dataset.json" in n], run.notes
    plain = bc.evaluate(other, tmp_path / "p", bc.preset("fast"), limit=1, plots=False)
    assert [n for n in plain.notes if "rename them in dataset.json" in n]


# --- the CLI's empty-path check: an argparse type of each path argument, no list kept beside the parser -------
def test_a_path_argument_declared_with_the_cli_path_type_refuses_an_empty_path(monkeypatch, capsys):
    """review21b: the check walked argparse's private `_actions` and kept its own list of path arguments'
    names, so a new command's path argument was not checked. Any argument of `type=cli.path` is, by that."""
    import importlib.machinery
    import sys
    import types

    import bevclassic.cli as cli

    mod = types.ModuleType("tidy22_command")
    mod.__spec__ = importlib.machinery.ModuleSpec("tidy22_command", None)
    mod.add_arguments = lambda p: p.add_argument("--table", type=cli.path, required=True)
    mod.run = lambda args: 0
    monkeypatch.setitem(sys.modules, "tidy22_command", mod)
    monkeypatch.setitem(cli.SUBCOMMANDS, "tidy22", ("tidy22_command", "a command of this test"))
    assert cli.main(["tidy22", "--table", "t.md"]) == 0
    assert cli.main(["tidy22", "--table", " "]) == 2
    assert capsys.readouterr().err == ("bevclassic tidy22: error: argument --table: an empty path (an unset "
                                       "variable in a script?)\n")
    assert cli.main(["tidy22", "--table", "", "--json"]) == 2
    out = capsys.readouterr().out
    assert json.loads(out) == {"error": "argument --table: an empty path (an unset variable in a script?)",
                               "exit_code": 2}


# --- PCD VIEWPOINT: a non-identity one is refused, naming the file, line and field -------------------------
def _pcd(path: Path, viewpoint: str, data: str) -> Path:
    xyz = np.array([[float(i % 10), float(i // 10), 0.5] for i in range(100)], np.float32)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
            f"COUNT 1 1 1\nWIDTH 100\nHEIGHT 1\nVIEWPOINT {viewpoint}\nPOINTS 100\nDATA {data}\n")
    body = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in xyz.tolist()).encode() if data == "ascii" else xyz.tobytes()
    path.write_bytes(head.encode() + body)
    return path


@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_a_pcd_whose_viewpoint_is_not_the_identity_is_refused(tmp_path, data):
    """probe16: `VIEWPOINT 0 0 1.8 1 0 0 0` gave the same points (and BEV) as the identity: the points of a
    PCD whose viewpoint is the sensor's pose in their frame were read as if in the sensor's frame."""
    from bevclassic.errors import InputError
    from bevclassic.lidar import read_point_cloud

    for viewpoint in ("0 0 1.8 1 0 0 0", "0 0 0 0.7071068 0 0 0.7071068"):
        path = _pcd(tmp_path / f"v.{data}.pcd", viewpoint, data)
        with pytest.raises(InputError) as e:
            read_point_cloud(path)
        assert e.value.file == str(path) and e.value.line == 9 and e.value.key == "VIEWPOINT"
        assert str(e.value).startswith(f"{path}:9, key 'VIEWPOINT': {viewpoint} is not the identity "
                                       f"(0 0 0 1 0 0 0): the points are not in the sensor's frame")
    with pytest.raises(InputError, match="must be 7 numbers"):
        read_point_cloud(_pcd(tmp_path / f"b.{data}.pcd", "0 0 0 1 0 0", data))
    pytest.importorskip("open3d")
    for viewpoint in ("0 0 0 1 0 0 0", "0 0 0 -1 0 0 0", "0.0 0.0 0.0 1.0 0.0 0.0 0.0"):  # the identity
        cloud = read_point_cloud(_pcd(tmp_path / f"i.{data}.pcd", viewpoint, data))
        assert len(cloud) == 100 and np.allclose(cloud.xyz[11], [1.0, 1.0, 0.5])


# --- the JSON map readers: the file-size limit said with the file's size, the limit and what raises it ---------
@pytest.mark.parametrize("reader", ["geojson", "nuscenes", "av2"])
def test_a_json_map_over_the_file_limit_is_refused_before_it_is_read_naming_size_limit_and_remedy(
        tmp_path, monkeypatch, reader):
    """tidy21 / probe19: the JSON map readers parse whole files (vector/_file_limit.py says why they are not
    streamed). The limit's message said "a map file of 0 MiB, over the 0.1 MiB limit" of a 0.29 MiB file."""
    from bevclassic.errors import InputError
    from bevclassic.vector.av2 import read_av2_map
    from bevclassic.vector.geojson import read_geojson
    from bevclassic.vector.nuscenes import read_nuscenes_map

    read = {"geojson": read_geojson, "nuscenes": read_nuscenes_map, "av2": read_av2_map}[reader]
    path = tmp_path / "map.json"
    path.write_text("{" + " " * 300_000)  # no JSON at all: refused from its size, before it is parsed
    monkeypatch.setenv("BEVCLASSIC_MAX_MAP_FILE_MB", "0.1")
    with pytest.raises(InputError) as e:
        read(path)
    assert str(e.value) == (f"{path}: a map file of 0.286 MiB, over the 0.1 MiB limit for a map file parsed whole "
                            f"(~10x its size in memory); raise it with the environment variable "
                            f"BEVCLASSIC_MAX_MAP_FILE_MB=MiB (at least 0.287 for this file)")
    monkeypatch.setenv("BEVCLASSIC_MAX_MAP_FILE_MB", "0.287")
    with pytest.raises(InputError, match="not valid JSON|JSON"):  # now parsed, and its own error said
        read(path)


# --- OSM: a coordinate libosmium overflows to 0.0 (lat='1e999') --------------------------------------------
def _osm(path: Path, lat: str) -> Path:
    path.write_text("<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6'>\n"
                    "  <node id='1' lat='60.1700' lon='24.9400'/>\n"
                    f"  <node id='2' lat='{lat}' lon='24.9410'/>\n"
                    "  <way id='10'>\n    <nd ref='1'/>\n    <nd ref='2'/>\n"
                    "    <tag k='highway' v='residential'/>\n  </way>\n</osm>\n")
    return path


def test_an_osm_coordinate_with_an_exponent_out_of_range_is_refused_naming_its_line(tmp_path):
    """probe19: libosmium read lat='1e999' as 0.0, a valid location: the node moved to the equator and the map
    spanned 6,672 km without a word."""
    pytest.importorskip("osmium")
    from bevclassic.errors import InputError
    from bevclassic.vector.osm import read_osm

    for lat in ("1e999", "-1E999", "6e2"):
        path = _osm(tmp_path / "m.osm", lat)
        with pytest.raises(InputError) as e:
            read_osm(path)
        assert str(e.value) == (f"{path}:4, key 'node 2.lat': node latitude out of range, got '{lat}' (libosmium "
                                f"reads it as 0.0, a valid location)")
    vmap = read_osm(_osm(tmp_path / "ok.osm", "6.01701e1"))  # an exponent in range: read as written
    x0, y0, x1, y1 = vmap.bounds
    assert max(x1 - x0, y1 - y0) < 200


# --- --json: a Ctrl-C after the command printed its object adds no second one ---------------------------------
class _InterruptedAsWritten:
    """stdout whose writer receives a Ctrl-C (SIGINT) as the command's JSON object is written to it."""

    def __init__(self):
        self.text, self.sent = "", False

    def write(self, s):
        import os
        import signal

        self.text += s
        if not self.sent and s.strip():
            self.sent = True
            os.kill(os.getpid(), signal.SIGINT)
        return len(s)

    def flush(self):
        pass


@pytest.mark.parametrize("argv", [["presets", "--json"], ["plugins", "--json"]])
def test_a_ctrl_c_landing_as_the_json_result_is_written_adds_no_second_object(monkeypatch, argv):
    """tidy19: a Ctrl-C after a command printed its own JSON result, before main returned, printed the
    {"error": "interrupted"} object after it: stdout held two objects, no JSON reader could take it."""
    import sys

    from bevclassic.cli import main

    import signal

    # Python's own Ctrl-C handler, whatever disposition pytest inherited: started in the background by a
    # non-interactive shell (`cmd &` in a script, as a harness does) it has SIGINT ignored, and main then
    # rightly ignores the Ctrl-C too and returns 0 (probe25_notes.md, item 6)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    out = _InterruptedAsWritten()
    monkeypatch.setattr(sys, "stdout", out)
    try:
        code = main(argv)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert code == 130  # the exit still says it was interrupted
    assert out.sent and isinstance(json.loads(out.text), dict)  # one object, whole


# --- eval-compare --split: each split's own CPU ms/query --------------------------------------------------------
def test_eval_compare_of_a_split_shows_the_splits_own_cpu_per_query(small_dataset, tmp_path, capsys):
    """tidy21 / probe20: metrics.json timed the whole run only, so `eval-compare --split night` could only mark
    the column as the run's overall mean. finish_run now times each split over its scored samples."""
    import bevclassic as bc
    from bevclassic.cli import main
    from bevclassic.dataset import read_predictions

    run = bc.evaluate(small_dataset, tmp_path / "r", plots=False)
    night = {json.loads(t)["id"] for t in (small_dataset / "samples.jsonl").read_text().splitlines()
             if json.loads(t).get("context", {}).get("night")}
    assert 0 < len(night) < 3
    preds = read_predictions(tmp_path / "r" / "predictions.jsonl")
    want = {"night": 1000 * np.mean([preds[i].extra["cpu_s"] for i in night]),
            "day": 1000 * np.mean([p.extra["cpu_s"] for i, p in preds.items() if i not in night])}
    by_split = run.metrics["timing"]["split_mean_cpu_ms"]
    assert by_split["night"] == pytest.approx(want["night"]) and by_split["day"] == pytest.approx(want["day"])
    assert by_split["overall"] == pytest.approx(run.metrics["timing"]["mean_cpu_ms"])
    for split in ("night", "day"):
        capsys.readouterr()
        assert main(["eval-compare", str(tmp_path / "r"), "--split", split]) == 0
        out, err = capsys.readouterr()
        assert out.splitlines()[2].split(" | ")[16] == f"{want[split]:.0f}" and "CPU ms/query" not in err


def test_validate_gives_the_unread_classes_warning_by_the_same_stage_rule_as_eval(small_dataset, tmp_path, capsys):
    """validate --preset learned warned a dataset of a model's own class names to rename them (the warning of the
    retrievers that pick layers by bevclassic's names), which the model reads as they are."""
    pytest.importorskip("torch")
    from bevclassic.cli import main

    names = {"drivable_area": "road", "ped_crossing": "xing", "walkway": "sidewalk", "stop_line": "stop",
             "carpark_area": "parking", "divider": "lane"}
    other = _with_classes(small_dataset, tmp_path / "other", names)
    model = _model(tmp_path / "m.pt", names.values())
    assert main(["validate", str(other), "--preset", "learned", "--set", f"retriever.options.model={model}"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert main(["validate", str(other)]) == 0  # the default preset's pyramid retriever reads none of them
    assert "rename them in dataset.json" in capsys.readouterr().err


# --- eval's note of error rows: a reason cut short says so and where the whole one is ---------------------------
def test_evals_note_of_error_rows_says_where_a_long_reason_is_whole(small_dataset, tmp_path, monkeypatch):
    """tidy21: the note cut the first error's reason at 300 characters mid-word ("... the model does not r"),
    read as the whole reason."""
    import bevclassic as bc
    from bevclassic.localizer import Localizer

    long = "a reason of many words " * 20 + "THE END"

    def fails(self, ds, sample, **kwargs):
        raise ValueError(long)

    monkeypatch.setattr(Localizer, "localize_sample", fails)
    run = bc.evaluate(small_dataset, tmp_path / "r", plots=False)
    note = next(n for n in run.notes if "ended in an error" in n)
    import re

    line = int(re.search(r"\(predictions\.jsonl:(\d+)\): ValueError: a reason", note).group(1))
    assert note.endswith(f"many words a reason of ... (cut: the whole reason is in predictions.jsonl:{line})")
    rows = (tmp_path / "r" / "predictions.jsonl").read_text().splitlines()
    assert "THE END" in json.loads(rows[line - 1])["reason"]


# --- bc.evaluate's hooks: a value that is no function is refused before any work -------------------------------
@pytest.mark.parametrize("hook", ["on_result", "on_start", "on_note"])
def test_evaluate_refuses_a_hook_that_is_no_function_before_any_work(small_dataset, tmp_path, hook):
    """probe16: bc.evaluate(..., on_result=5) raised "TypeError: 'int' object is not callable" after the first
    sample was written (on_note=5 only when there was something to say)."""
    import bevclassic as bc
    from bevclassic.errors import ConfigError

    with pytest.raises(ConfigError, match=rf"^{hook} must be a function \(or None\), got 5$"):
        bc.evaluate(small_dataset, tmp_path / "r", plots=False, **{hook: 5})
    assert not (tmp_path / "r").exists()


def test_the_reason_of_a_sample_that_raised_an_opencv_error_names_cv2(small_dataset, tmp_path):
    """probe14: a sample that raised cv2.error read "error: error: OpenCV(...)" (the prefix, then the class's name)."""
    import bevclassic as bc
    from bevclassic.config import parse_overrides
    from bevclassic.presets import resolve

    _, cfg = resolve("paper-orb", parse_overrides(["aligner.options.scales=[1e-6]"]))  # OpenCV's resize asserts
    run = bc.evaluate(small_dataset, tmp_path / "r", cfg, limit=1, plots=False)
    row = json.loads((tmp_path / "r" / "predictions.jsonl").read_text().splitlines()[0])
    assert run.errors == 1 and row["reason"].startswith("error: cv2.error: OpenCV("), row["reason"]


def test_an_osm_file_of_a_version_libosmium_refuses_names_the_line_of_its_osm_element(tmp_path):
    """probe19: `<osm version='0.5'>` said "Can not read file with version 0.5" without a line (libosmium quotes
    no value there)."""
    pytest.importorskip("osmium")
    from bevclassic.errors import InputError
    from bevclassic.vector.osm import read_osm

    path = tmp_path / "v5.osm"
    path.write_text("<?xml version='1.0' encoding='UTF-8'?>\n<!-- an old extract -->\n"
                    "<osm version='0.5' generator='x'>\n  <node id='1' lat='60.17' lon='24.94'/>\n</osm>\n")
    with pytest.raises(InputError) as e:
        read_osm(path)
    assert str(e.value) == f"{path}:3, key 'osm.version': cannot read OSM data (Can not read file with version 0.5)"


# --- the learned retriever's threads: set while it computes, the caller's count kept --------------------------
def test_the_learned_retrievers_threads_apply_while_it_computes_and_leave_the_callers(small_dataset, tmp_path,
                                                                                     monkeypatch):
    """probe16: LearnedRetriever(threads=N) called torch.set_num_threads(N) at construction: process-wide, the
    caller's own torch code ran on N threads from then on."""
    torch = pytest.importorskip("torch")
    from bevclassic.dataset import Dataset
    from bevclassic.learned.retriever import LearnedRetriever
    from bevclassic.raster import CLASSES

    model = _model(tmp_path / "m.pt", CLASSES)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        r = LearnedRetriever(LearnedRetriever.Config(model=str(model), threads=1))
        assert torch.get_num_threads() == 2
        seen = []
        encode = r.model.encode_map
        monkeypatch.setattr(r.model, "encode_map", lambda x: (seen.append(torch.get_num_threads()), encode(x))[1])
        ds = Dataset(small_dataset)
        s = ds.samples[0]
        index = r.prepare(ds.load_map(s.map).crop(s.window) if s.window else ds.load_map(s.map), ds.grid(s))
        r.retrieve(ds.load_query(s), index)
        assert seen == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


# --- another tool's lines scored in a run folder: said by the report and eval-compare, not only once ------------
def test_another_tools_lines_in_a_run_folder_are_said_by_every_report_and_by_eval_compare(small_dataset, tmp_path,
                                                                                         capsys):
    """probe20: lines dropped into an empty folder were said once, by the first eval's note; report.md and
    eval-compare then named the run "preset `fast`" as if fast had written them."""
    import bevclassic as bc
    from bevclassic.cli import main

    out = tmp_path / "r"
    out.mkdir()
    first = json.loads((small_dataset / "samples.jsonl").read_text().splitlines()[0])
    (out / "predictions.jsonl").write_text(json.dumps({"id": first["id"], "pose": first["pose"], "ok": True}) + "\n")
    bc.evaluate(small_dataset, out, plots=False)
    said = ("- 1 of the scored lines were in the run folder before its first eval (another tool's): scored as they "
            "are; preset `fast` and the stages below are this run's config, not what wrote them")
    assert said in (out / "report.md").read_text()
    run = bc.evaluate(small_dataset, out, plots=False)  # a later call: the folder has a config.json now
    assert run.metrics["foreign_lines"] == 1 and said in (out / "report.md").read_text()
    capsys.readouterr()
    assert main(["eval-compare", str(out)]) == 0
    assert ("note: lines another tool wrote are scored in r (1): the preset column does not name what wrote them"
            in capsys.readouterr().err)
    plain = bc.evaluate(small_dataset, tmp_path / "p", plots=False)
    assert "foreign_lines" not in plain.metrics and "another tool's" not in (tmp_path / "p" / "report.md").read_text()


# --- a run with --set: its report and eval-compare say what it changed from its preset ---------------------------
def test_a_run_changed_from_its_preset_says_so_in_its_report_and_in_eval_compare(small_dataset, tmp_path, capsys):
    """probe18: `eval --set aligner.options.corridor_reach_m=60` wrote "Evaluation: preset `fast`", and
    eval-compare's preset column "fast" beside a plain fast run, without a word of the difference."""
    from bevclassic.cli import main

    base = ["eval", str(small_dataset), "-q", "--no-plots", "--limit", "1"]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    assert main([*base, "--out", str(tmp_path / "b"), "--set", "aligner.name=ecc"]) == 0  # another stage
    report = (tmp_path / "b" / "report.md").read_text()
    assert report.startswith("# Evaluation: preset `fast`")  # recorded under its preset's name, as before
    assert "- changed from preset `fast`: `aligner.name=ecc`\n" in report
    assert main([*base, "--out", str(tmp_path / "c"), "--set", "aligner.options.corridor_reach_m=60"]) == 0
    assert "- changed from preset `fast`: `aligner.options.corridor_reach_m=60.0`\n" in (
        tmp_path / "c" / "report.md").read_text()
    assert "changed from preset" not in (tmp_path / "a" / "report.md").read_text()
    capsys.readouterr()
    assert main(["eval-compare", str(tmp_path / "a"), str(tmp_path / "c")]) == 0
    assert ("note: runs changed from their preset (c: aligner.options.corridor_reach_m=60.0): the preset column names "
            "the preset they started from") in capsys.readouterr().err
