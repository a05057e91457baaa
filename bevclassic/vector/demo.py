"""A small hand-built vector map with every class, made by the toolkit (no third-party data).

A 600 m x 600 m district: two crossing avenues (four lanes, dashed lane lines, a solid
centre line), a side street, a junction with zebra crossings and stop
lines on every approach, sidewalks along all roads and a car park. ``maps/demo_town.*``
in the repository were made from it::

    bevclassic map render maps/demo_town.geojson --format geojson --res 0.5 --out maps/demo_town.png
"""
from __future__ import annotations

from .model import VectorMap, make_area, make_line

__all__ = ["demo_map"]


def demo_map() -> VectorMap:
    """The demo district as a :class:`VectorMap` (frame ``demo``, metres, origin south-west)."""
    from shapely.geometry import LineString, box

    feats = []
    cx, cy, half = 300.0, 300.0, 8.0          # junction centre, avenue half-width (4 x 4 m lanes)

    def area(poly, fid, cls, holes=()):
        f = make_area(list(poly.exterior.coords), holes, id=fid, cls=cls)
        feats.append(f)

    # avenues (east-west, north-south) and a side street to the north-east
    area(box(0, cy - half, 600, cy + half), "avenue_ew", "drivable_area")
    area(box(cx - half, 0, cx + half, 600), "avenue_ns", "drivable_area")
    area(box(cx + half, 450, 560, 456), "side_street", "drivable_area")
    # sidewalks 4 m wide along both sides of every road, interrupted at the junction
    for k, (x0, x1) in enumerate(((0, cx - half - 4), (cx + half + 4, 600))):
        area(box(x0, cy + half, x1, cy + half + 4), f"sidewalk_n{k}", "walkway")
        area(box(x0, cy - half - 4, x1, cy - half), f"sidewalk_s{k}", "walkway")
    for k, (y0, y1) in enumerate(((0, cy - half - 4), (cy + half + 4, 600))):
        area(box(cx - half - 4, y0, cx - half, y1), f"sidewalk_w{k}", "walkway")
        area(box(cx + half, y0, cx + half + 4, y1), f"sidewalk_e{k}", "walkway")
    # zebra crossings (4 m deep) just outside the junction box, stop lines 2 m before them
    d = half + 4
    area(box(cx - half, cy + d - 4, cx + half, cy + d), "zebra_n", "ped_crossing")
    area(box(cx - half, cy - d, cx + half, cy - d + 4), "zebra_s", "ped_crossing")
    area(box(cx + d - 4, cy - half, cx + d, cy + half), "zebra_e", "ped_crossing")
    area(box(cx - d, cy - half, cx - d + 4, cy + half), "zebra_w", "ped_crossing")
    s = d + 2
    feats += [make_line([(cx - half, cy + s), (cx, cy + s)], id="stop_n", cls="stop_line", width_m=0.5),
              make_line([(cx, cy - s), (cx + half, cy - s)], id="stop_s", cls="stop_line", width_m=0.5),
              make_line([(cx + s, cy), (cx + s, cy + half)], id="stop_e", cls="stop_line", width_m=0.5),
              make_line([(cx - s, cy - half), (cx - s, cy)], id="stop_w", cls="stop_line", width_m=0.5)]
    # lane lines: solid centre line, dashed lines between same-direction lanes
    for k, (a, b) in enumerate(((0, cx - s), (cx + s, 600))):
        feats.append(make_line([(a, cy), (b, cy)], id=f"centre_ew{k}", cls="divider", width_m=0.15))
        feats.append(make_line([(a, cy + 4), (b, cy + 4)], id=f"lane_ew_n{k}", cls="divider", dash_m=(3, 6)))
        feats.append(make_line([(a, cy - 4), (b, cy - 4)], id=f"lane_ew_s{k}", cls="divider", dash_m=(3, 6)))
        feats.append(make_line([(cx, a), (cx, b)], id=f"centre_ns{k}", cls="divider", width_m=0.15))
        feats.append(make_line([(cx + 4, a), (cx + 4, b)], id=f"lane_ns_e{k}", cls="divider", dash_m=(3, 6)))
        feats.append(make_line([(cx - 4, a), (cx - 4, b)], id=f"lane_ns_w{k}", cls="divider", dash_m=(3, 6)))
    # a car park south-west of the junction with a planted island (a hole)
    park = box(120, 180, 220, 260)
    area(park, "carpark", "carpark_area", holes=[list(box(160, 210, 180, 230).exterior.coords)])
    area(box(215, 260, 225, cy - half - 4), "carpark_access", "drivable_area")
    lanes = [LineString([(0, cy - 2), (600, cy - 2)]), LineString([(600, cy + 2), (0, cy + 2)]),
             LineString([(cx + 2, 0), (cx + 2, 600)]), LineString([(cx - 2, 600), (cx - 2, 0)])]
    return VectorMap(tuple(feats), frame="demo", source="demo_town", lanes=tuple(lanes))
