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
        (6, [(0, 300), (200, 300)], {"highway": "residential", "layer": "-1"}),
        (7, [(0, 350), (200, 350)], {"highway": "footway", "indoor": "corridor"}),
        (8, [(0, 400), (200, 400)], {"highway": "footway", "indoor": "no"})])
    vm = read_vector_map(p, "osm", projection=PROJ)
    roads = vm.area("drivable_area")
    walk = vm.area("walkway")
    ys = (0, 100, 250, 300)
    # each way's carriageway (5.5 m residential, 3.5 m service) around its centreline y, at x = 100
    from shapely.geometry import Point

    on_road = [roads.covers(Point(BASE[0] + 100, BASE[1] + y)) for y in ys]
    assert on_road == [True, False, True, True]
    assert walk.covers(Point(BASE[0] + 100, BASE[1] + 400)) and not walk.intersects(Point(BASE[0] + 100, BASE[1] + 350))
    assert walk.intersection(Point(BASE[0] + 100, BASE[1] + 150).buffer(1)).is_empty
    notes = " | ".join(vm.notes)
    assert "highway=service ways below the surface" in notes, notes
    assert "highway=footway ways below the surface" in notes, notes


def test_an_osm_xml_with_ways_before_their_nodes_reads_as_the_same_elements_nodes_first(tmp_path):
    """Overpass' ``out; >; out skel`` writes the ways first; libosmium then located none of their nodes, and the
    map read as "no roads ... (is it an OSM extract?)"; session 25 refused it naming the first late node and
    `osmium sort`. probe26: a first pass of the nodes fills the location index, and it reads as the sorted file."""
    from bevclassic.vector import read_vector_map

    nodes = "".join(f"  <node id='{i}' lat='{la}' lon='{lo}' version='1'/>\n" for i, la, lo in
                    ((1, 60.17, 24.94), (2, 60.17, 24.945), (3, 60.172, 24.945), (4, 60.172, 24.94)))
    way = ("  <way id='10' version='1'>\n" + "".join(f"    <nd ref='{i}'/>\n" for i in (1, 2, 3, 4))
           + "    <tag k='highway' v='residential'/>\n  </way>\n")
    head = "<?xml version='1.0'?>\n<osm version='0.6' generator='Overpass API'>\n"
    (tmp_path / "sorted.osm").write_text(head + nodes + way + "</osm>\n")
    (tmp_path / "overpass.osm").write_text(head + way + nodes + "</osm>\n")
    road = read_vector_map(tmp_path / "sorted.osm", "osm").area("drivable_area")
    assert road.area > 4000 and read_vector_map(tmp_path / "overpass.osm", "osm").area("drivable_area").equals(road)


def _london(tmp_path):
    """A London street (x eastwards) with a stop node, direction=forward (traffic going east stops there)."""
    body = ("<?xml version='1.0'?>\n<osm version='0.6'>\n"
            "  <node id='1' lat='51.5000' lon='-0.1300' version='1'/>\n"
            "  <node id='2' lat='51.5000' lon='-0.1291' version='1'>\n    <tag k='highway' v='stop'/>\n"
            "    <tag k='direction' v='forward'/>\n  </node>\n"
            "  <node id='3' lat='51.5000' lon='-0.1280' version='1'/>\n"
            "  <way id='10' version='1'>\n    <nd ref='1'/>\n    <nd ref='2'/>\n    <nd ref='3'/>\n"
            "    <tag k='highway' v='residential'/>\n  </way>\n</osm>\n")
    p = tmp_path / "london.osm"
    p.write_text(body)
    return p


def test_a_left_hand_country_s_stop_line_is_on_the_left_half_and_the_cli_can_say_so(tmp_path, capsys):
    """Eastbound traffic keeps left in London: its stop line is on the north half of the carriageway. The file
    does not say so; --driving-side left does (map info and render), and map info says which side it took."""
    from bevclassic.cli import main
    from bevclassic.vector import read_vector_map

    src = _london(tmp_path)
    north = {}
    for side in ("right", "left"):
        m = read_vector_map(src, "osm", driving_side=side)
        stop = [f for f in m.features if f.cls == "stop_line"][0].geometry
        cy = m.area("drivable_area").centroid.y
        north[side] = (stop.bounds[1] - cy, stop.bounds[3] - cy)
    assert north["right"][1] < 0.5 and north["left"][0] > -0.5, north
    assert main(["map", "info", str(src), "--driving-side", "left"]) == 0
    assert "traffic taken as left-hand" in capsys.readouterr().out
    assert main(["map", "info", str(src)]) == 0
    assert "traffic taken as right-hand" in capsys.readouterr().out
    out = tmp_path / "l.png"
    assert main(["map", "render", str(src), "--out", str(out), "--no-preview", "--driving-side", "left"]) == 0
    assert out.is_file()


def test_driving_side_is_a_usage_error_on_a_map_whose_lanes_carry_their_direction(tmp_path, capsys):
    from bevclassic.cli import main

    src = tmp_path / "m.geojson"
    src.write_text('{"type": "FeatureCollection", "features": []}')
    assert main(["map", "info", str(src), "--driving-side", "left"]) == 2
    assert "--driving-side applies to OpenStreetMap maps" in capsys.readouterr().err


def test_dataset_from_map_takes_the_driving_side_of_an_osm_map(tmp_path):
    """from-map's lanes (where it puts the vehicles) and stop lines follow --driving-side; its lanes of a two-way
    street keep to that side of the centreline."""
    import json

    from bevclassic.cli import main

    src = _london(tmp_path)
    ys = {}
    for side in ("right", "left"):
        out = tmp_path / side
        assert main(["dataset", "from-map", str(src), "--samples", "4", "--out", str(out), "--seed", "3"]
                    + ["--driving-side", side]) == 0
        poses = [json.loads(line)["pose"] for line in (out / "samples.jsonl").read_text().splitlines()]
        # eastbound vehicles (yaw near 0) drive south of the centreline on the right, north on the left
        ys[side] = [p["y"] for p in poses if abs(p["yaw"]) < 1.0]
    assert ys["right"] and ys["left"], ys
    assert max(ys["right"]) < min(ys["left"]), ys


def test_validate_asks_about_a_camera_under_the_road_and_a_k_kept_for_a_resized_image():
    """The real nuScenes rig passes; its T_ego_cam given the other way round (ego -> camera) puts CAM_FRONT 1.69 m
    under the road, and its K kept for images resized to 1280 x 720 puts cx at 64 % of the width: each is asked
    about (fusion localized those 86 m and 152 m off, validate said nothing)."""
    import json

    import numpy as np
    from conftest import real_data

    from bevclassic.camera.rig import Camera, mounting_problem, principal_point_problem

    calib = json.loads((real_data("nuscenes-onenorth-0061", "sample") / "calib_pose.json").read_text())
    for name, c in calib["cameras"].items():
        cam = Camera(name, np.array(c["cam2img"]), np.array(c["cam2ego"]), (c["width"], c["height"]))
        assert mounting_problem(cam.T_ego_cam) is None and principal_point_problem(cam) is None, name
    c = calib["cameras"]["CAM_FRONT"]
    inverted = np.linalg.inv(np.array(c["cam2ego"]))
    msg = mounting_problem(inverted)
    assert msg is not None and f"{-inverted[2, 3]:.2f} m below the ground" in msg, msg
    assert 1.6 < -inverted[2, 3] < 1.8
    small = Camera("CAM_FRONT", np.array(c["cam2img"]), np.array(c["cam2ego"]), (1280, 720))
    msg = principal_point_problem(small)
    assert msg is not None and "64 % of its width" in msg, msg


def test_top_k_margin_1_aligns_every_candidate_even_at_a_margin_of_1():
    """"1 = always": a coarse margin is clipped to [0, 1] and is exactly 1 when nothing outside the best cell's
    block scores above 0; such a query aligned one candidate of top_k 3 (mut25)."""
    from types import SimpleNamespace as NS

    from bevclassic import localizer as L
    from bevclassic.geometry import Pose2D
    from bevclassic.stages import Alignment, Candidate

    asked = []

    class Aligner:
        def align(self, q, w, g, c):
            asked.append(c.cell)
            return Alignment(Pose2D(0.0, 0.0, 0.0), True, confidence=0.5)

    for margin_cfg, margin, want in ((1.0, 0.99, 3), (1.0, 1.0, 3), (0.5, 1.0, 1), (0.5, 0.2, 3)):
        asked.clear()
        cfg = L.LocalizerConfig.from_mapping({"top_k": 3, "distinct_radius": 0, "top_k_margin": margin_cfg})
        cands = [Candidate((0, 0), 0.9), Candidate((4, 4), 0.0), Candidate((8, 8), -0.1)]
        L.align_candidates(Aligner(), None, None, None, NS(margin=margin, candidates=cands), cfg)
        assert len(asked) == want, (margin_cfg, margin, asked)


def test_the_command_line_fixes_glibc_s_malloc_thresholds_in_its_own_process_only():
    """A fresh interpreter: importing bevclassic and localizing leaves the allocator alone; the CLI's main fixes
    the thresholds (where glibc is), and an environment that sets them itself is respected."""
    import os
    import subprocess
    import sys

    import pytest

    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's mallopt is Linux-only")
    code = ("import bevclassic, bevclassic._malloc as m; a = m._set; "
            "from bevclassic.cli import main; main(['presets', '--json']); print('RESULT', a, m._set)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "RESULT False True" in out.stdout, out.stdout[-300:]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env=dict(env, MALLOC_MMAP_THRESHOLD_="1048576"))
    assert "RESULT False False" in out.stdout, out.stdout[-300:]


def test_the_pcd_files_pcl_writes_with_two_padding_fields_read_with_their_values(tmp_path):
    """PCL writes a PointXYZI cloud as ``FIELDS x y z _ intensity _`` (each gap a "_" of SIZE 1, COUNT its bytes):
    read before the padding check of session 25, refused by it (review25); open3d reads it right."""
    import numpy as np

    from bevclassic.lidar.io import read_point_cloud

    rng = np.random.default_rng(0)
    n = 500
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("p1", "u1", 4), ("intensity", "<f4"), ("p2", "u1", 12)])
    r = np.zeros(n, dt)
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    r["x"], r["y"], r["z"] = xyz.T
    r["intensity"] = rng.uniform(0, 255, n).astype(np.float32)
    h = (f"VERSION 0.7\nFIELDS x y z _ intensity _\nSIZE 4 4 4 1 4 1\nTYPE F F F U F U\nCOUNT 1 1 1 4 1 12\n"
         f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    (tmp_path / "pcl_xyzi.pcd").write_bytes(h.encode() + r.tobytes())
    cloud = read_point_cloud(tmp_path / "pcl_xyzi.pcd")
    assert np.array_equal(cloud.xyz, xyz) and np.array_equal(cloud.intensity, r["intensity"])
    # and with a ring: a Velodyne PointXYZIR ("x y z _ intensity ring _")
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("p1", "u1", 4), ("intensity", "<f4"),
                   ("ring", "<u2"), ("p2", "u1", 10)])
    q = np.zeros(n, dt)
    q["x"], q["y"], q["z"] = xyz.T
    q["intensity"], q["ring"] = r["intensity"], np.arange(n) % 32
    h = (f"VERSION 0.7\nFIELDS x y z _ intensity ring _\nSIZE 4 4 4 1 4 2 1\nTYPE F F F U F U U\n"
         f"COUNT 1 1 1 4 1 1 10\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    (tmp_path / "pcl_xyzir.pcd").write_bytes(h.encode() + q.tobytes())
    cloud = read_point_cloud(tmp_path / "pcl_xyzir.pcd")
    assert np.array_equal(cloud.xyz, xyz) and np.array_equal(cloud.ring, np.arange(n) % 32)


def test_a_folder_holding_only_a_render_s_lock_counts_as_empty(tmp_path):
    """map render leaves its lock (.NAME.png.lock) on purpose; with the render removed, its folder is empty to
    the other commands, as the README says of every lock left behind (review25: synth refused it)."""
    from test_mut24_vector import _osm_file

    from bevclassic.cli import main

    src = _osm_file(tmp_path, [(1, [(0, 0), (200, 0)], {"highway": "residential"})])
    out = tmp_path / "rr"
    assert main(["map", "render", str(src), "--out", str(out / "m.png"), "--res", "1", "--no-preview"]) == 0
    (out / "m.png").unlink()
    (out / "m.json").unlink()
    assert [p.name for p in out.iterdir()] == [".m.png.lock"]
    assert main(["synth", "--out", str(out), "--samples", "1", "--seed", "1", "--no-picture", "-q"]) == 0
    assert (out / "dataset.json").is_file()


def test_a_lanelet2_way_without_an_id_is_named_as_such_not_as_a_repeat_of_id_none(tmp_path):
    import pytest

    from bevclassic.errors import InputError
    from bevclassic.vector import read_vector_map

    p = tmp_path / "ll.osm"
    p.write_text("<?xml version='1.0'?>\n<osm version='0.6'>\n"
                 "  <node id='1' lat='49.0' lon='8.4'/>\n  <node id='2' lat='49.0' lon='8.401'/>\n"
                 "  <way><nd ref='1'/><nd ref='2'/><tag k='type' v='line_thin'/></way>\n"
                 "  <way><nd ref='1'/><nd ref='2'/><tag k='type' v='curbstone'/></way>\n</osm>\n")
    with pytest.raises(InputError, match="a way needs an id") as e:
        read_vector_map(p, "lanelet2")
    assert "None" not in str(e.value)


def test_bev_s_lidar_format_choices_are_the_reader_s():
    """cli/bev.py copies the reader's formats as a literal (its --help imports no reader): a format added to one
    only would be refused by `bev --format` (review25)."""
    from bevclassic.cli.bev import LIDAR_FORMATS as CLI
    from bevclassic.lidar.io import LIDAR_FORMATS

    assert CLI == LIDAR_FORMATS


def test_a_lanelet2_crossing_without_subtype_between_zebra_lines_is_road_and_crossing_but_no_lane(tmp_path):
    """A crosswalk drawn as a lanelet of no subtype bounded by zebra markings (hand-made JOSM maps) runs across the
    carriageway: its area is road and crossing, but from-map must not put vehicles on it (review25)."""
    from test_fix25 import _lanelet_osm

    from bevclassic.vector.lanelet2 import read_lanelet2

    p = _lanelet_osm(tmp_path / "z.osm", {"type": "lanelet"})
    text = p.read_text().replace("<tag k='type' v='line_thin'/>", "<tag k='type' v='zebra_marking'/>")
    p.write_text(text)
    m = read_lanelet2(p)
    assert m.area("ped_crossing").area > 700 and m.area("drivable_area").area > 700
    assert len(m.lanes) == 0
    plain = read_lanelet2(_lanelet_osm(tmp_path / "l.osm", {"type": "lanelet"}))
    assert len(plain.lanes) == 1


def test_the_av2_builder_names_the_pose_file_it_read(tmp_path, monkeypatch):
    """Without pyarrow the poses come from derived/sweep_poses.json; an error about a pose named the feather's
    tx_m column all the same (review25)."""
    import shutil

    from conftest import real_data

    import bevclassic.builders.av2 as A

    log = real_data("av2-pit-7fab2350")
    assert A.av2_poses_file(log).name == "city_SE3_egovehicle.feather"
    monkeypatch.setattr(A, "_pyarrow_feather", lambda: None)
    assert A.av2_poses_file(log) == log / "derived" / "sweep_poses.json"
    assert len(A.read_av2_poses(log)) > 0
    bare = tmp_path / "log"
    bare.mkdir()
    shutil.copy(log / "city_SE3_egovehicle.feather", bare)
    import pytest

    from bevclassic.errors import InputError

    with pytest.raises(InputError, match="no ego poses"):
        A.read_av2_poses(bare)


def test_a_sweep_without_ground_says_why_nothing_was_observed(tmp_path, capsys):
    """Its BEV is blanked (fix25); the BEV's notes and `bev` say why, where it had said only "observed 0 m2"
    (review25). The real sweep keeps no note."""
    import numpy as np
    from conftest import real_data

    from bevclassic.cli import main
    from bevclassic.lidar.bev import lidar_bev
    from bevclassic.lidar.io import PointCloud

    z = np.load(real_data("av2-pit-7fab2350") / "derived" / "315966265259836000.npz")
    xyz, inten = z["xyz"], z["intensity"].astype(np.float32)
    assert lidar_bev(PointCloud(xyz, inten)).notes == ()
    high = xyz[:, 2] > 2.0
    bev = lidar_bev(PointCloud(xyz[high], inten[high]))
    assert len(bev.notes) == 1 and "no ground found" in bev.notes[0] and "m above the sensor" in bev.notes[0]
    np.savez(tmp_path / "high.npz", xyz=xyz[high], intensity=inten[high])
    assert main(["bev", str(tmp_path / "high.npz"), "--out", str(tmp_path / "b")]) == 0
    assert "note      no ground found" in capsys.readouterr().out
