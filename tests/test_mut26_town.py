"""The town generator's road network against its documentation (mut26's audit): road kinds, widths, lanes and
sidewalks, roundabout radii and spacing, junction boxes, minor roads that would cross without a junction."""
from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString

from bevclassic.synth import make_town


@pytest.fixture(scope="module")
def town():
    return make_town(7, size_m=1000.0, resolution=1.0)  # arterials of 12 m among them, many roundabouts


def _degree(town):
    return np.bincount([n for r in town.roads for n in (r.start, r.end)], minlength=len(town.nodes))


def test_road_kinds_widths_lanes_and_sidewalks(town):
    kinds = {r.kind for r in town.roads}
    assert {"arterial", "local", "lane"} <= kinds
    for r in town.roads:
        if r.kind == "arterial":
            assert r.width in (10.5, 12.0, 14.0) and r.lanes == (2 if r.width < 12 else 4)
            assert 3.0 <= r.sidewalk <= 4.0
        elif r.kind == "lane":
            assert r.width in (3.5, 4.0, 4.5) and r.lanes == 1
        else:
            assert r.lanes == 2 and (r.sidewalk == 0.0 or 2.0 <= r.sidewalk <= 3.5)
    assert any(r.kind == "arterial" and r.width == 12.0 for r in town.roads)
    minor = [r for r in town.roads if r.kind != "arterial"]
    bare = np.mean([r.sidewalk == 0.0 for r in minor])
    assert 0.05 < bare < 0.3  # ~15 % of minor roads have no sidewalk


def test_roundabouts_radii_spacing_and_arms(town):
    ring = town.roundabouts
    assert len(ring) >= 3
    for n, (outer, island) in ring.items():
        assert 13.0 <= outer <= 19.0 and 6.0 <= outer - island <= 7.5
        arms = [town.roads[i] for i in town.node_roads(n)]
        assert 3 <= len(arms) <= 5 and all(r.kind != "arterial" for r in arms)
    nodes = list(ring)
    gaps = [np.hypot(*(town.nodes[a] - town.nodes[b])) for i, a in enumerate(nodes) for b in nodes[i + 1:]]
    assert min(gaps) > 150.0


def test_junction_boxes_trim_the_roads(town):
    deg = _degree(town)
    for r in town.roads:
        for n, trim in ((r.start, r.trim[0]), (r.end, r.trim[1])):
            if deg[n] <= 2 and n not in town.roundabouts:
                assert trim == 0.0  # a bend or a dead end has no junction box
            else:
                widest = max(town.roads[i].width for i in town.node_roads(n))
                assert min(35.0, widest / 2 + 2.0) <= trim <= 35.0
                if n in town.roundabouts:
                    assert trim >= min(35.0, town.roundabouts[n][0] + 1.0)


def test_minor_roads_meet_only_at_junctions(town):
    lines = [LineString(r.points[2:-2]) for r in town.roads]
    for i, a in enumerate(town.roads):
        for j in range(i + 1, len(town.roads)):
            b = town.roads[j]
            if {a.start, a.end} & {b.start, b.end} or (a.kind == "arterial" and b.kind == "arterial"):
                continue
            assert not lines[i].intersects(lines[j]), (i, j)
