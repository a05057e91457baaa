"""tidy27: one check where two helpers did one job (eval/results/tidy27_notes.md). Each test of a behaviour change
fails on the code before it (main at 90a56a7)."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from bevclassic.errors import ConfigError


# --- item 5: the correlation retriever's channel weights are checked when its Config is made ----------------------
@pytest.mark.parametrize("channels, said", [
    ({"drivable_area": 1.0, "walkwy": 1.0}, "retriever[correlation].channels.walkwy: unknown class 'walkwy'"),
    ({"drivable_area": 1.0, "edge:roads": 1.0}, "retriever[correlation].channels.edge:roads: unknown class 'roads'"),
    ({"drivable_area": -0.5}, "retriever[correlation].channels.drivable_area: weight must be a finite number >= 0"),
    ({"drivable_area": 0.0, "divider": 0}, "retriever[correlation].channels: at least one channel needs a positive"),
])
def test_correlation_config_refuses_a_bad_channel_weight_when_made(channels, said):
    from bevclassic.config import from_mapping
    from bevclassic.retrieval.correlation import CorrelationRetriever

    with pytest.raises(ConfigError) as e:
        CorrelationRetriever.Config(channels=channels)
    assert said in str(e.value)
    with pytest.raises(ConfigError) as e:  # a --set or preset file's options: from_mapping builds the Config
        from_mapping(CorrelationRetriever.Config, {"channels": channels}, where="retriever[correlation]")
    assert said in str(e.value)


def test_correlation_config_nan_weight_and_good_channels():
    """NaN was refused at construction already (check_options' range); good channels keep their stage's specs."""
    from bevclassic.retrieval.correlation import CorrelationRetriever

    with pytest.raises(ConfigError, match=r"retriever\[correlation\]\.channels\.divider: nan is out of range"):
        CorrelationRetriever.Config(channels={"drivable_area": 1.0, "divider": math.nan})
    r = CorrelationRetriever(CorrelationRetriever.Config(channels={"drivable_area": 1.0, "divider": 0.0,
                                                                   "ped_crossing+stop_line": 0.5}))
    assert [(s.name, s.classes, s.weight) for s in r.specs] == [
        ("drivable_area", ("drivable_area",), 1.0), ("ped_crossing+stop_line", ("ped_crossing", "stop_line"), 0.5)]


@pytest.mark.parametrize("option, value", [("resolution", 0.0), ("max_candidates", 0), ("headings_per_candidate", 0),
                                           ("rotation_chunk", 0), ("supersample", 0)])
def test_correlation_config_ranges_are_check_options(option, value):
    """The Config's own 'must be positive' / '>= 1' checks were dead: check_options refused these first."""
    from bevclassic.retrieval.correlation import CorrelationRetriever

    with pytest.raises(ConfigError, match=rf"retriever\[correlation\]\.{option}: 0(\.0)? is out of range"):
        CorrelationRetriever.Config(**{option: value})


# --- item 4: a corruption level of numpy numbers --------------------------------------------------------------------
def test_a_level_of_numpy_numbers_is_the_level_of_python_numbers(tmp_path):
    from bevclassic.synth import write_dataset
    from bevclassic.synth.corrupt import LEVELS, corrupt

    base = LEVELS["noisy"]
    plain = dataclasses.replace(base, name="mine", marking_drop=0.5, morph_px=2, occlusion_sectors=(1, 3),
                                spurious_radius_m=(1.0, 2.5), ego_footprint=True)
    computed = dataclasses.replace(base, name=np.str_("mine"), marking_drop=np.float64(0.5), morph_px=np.int64(2),
                                   occlusion_sectors=(np.int64(1), np.int32(3)),
                                   spurious_radius_m=[np.float32(1.0), np.float64(2.5)], ego_footprint=np.True_)
    assert computed == plain and hash(computed) == hash(plain)
    assert type(computed.morph_px) is int and type(computed.marking_drop) is float
    assert [type(v) for v in computed.occlusion_sectors] == [int, int] and type(computed.ego_footprint) is bool
    # what the level does is the same, and synth.json records numbers (np.int64 would be written as the string "2")
    from bevclassic.synth.town import make_town

    town = make_town(2, size_m=600.0)
    from bevclassic.geometry import EgoFrame, Pose2D

    q = town.render(Pose2D(300.0, 300.0, 0.3), EgoFrame.square(100.0, 0.5))
    a = corrupt(q, plain, np.random.default_rng(4))
    b = corrupt(q, computed, np.random.default_rng(4))
    assert np.array_equal(a.layers, b.layers) and np.array_equal(a.valid, b.valid)
    write_dataset(tmp_path / "d", seed=2, samples=1, level=dataclasses.replace(base, name="np", morph_px=np.int64(2),
                                                                              marking_drop=np.float32(0.5)),
                  town=town, window_m=500.0)
    level = json.loads((tmp_path / "d" / "synth.json").read_text())["level"]
    assert level["morph_px"] == 2 and type(level["morph_px"]) is int and level["marking_drop"] == 0.5


@pytest.mark.parametrize("kw, said", [
    (dict(morph_px=np.int64(10 ** 6)), "level 'x'.morph_px: 1000000 is out of range (allowed: in [0, 100])"),
    (dict(jitter_px=np.float32("nan")), "level 'x'.jitter_px: nan is out of range"),
    (dict(marking_drop=np.bool_(True)), "level 'x'.marking_drop: expected float, got bool True"),  # bool: no number
    (dict(morph_px=True), "level 'x'.morph_px: expected int, got bool True"),
    (dict(morph_px=np.float64(2.0)), "level 'x'.morph_px: expected int, got float 2.0"),
    (dict(occlusion_sectors=(np.float64(1.0), 2)), "level 'x'.occlusion_sectors: expected a [low, high] pair of "
                                                   "whole numbers"),
    (dict(spurious_radius_m=(np.True_, 2.0)), "level 'x'.spurious_radius_m: expected a [low, high] pair of numbers"),
    (dict(ego_footprint="no"), "level 'x'.ego_footprint: expected bool, got str 'no'"),
])
def test_a_level_of_numpy_numbers_is_still_checked(kw, said):
    from bevclassic.synth.corrupt import CorruptionLevel

    with pytest.raises(ConfigError) as e:
        CorruptionLevel("x", **kw)
    assert said in str(e.value)


# --- item 3: one check of the synthetic window, the library's, which the CLI reports -------------------------------
def test_write_dataset_names_window_m_of_a_window_off_the_pixels(tmp_path):
    from bevclassic.synth import write_dataset

    with pytest.raises(ValueError, match=r"^window_m 450\.3 m is not a whole number of the town's 0\.5 m pixels$"):
        write_dataset(tmp_path / "d", seed=3, samples=1, town_size_m=500.0, window_m=450.3)  # was "query extent"
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("args, said", [
    (["--window", "900", "--town-size", "600"], "--window 900 m is larger than the town (600 m x 600 m)"),
    (["--window", "400"], "--window 400 m must be wider than twice the position error of +-200 m (the truth would "
                          "fall outside the window)"),
    (["--window", "450.3"], "--window 450.3 m is not a whole number of the town's 0.5 m pixels"),
    (["--window", "-1"], "--window must be a positive number of metres, got -1"),
])
def test_synth_cli_reports_the_library_window_check(tmp_path, capsys, args, said):
    from bevclassic.cli import main

    assert main(["synth", "--out", str(tmp_path / "d"), "--samples", "1", "-q", *args]) == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err
    assert not (tmp_path / "d").exists()


# --- item 1: one refusal of a tag key given twice, shared by the OpenStreetMap and Lanelet2 readers ----------------
def _lanelet2_xml(path, extra_tag=""):
    """One lanelet between two 146 m lines; ``extra_tag`` goes into way 11 after its own subtype tag."""
    nodes = "".join(f"  <node id='{i}' lat='{la}' lon='{lo}'/>\n" for i, la, lo in
                    ((1, 49.0, 8.40), (2, 49.0, 8.402), (3, 49.00005, 8.40), (4, 49.00005, 8.402)))
    ways = ("  <way id='10'>\n    <nd ref='1'/>\n    <nd ref='2'/>\n    <tag k='type' v='line_thin'/>\n"
            "    <tag k='subtype' v='solid'/>\n  </way>\n"
            "  <way id='11'>\n    <nd ref='3'/>\n    <nd ref='4'/>\n    <tag k='type' v='line_thin'/>\n"
            f"    <tag k='subtype' v='dashed'/>\n{extra_tag}  </way>\n")
    rel = ("  <relation id='100'>\n    <member type='way' ref='11' role='left'/>\n"
           "    <member type='way' ref='10' role='right'/>\n    <tag k='type' v='lanelet'/>\n"
           "    <tag k='subtype' v='road'/>\n  </relation>\n")
    path.write_text("<?xml version='1.0'?>\n<osm version='0.6'>\n" + nodes + ways + rel + "</osm>\n")
    return path


@pytest.mark.parametrize("name", ["map.osm", "map.xml"])
def test_a_lanelet2_tag_given_twice_names_its_line_whatever_the_file_is_called(tmp_path, name):
    """A Lanelet2 map read as --format lanelet2 under another name (map.xml) had its second tag's line left out:
    the line search was the OpenStreetMap reader's, which reads only .osm / .osm.gz / .osm.bz2 for lines."""
    from bevclassic.errors import InputError
    from bevclassic.vector.io import read_vector_map
    from bevclassic.vector.lanelet2 import read_lanelet2

    good = read_lanelet2(_lanelet2_xml(tmp_path / "good.osm"))
    assert [f.dash_m for f in good.features if f.id == "way 11"] == [(3.0, 6.0)]
    path = _lanelet2_xml(tmp_path / name, extra_tag="    <tag k='subtype' v='solid'/>\n")
    with pytest.raises(InputError) as e:
        read_vector_map(path, "lanelet2")
    assert (e.value.line, e.value.key) == (18, "way 11.subtype")
    assert "tag 'subtype' given twice ('dashed', 'solid'): an element has one value a key" in str(e.value)


def test_the_openstreetmap_reader_refuses_a_tag_given_twice_in_the_same_words(tmp_path):
    import bz2
    import gzip

    from bevclassic.errors import InputError
    from bevclassic.vector.osm import read_osm

    text = ("<?xml version='1.0'?>\n<osm version='0.6'>\n"
            "  <node id='1' lat='60.17' lon='24.94' version='1'/>\n"
            "  <node id='2' lat='60.17' lon='24.945' version='1'/>\n"
            "  <way id='10' version='1'>\n    <nd ref='1'/>\n    <nd ref='2'/>\n"
            "    <tag k='highway' v='footway'/>\n    <tag k='highway' v='primary'/>\n  </way>\n</osm>\n")
    for name, data in (("a.osm", text.encode()), ("a.osm.gz", gzip.compress(text.encode())),
                       ("a.osm.bz2", bz2.compress(text.encode()))):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError) as e:
            read_osm(tmp_path / name)
        assert (e.value.file, e.value.line, e.value.key) == (str(tmp_path / name), 9, "way 10.highway"), name
        assert "tag 'highway' given twice ('footway', 'primary'): an element has one value a key" in str(e.value)


# --- item 2: an OpenStreetMap node id given twice, whatever the order of the file ----------------------------------
def _osm_xml(nodes, *, ways_first=False):
    """An OSM XML of ``nodes`` ((id, lat, extra attributes), in file order; lon from the id) and one primary road
    through nodes 1 and 2 (or -1 and -2 when the ids are negative)."""
    ids = sorted({abs(i) for i, _, _ in nodes if abs(i) in (1, 2)})
    sign = -1 if any(i < 0 for i, _, _ in nodes) else 1
    body_nodes = "".join(f"  <node id='{i}' lat='{la}' lon='{24.94 + 0.005 * (abs(i) - 1)}' version='1'{a}/>\n"
                         for i, la, a in nodes)
    way = ("  <way id='10' version='1'>\n" + "".join(f"    <nd ref='{sign * i}'/>\n" for i in ids)
           + "    <tag k='highway' v='primary'/>\n  </way>\n")
    body = way + body_nodes if ways_first else body_nodes + way
    return "<?xml version='1.0'?>\n<osm version='0.6'>\n" + body + "</osm>\n"


@pytest.mark.parametrize("case, nodes, ways_first, twice, lines", [
    ("unsorted", [(1, 60.17, ""), (2, 60.17, ""), (1, 60.18, "")], False, 1, (3, 5)),
    ("sorted", [(1, 60.17, ""), (1, 60.18, ""), (2, 60.17, "")], False, 1, (3, 4)),
    ("ways first", [(2, 60.17, ""), (1, 60.17, ""), (2, 60.19, "")], True, 2, (8, 10)),
    # (JOSM's negative ids are refused as such before: test_session27's negative-id test)
    ("three times", [(5, 60.1, ""), (1, 60.17, ""), (2, 60.17, ""), (5, 60.2, ""), (1, 60.18, ""), (5, 60.3, "")],
     False, 1, (4, 7)),  # the smallest id given twice is named
])
def test_an_osm_node_id_given_twice_is_refused_however_the_file_is_ordered(tmp_path, case, nodes, ways_first, twice,
                                                                           lines):
    """It was read without a word in every order (one of the two places taken: a road of 284 m x 16 m from two
    nodes 1.1 km apart), not only when the ids were sorted."""
    import bz2

    from bevclassic.errors import InputError
    from bevclassic.vector.osm import read_osm

    text = _osm_xml(nodes, ways_first=ways_first)
    for name, data in (("m.osm", text.encode()), ("m.osm.bz2", bz2.compress(text.encode()))):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError) as e:
            read_osm(tmp_path / name)
        assert (e.value.file, e.value.line, e.value.key) == (str(tmp_path / name), lines[1], f"node {twice}"), case
        assert f"node {twice} is given twice (lines {lines[0]} and {lines[1]}): an id names one element" in \
            str(e.value)


def test_an_osm_node_id_given_twice_in_a_pbf(tmp_path):
    osmium = pytest.importorskip("osmium")
    from bevclassic.errors import InputError
    from bevclassic.vector.osm import read_osm

    for name, ids in (("unsorted.osm.pbf", [1, 2, 1]), ("sorted.osm.pbf", [1, 1, 2]), ("once.osm.pbf", [1, 2])):
        w = osmium.SimpleWriter(str(tmp_path / name))
        for k, i in enumerate(ids):
            w.add_node(osmium.osm.mutable.Node(id=i, location=(24.94 + 0.005 * (i - 1), 60.17 + 0.01 * k), version=1))
        w.add_way(osmium.osm.mutable.Way(id=10, nodes=[1, 2], tags={"highway": "primary"}, version=1))
        w.close()
    for name in ("unsorted.osm.pbf", "sorted.osm.pbf"):
        with pytest.raises(InputError) as e:
            read_osm(tmp_path / name)
        assert (e.value.file, e.value.line, e.value.key) == (str(tmp_path / name), None, "node 1")
        assert "node 1 is given twice: an id names one element of an OpenStreetMap file" in str(e.value)
    assert len(read_osm(tmp_path / "once.osm.pbf").features) == 2  # the road and its centre line


def test_an_unsorted_osm_file_reads_as_the_sorted_one_and_a_deleted_copy_is_a_copy(tmp_path, monkeypatch):
    """The ids of an unsorted file given once each: the same map as the sorted file's, and a file whose ids ascend
    is not read for its ids a second time. A copy the editor deleted (JOSM's action='delete', OSM's visible='false')
    is a copy: libosmium took its location for the road (2.3 km round instead of 0.6 km)."""
    from bevclassic.errors import InputError
    from bevclassic.vector import osm

    def summary(m):
        return sorted((f.id, f.cls, round(f.geometry.area, 6), round(f.geometry.length, 6)) for f in m.features)

    sorted_map = summary(osm.read_osm(_write(tmp_path / "s.osm", _osm_xml([(1, 60.17, ""), (2, 60.17, "")]))))
    assert summary(osm.read_osm(_write(tmp_path / "u.osm", _osm_xml([(2, 60.17, ""), (1, 60.17, "")])))) == sorted_map
    passes = []
    real = osm._check_node_ids_once
    monkeypatch.setattr(osm, "_check_node_ids_once", lambda *a: passes.append(a[1].name) or real(*a))
    osm.read_osm(tmp_path / "s.osm")
    osm.read_osm(tmp_path / "u.osm")
    assert passes == ["u.osm"]
    for mark in (" action='delete'", " visible='false'"):
        path = _write(tmp_path / "d.osm", _osm_xml([(1, 60.18, mark), (2, 60.17, ""), (1, 60.17, "")]))
        with pytest.raises(InputError, match=r"node 1 is given twice \(lines 3 and 5\)"):
            osm.read_osm(path)


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize("chunk", [97, 256, 1000, 1 << 22])
def test_the_xml_scan_reads_each_node_id_once_across_its_windows(tmp_path, chunk):
    """The scan reads the node ids window by window (windows that overlap by ``overlap`` bytes): an id in the
    overlap is not read twice (a sorted file stays sorted), and one cut by a window's edge is read in the next (a
    repeat at the edge is found)."""
    from bevclassic._io import byte_windows
    from bevclassic.vector.osm import _IdOrder

    def ascending(ids, extra=lambda i: ""):
        path = tmp_path / "n.osm"
        path.write_text("<osm version='0.6'>\n" + "".join(
            f"  <node id='{i}' lat='60.{k:05d}' lon='24.9' version='1'{extra(k)}/>\n" for k, i in enumerate(ids))
            + "</osm>\n")
        order = _IdOrder()
        for text in byte_windows(path, chunk=chunk, overlap=200, opener=open):
            order.window(text, 200)
        return order.ascending

    ids = list(range(-3, 400, 2))
    assert ascending(ids) and ascending(ids, extra=lambda k: " user='" + "x" * (k % 90) + "'")
    for k in (1, 57, 150, len(ids) - 1):  # a repeat of the id before, anywhere (at some window's edge)
        assert not ascending(ids[:k] + [ids[k - 1]] + ids[k:]), k
        assert not ascending(ids[:k - 1] + [ids[k], ids[k - 1]] + ids[k + 1:]), k


# --- item 6: write_dataset's integers and window are the project's number checks -----------------------------------
def test_write_dataset_takes_numpy_integers_and_records_them_as_numbers(tmp_path):
    """samples and frames computed with numpy were refused ("must be a positive integer, got np.int64(1)"); a numpy
    seed was taken, and synth.json recorded it as the string "2"."""
    from bevclassic.synth import write_dataset
    from bevclassic.synth.town import make_town

    town = make_town(2, size_m=600.0)
    write_dataset(tmp_path / "d", seed=np.uint64(2), samples=np.int64(2), frames=np.int32(2), town=town,
                  window_m=np.float32(500.0))
    rec = json.loads((tmp_path / "d" / "synth.json").read_text())
    assert (rec["seed"], rec["samples"], rec["frames"]) == (2, 2, 2)
    lines = (tmp_path / "d" / "samples.jsonl").read_text().splitlines()
    assert [json.loads(x)["id"] for x in lines] == ["synth2_00000", "synth2_00001"]
    for kw, said in ((dict(samples=True), "samples must be a positive integer, got True"),
                     (dict(frames=np.float64(2.0)), "frames must be a positive integer"),
                     (dict(window_m=True), "window_m must be a positive number of metres, got True"),
                     (dict(window_m="500"), "window_m must be a positive number of metres, got '500'")):
        with pytest.raises(ValueError, match=__import__("re").escape(said)):
            write_dataset(tmp_path / "e", **{"seed": 2, "samples": 1, "town": town, **kw})
        assert not (tmp_path / "e").exists()


def test_a_pbf_is_read_for_its_node_ids_unless_it_says_it_is_sorted(tmp_path, monkeypatch):
    """A .pbf is not scanned: its header's Sort.Type_then_ID (osmium's sorted extracts) stands for ascending ids,
    unless it is a history file (many versions of one id)."""
    osmium = pytest.importorskip("osmium")
    from bevclassic.vector import osm

    def write(name, sorting):
        h = osmium.io.Header()
        if sorting:
            h.set("sorting", "Type_then_ID")
        with osmium.SimpleWriter(str(tmp_path / name), header=h) as w:
            for i in (1, 2):
                w.add_node(osmium.osm.mutable.Node(id=i, location=(24.94 + 0.005 * (i - 1), 60.17), version=1))
            w.add_way(osmium.osm.mutable.Way(id=10, nodes=[1, 2], tags={"highway": "primary"}, version=1))
        return tmp_path / name

    passes = []
    real = osm._check_node_ids_once
    monkeypatch.setattr(osm, "_check_node_ids_once", lambda *a: passes.append(a[1].name) or real(*a))
    for name, sorting in (("s.osm.pbf", True), ("u.osm.pbf", False),
                          ("h.osh.pbf", True)):  # .osh: a history file, whatever its header says
        assert len(osm.read_osm(write(name, sorting)).features) == 2
    assert passes == ["u.osm.pbf", "h.osh.pbf"]
