"""Session 26, tidy26: behaviours a fold of a repeated check keeps or pins (eval/results/tidy26_notes.md)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from bevclassic.errors import InputError

sys.path.insert(0, str(Path(__file__).parent))


# --- item 3: quaternion_matrix is the builders' one zero-quaternion check ------------------------------------
def _nuscenes_with_rotation(tmp_path, rotation):
    from test_builders import write_nuscenes_fixture

    root = tmp_path / "nus"
    write_nuscenes_fixture(root)
    p = root / "v1.0-trainval" / "ego_pose.json"
    rows = json.loads(p.read_text())
    rows[0]["rotation"] = rotation
    p.write_text(json.dumps(rows))
    return root


@pytest.mark.parametrize("rotation", [[0, 0, 0, 0], [0.0, -0.0, 0.0, 0.0], [1e-170, 0.0, 0.0, 1e-170]])
def test_nuscenes_quaternion_without_length_is_named(tmp_path, rotation):
    """A quaternion whose squares underflow has no length to normalise either: it was quaternion_matrix's bare
    ValueError (a traceback), the builder's own all-zeros test letting it through."""
    from bevclassic.builders import build_nuscenes

    with pytest.raises(InputError, match=r"is a zero quaternion .*: no rotation") as e:
        build_nuscenes(_nuscenes_with_rotation(tmp_path, rotation), tmp_path / "ds")
    assert e.value.file.endswith("ego_pose.json") and e.value.key == "ego_pose(ego_scene-0003_s0).rotation"
    assert not (tmp_path / "ds" / "samples.jsonl").exists()


def test_av2_quaternion_without_length_is_named(tmp_path):
    """The same in the AV2 pose feather: the first such row of the file (not the sweep's) is named, by timestamp."""
    pa = pytest.importorskip("pyarrow")
    pf = pytest.importorskip("pyarrow.feather")
    from conftest import real_data

    from bevclassic.builders.av2 import read_av2_poses

    src = Path(real_data("av2-pit-7fab2350"))
    t = pf.read_table(src / "city_SE3_egovehicle.feather")
    cols = {k: t.column(k).to_numpy().copy() for k in t.column_names}
    for q in ("qw", "qx", "qy", "qz"):
        cols[q][[7, 40]] = 1e-170
    log = tmp_path / "log"
    log.mkdir()
    pf.write_feather(pa.table(cols), log / "city_SE3_egovehicle.feather")
    with pytest.raises(InputError, match=f"the pose of timestamp {int(cols['timestamp_ns'][7])} has a zero "
                                         "quaternion: no rotation") as e:
        read_av2_poses(log)
    assert e.value.file.endswith("city_SE3_egovehicle.feather") and e.value.key == "qw"
    cols["qw"][[7, 40]] = 1.0  # a unit quaternion again: read, and the same matrix as the real row's
    pf.write_feather(pa.table(cols), log / "city_SE3_egovehicle.feather")
    assert np.allclose(read_av2_poses(log)[int(cols["timestamp_ns"][7])][:3, :3], np.eye(3))


# --- item 4: the Lanelet2 reader's ids held by its records; an element deleted in the editor is none of them -----
@pytest.mark.parametrize("extra, element", [
    ("  <node id='2' lat='49.01' lon='8.45'/>\n", "node 2"),
    ("  <way id='10'>\n    <nd ref='1'/>\n    <nd ref='3'/>\n    <tag k='type' v='virtual'/>\n  </way>\n", "way 10"),
    ("  <relation id='100'>\n    <tag k='type' v='regulatory_element'/>\n  </relation>\n", "relation 100"),
])
def test_lanelet2_an_id_deleted_first_then_given_again_reads(tmp_path, extra, element):
    """The first element of an id deleted (JOSM's action='delete'), the second live: no repeat, and the live one is
    the one read (test_fix25 has the other order)."""
    from test_fix25 import _lanelet_osm

    from bevclassic.vector.lanelet2 import _read_elements

    path = _lanelet_osm(tmp_path / "dup.osm", extra=extra)
    tag, eid = element.split()
    text = path.read_text()
    path.write_text(text.replace(f"<{tag} id='{eid}'", f"<{tag} id='{eid}' action='delete'", 1))
    (ids, lats, lons), ways, relations, deleted = _read_elements(path)
    assert deleted == 1
    if tag == "node":
        assert ids.count("2") == 1 and (lats[ids.index("2")], lons[ids.index("2")]) == (49.01, 8.45)
    elif tag == "way":
        assert ways["10"] == ({"type": "virtual"}, ["1", "3"])
    else:  # the extra one comes first in this file, before the lanelet
        assert relations["100"] == ({"type": "lanelet", "subtype": "road"},
                                    [("left", "11", "way"), ("right", "10", "way")])


# --- item 5: GeoJSON positions checked once, a position where a list of them belongs named by its own key --------
@pytest.mark.parametrize("coords, key, got", [
    ([[8.40, 49.0], [8.401, "49"]], "features[0].geometry.coordinates[1]", "[8.401, '49']"),
    ([[8.40, 49.0], [8.401]], "features[0].geometry.coordinates[1]", "[8.401]"),
    ([8.40, float("nan")], "features[0].geometry.coordinates", "[8.4, nan]"),
    ([[[8.40, 49.0], [8.401, 49.0]], [["8.4", 49.001], [8.401, 49.001]]], "features[0].geometry.coordinates[1][0]",
     "['8.4', 49.001]"),
    ([[8.40, 49.0], [[8.401, True], [8.402, 49.0]]], "features[0].geometry.coordinates[1]", "[[8.401, True]"),
])
def test_geojson_bad_position_in_degrees_named(tmp_path, coords, key, got):
    from bevclassic.vector.geojson import read_geojson

    gtype = "MultiLineString" if isinstance(coords[0], list) and isinstance(coords[0][0], list) else "LineString"
    line = {"type": "LineString", "coordinates": [[8.41, 49.0], [8.412, 49.0]]}
    feats = [{"type": "Feature", "properties": {"layer": "divider"}, "geometry": g}
             for g in ({"type": gtype, "coordinates": coords}, line)]  # the bad one first
    p = tmp_path / "m.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "EPSG:4326"}},
                             "features": feats}))
    with pytest.raises(InputError, match="a position must be \\[x, y\\] finite numbers, got ") as e:
        read_geojson(p)
    assert e.value.key == key and got in str(e.value), str(e.value)


# --- item 7: as_query checks the query's resolution (localize's query_resolution), once ---------------------------
@pytest.mark.parametrize("value", ["0.5", True, -0.5, float("nan"), 0])
@pytest.mark.parametrize("raster", [False, True])
def test_as_query_refuses_a_bad_resolution_as_localize_names_it(value, raster):
    import bevclassic as bc
    from bevclassic.raster import BEVRaster

    bits = np.zeros((200, 200), np.uint8)
    query = bc.as_query(bits) if raster else bits
    assert isinstance(query, BEVRaster) == raster
    with pytest.raises(ValueError, match=r"^query_resolution must be a positive finite number \(metres per query "
                                         r"pixel\), got " + __import__("re").escape(repr(value)) + "$"):
        bc.as_query(query, resolution=value)


# --- while there: a sweep without a pose names the file the poses were read from --------------------------------
def test_av2_sweep_without_a_pose_names_the_derived_poses_where_they_were_read(tmp_path, monkeypatch):
    """Without pyarrow the poses come from derived/sweep_poses.json (av2_poses_file); a sweep it holds no pose for
    was said to lack one in city_SE3_egovehicle.feather, a file that was not read."""
    import os

    from conftest import real_data

    import bevclassic.builders.av2 as av2

    src = Path(real_data("av2-pit-7fab2350"))
    log = tmp_path / "log"
    (log / "derived").mkdir(parents=True)
    for name in ("map", "sensors"):
        os.symlink(src / name, log / name)
    os.symlink(src / "city_SE3_egovehicle.feather", log / "city_SE3_egovehicle.feather")
    poses = json.loads((src / "derived" / "sweep_poses.json").read_text())
    del poses["sweeps"]["315966265259836000"]  # the first sweep: its neighbour is 100 ms away
    (log / "derived" / "sweep_poses.json").write_text(json.dumps(poses))
    monkeypatch.setattr(av2, "_pyarrow_feather", lambda: None)  # the av2 extra not installed
    with pytest.raises(InputError, match="no ego pose within 50 ms of sweep 315966265259836000") as e:
        av2.build_av2(log, tmp_path / "ds")
    assert e.value.file == str(log / "derived" / "sweep_poses.json") and e.value.key == "sweeps"
