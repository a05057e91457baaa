"""Kill tests for mut24's never-run vector mutants (OSM01, OSM05, OSM06, OSM08-OSM12, VIO01), audited by mut25:
hand-written OSM extracts whose widths, dividers, lanes, crossings and stop lines are known."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.vector import read_vector_map


def _osm(tmp_path, nodes, ways):
    """An OSM XML: ``nodes`` {id: (x, y, tags)} in metres around test_osm's base point, ``ways`` [(id, [node
    ids], tags)]."""
    from xml.sax.saxutils import quoteattr

    from test_osm import _ll

    def tags_of(t):
        return "".join(f"<tag k='{k}' v={quoteattr(v)}/>" for k, v in t.items())

    lines = ["<?xml version='1.0' encoding='UTF-8'?>", "<osm version='0.6' generator='test'>"]
    for nid, (x, y, t) in nodes.items():
        lat, lon = _ll(x, y)
        lines.append(f"  <node id='{nid}' version='1' lat='{lat:.10f}' lon='{lon:.10f}'>{tags_of(t)}</node>")
    for wid, refs, t in ways:
        lines.append(f"  <way id='{wid}' version='1'>{''.join(f'<nd ref={chr(39)}{r}{chr(39)}/>' for r in refs)}"
                     f"{tags_of(t)}</way>")
    lines.append("</osm>")
    p = tmp_path / "t.osm"
    p.write_text("\n".join(lines) + "\n")
    return p


def _read(p):
    from test_osm import PROJ

    return read_vector_map(p, "osm", projection=PROJ)


def _box(vm, fid):
    from test_osm import BASE

    g = next(f.geometry for f in vm.features if f.id == fid)
    x0, y0, x1, y1 = g.bounds
    return x0 - BASE[0], y0 - BASE[1], x1 - BASE[0], y1 - BASE[1]


def _straight(n0, y, n=3, length=100.0):
    """``n`` nodes ids n0.. along y = ``y`` from x 0 to ``length``."""
    return {n0 + i: (length * i / (n - 1), y, {}) for i in range(n)}


def test_osm_road_widths_dividers_and_lanes(tmp_path):
    nodes = {**_straight(10, 0.0), **_straight(20, 50.0), **_straight(30, 100.0), **_straight(40, 150.0)}
    ways = [(1, [10, 11, 12], {"highway": "motorway", "lanes": "2"}),          # 2 x 3.5 m
            (2, [20, 21, 22], {"highway": "primary", "oneway": "yes"}),         # max(3.5, 0.6 x 7.0 m)
            (3, [30, 31, 32], {"highway": "residential", "lanes": "1"}),        # two-way, one lane: no centre line
            (4, [40, 41, 42], {"highway": "residential", "lanes": "2", "width": "8"})]
    vm = _read(_osm(tmp_path, nodes, ways))
    height = {w: _box(vm, f"way {w}")[3] - _box(vm, f"way {w}")[1] for w in (1, 2, 4)}
    assert height == pytest.approx({1: 7.0, 2: 4.2, 4: 8.0}, abs=0.02)
    dividers = {f.id for f in vm.of_class("divider")}
    assert "way 4.centre" in dividers and "way 3.centre" not in dividers
    # right-hand traffic on the two-way road: eastwards 2 m south of its axis, westwards 2 m north
    from test_osm import BASE

    four = [np.asarray(ln.coords) - BASE for ln in vm.lanes if abs(np.asarray(ln.coords)[0, 1] - BASE[1] - 150) < 5]
    east = [c for c in four if c[-1, 0] > c[0, 0]]
    west = [c for c in four if c[-1, 0] < c[0, 0]]
    assert len(east) == len(west) == 1
    assert east[0][:, 1].mean() == pytest.approx(148.0, abs=0.05) and west[0][:, 1].mean() == pytest.approx(152.0,
                                                                                                           abs=0.05)


def test_osm_crossings_and_stop_lines_at_their_nodes(tmp_path):
    nodes = {**_straight(10, 0.0, 5), **_straight(20, 50.0, 5), **_straight(30, 100.0, 5)}
    nodes[13] = (75.0, 0.0, {"highway": "crossing"})   # on the two-way road of width 6
    nodes[23] = (75.0, 50.0, {"highway": "stop"})      # near the end of a two-way road: approached eastwards
    nodes[33] = (75.0, 100.0, {"highway": "stop"})     # on a one-way road
    nodes[50] = (75.0, 130.0, {"highway": "stop"})     # where a third arm ends at a road: a junction
    nodes[51] = (75.0, 160.0, {})
    nodes[60] = (0.0, 130.0, {})
    nodes[61] = (150.0, 130.0, {})
    ways = [(1, [10, 11, 12, 13, 14], {"highway": "residential", "width": "6"}),
            (2, [20, 21, 22, 23, 24], {"highway": "residential", "width": "6"}),
            (3, [30, 31, 32, 33, 34], {"highway": "residential", "width": "6", "oneway": "yes"}),
            (4, [60, 50, 61], {"highway": "residential"}), (5, [51, 50], {"highway": "residential"})]
    vm = _read(_osm(tmp_path, nodes, ways))
    x0, y0, x1, y1 = _box(vm, "node 13")
    assert (x1 - x0, y0, y1) == pytest.approx((3.0, -3.25, 3.25), abs=0.02)  # the road's width + 0.25 m a side
    x0, y0, x1, y1 = _box(vm, "node 23.stop")
    assert (y0, y1) == pytest.approx((47.0, 50.0), abs=0.2)  # from the axis to the right of eastward travel
    x0, y0, x1, y1 = _box(vm, "node 33.stop")
    assert (y0, y1) == pytest.approx((97.0, 103.0), abs=0.2)  # a one-way road: across its whole width
    assert not any(f.id == "node 50.stop" for f in vm.features)
    assert any("junction" in n for n in vm.notes)


def test_a_lanelet2_file_named_osm_is_read_as_lanelet2(tmp_path):
    from bevclassic.vector.io import guess_format

    p = tmp_path / "map.osm"
    p.write_text("<?xml version='1.0'?>\n<osm version='0.6'>\n<relation id='1'><tag k='type' v='lanelet'/>"
                 "</relation>\n</osm>\n")
    plain = tmp_path / "plain.osm"
    plain.write_text("<?xml version='1.0'?>\n<osm version='0.6'>\n<node id='1' lat='49' lon='8'/>\n</osm>\n")
    assert guess_format(p) == "lanelet2" and guess_format(plain) == "osm"


def test_a_wide_line_just_outside_the_frame_or_crossing_its_edge_at_45_deg_is_drawn_whole():
    from shapely.geometry import LineString

    from bevclassic.geometry import MapFrame
    from bevclassic.vector.model import VectorMap, make_line
    from bevclassic.vector.rasterize import rasterize

    frame = MapFrame((0.0, 0.0, 20.0, 20.0), 0.5)
    # a divider 0.5 m north of the frame, 3 m wide: its southern 1 m lies on the frame's top 2 rows
    above = make_line([(0, 20.5), (20, 20.5)], id="above", cls="divider", width_m=3.0)
    # a 6 m stop line at 45 deg in through the south edge and out through the east one: both of its square ends
    # lie past the frame
    diag = make_line([(0, -10), (30, 20)], id="diag", cls="stop_line", width_m=6.0)
    r = rasterize(VectorMap((above, diag)), frame)
    assert r.layer("divider")[:2].all() and not r.layer("divider")[2:].any()
    band = LineString([(0, -10), (30, 20)]).buffer(2.6, cap_style="flat")  # 0.4 m inside its edges
    rows, cols = np.mgrid[0:40, 0:40]
    centres = np.stack([(cols + 0.5) * 0.5, 20.0 - (rows + 0.5) * 0.5], -1)
    import shapely

    inside = shapely.contains_xy(band, centres[..., 0], centres[..., 1])
    assert inside[:, -1].any() and r.layer("stop_line")[inside].all()  # the east column too
