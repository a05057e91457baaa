"""Kill tests for the vector-map reader mutants of the mut24 audit (/work/wt/mut24_findings.md): small
hand-written map files whose features, widths, dashes and lanes are known."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.vector import read_vector_map


def _pt(x, y):
    return {"x": x, "y": y, "z": 0.0}


def test_av2_lane_marks_give_the_divider_width_and_dashes_of_their_type(tmp_path):
    """AV01-AV03: a DOUBLE_* mark is drawn 0.4 m wide (single marks 0.15 m), DOUBLE_DASH_* and DASHED_* are
    dashed, SOLID and DOUBLE_SOLID are not, and NONE / UNKNOWN draw no divider at all."""
    marks = {"1": ("DOUBLE_SOLID_YELLOW", "DASHED_WHITE"), "2": ("DOUBLE_DASH_WHITE", "SOLID_WHITE"),
             "3": ("UNKNOWN", "NONE")}
    lanes = {}
    for k, (left, right) in marks.items():
        y = 10.0 * int(k)
        lanes[k] = {"id": int(k), "lane_type": "VEHICLE", "left_lane_boundary": [_pt(0, y + 3.5), _pt(50, y + 3.5)],
                    "left_lane_mark_type": left, "right_lane_boundary": [_pt(0, y), _pt(50, y)],
                    "right_lane_mark_type": right}
    d = {"drivable_areas": {"1": {"id": 1, "area_boundary": [_pt(0, 0), _pt(50, 0), _pt(50, 40), _pt(0, 40)]}},
         "lane_segments": lanes}
    p = tmp_path / "log_map_archive_marks.json"
    p.write_text(json.dumps(d))
    vm = read_vector_map(p)
    got = {f.id: (f.width_m, f.dash_m) for f in vm.of_class("divider")}
    assert got == {"lane_segments.1.left": (0.4, None), "lane_segments.1.right": (0.15, (3.0, 9.0)),
                   "lane_segments.2.left": (0.4, (3.0, 9.0)), "lane_segments.2.right": (0.15, None)}
    assert len(vm.lanes) == 3
