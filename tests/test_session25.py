"""Session 25: the lead's eval fixes."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))


def test_bench_fine_counts_only_map_sets_as_real_maps():
    """A clean query cut to 48 m (``clean48_s7``) is synthetic: it was counted among "real maps (all)"."""
    from bench_fine import _groups

    recs = [{"dataset": d} for d in ("clean_s1", "clean48_s7", "noisy_s2", "hard_s3", "real_av2_s2",
                                     "real_holland_s3", "av2-pit_noisy_s1")]
    groups = dict(_groups(recs))
    real = [r["dataset"] for r in recs if groups["real maps (all)"](r)]
    assert real == ["real_av2_s2", "real_holland_s3", "av2-pit_noisy_s1"]
    assert [r["dataset"] for r in recs if groups["clean48"](r)] == ["clean48_s7"]


def test_osm_ways_in_tunnels_are_left_off_the_surface_map_and_counted(tmp_path):
    """A road and a footway in a tunnel, and an underground corridor, lie under what the street's sensors see: they
    are skipped and counted; a building passage and a road on layer -1 alone (under a bridge) stay on the map."""
    from test_mut24_vector import _osm_file
    from test_osm import BASE, PROJ

    from bevclassic.vector import read_vector_map

    p = _osm_file(tmp_path, [
        (1, [(0, 0), (200, 0)], {"highway": "residential"}),
        (2, [(0, 100), (200, 100)], {"highway": "service", "tunnel": "yes", "layer": "-2"}),
        (3, [(0, 150), (200, 150)], {"highway": "footway", "tunnel": "yes"}),
        (4, [(0, 200), (200, 200)], {"highway": "footway", "location": "underground"}),
        (5, [(0, 250), (200, 250)], {"highway": "residential", "tunnel": "building_passage"}),
        (6, [(0, 300), (200, 300)], {"highway": "residential", "layer": "-1"})])
    vm = read_vector_map(p, "osm", projection=PROJ)
    roads = vm.area("drivable_area")
    walk = vm.area("walkway")
    ys = (0, 100, 250, 300)
    # each way's carriageway (5.5 m residential, 3.5 m service) around its centreline y, at x = 100
    from shapely.geometry import Point

    on_road = [roads.covers(Point(BASE[0] + 100, BASE[1] + y)) for y in ys]
    assert on_road == [True, False, True, True]
    assert walk.is_empty
    notes = " | ".join(vm.notes)
    assert "highway=service ways below the surface" in notes and "highway=footway ways below the surface" in notes, notes


def test_an_osm_xml_with_ways_before_their_nodes_is_refused_naming_the_first_late_node(tmp_path):
    """Overpass' ``out; >; out skel`` writes the ways first; libosmium then locates none of their nodes, and the
    map read as "no roads ... (is it an OSM extract?)". The same elements nodes first read as a map."""
    import pytest

    from bevclassic.errors import InputError
    from bevclassic.vector import read_vector_map

    nodes = "".join(f"  <node id='{i}' lat='{la}' lon='{lo}' version='1'/>\n" for i, la, lo in
                    ((1, 60.17, 24.94), (2, 60.17, 24.945), (3, 60.172, 24.945), (4, 60.172, 24.94)))
    way = ("  <way id='10' version='1'>\n" + "".join(f"    <nd ref='{i}'/>\n" for i in (1, 2, 3, 4))
           + "    <tag k='highway' v='residential'/>\n  </way>\n")
    head = "<?xml version='1.0'?>\n<osm version='0.6' generator='Overpass API'>\n"
    (tmp_path / "sorted.osm").write_text(head + nodes + way + "</osm>\n")
    (tmp_path / "overpass.osm").write_text(head + way + nodes + "</osm>\n")
    assert not read_vector_map(tmp_path / "sorted.osm", "osm").area("drivable_area").is_empty
    with pytest.raises(InputError) as e:
        read_vector_map(tmp_path / "overpass.osm", "osm")
    msg = str(e.value)
    assert "overpass.osm:10:" in msg and "node 1 comes after a way" in msg and "osmium sort" in msg, msg
