"""Session 19, lead: defects probe19 found and left (point-cloud intensity) and bev's --T."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


def _sweep(n=400, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-20, 20, (n, 4)).astype(np.float32)
    pts[:, 2] = 0.0
    pts[:, 3] = 0.5
    return pts


def test_negative_intensities_are_refused_in_every_format(tmp_path):
    """.bin records with a negative intensity were refused, an .npy / .npz / structured array with the
    same values taken (a signed column or another quantity read as return strength)."""
    from bevclassic.errors import InputError
    from bevclassic.lidar.io import read_point_cloud

    pts = _sweep()
    pts[:5, 3] = -3.0
    np.save(tmp_path / "a.npy", pts)
    np.savez(tmp_path / "b.npz", xyz=pts[:, :3], intensity=pts[:, 3])
    rec = np.zeros(len(pts), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
    for i, k in enumerate("xyz"):
        rec[k] = pts[:, i]
    rec["intensity"] = pts[:, 3]
    np.save(tmp_path / "c.npy", rec)
    for name in ("a.npy", "b.npz", "c.npy"):
        with pytest.raises(InputError) as e:
            read_point_cloud(tmp_path / name)
        text = str(e.value)
        assert name in text and "intensity" in text and "5 of 400 intensities are outside 0..65535" in text, text
    pts[:5, 3] = 0.5  # the same sweep with proper intensities reads
    np.save(tmp_path / "ok.npy", pts)
    cloud = read_point_cloud(tmp_path / "ok.npy")
    assert len(cloud.xyz) == 400 and np.allclose(cloud.intensity, 0.5)


def test_a_structured_array_field_named_i_is_intensity(tmp_path):
    """pypcd / PCL exports name the return strength 'i' as often as 'intensity': it was dropped."""
    from bevclassic.lidar.io import read_point_cloud

    pts = _sweep()
    pts[:, 3] = np.linspace(0, 200, len(pts))
    rec = np.zeros(len(pts), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("i", "f4")])
    for i, k in enumerate("xyz"):
        rec[k] = pts[:, i]
    rec["i"] = pts[:, 3]
    np.save(tmp_path / "s.npy", rec)
    cloud = read_point_cloud(tmp_path / "s.npy")
    assert cloud.intensity is not None and np.allclose(cloud.intensity, pts[:, 3])


def test_bev_T_takes_a_json_file_and_names_the_option(tmp_path, capsys):
    """--T's help read as if a JSON file were taken, but a file was 'not valid JSON: Expecting value'; a
    bad matrix was named as the dataset's key sensors.T_ego_lidar, not the option."""
    from bevclassic.cli import main

    _sweep().tofile(tmp_path / "a.bin")
    shift = [[1, 0, 0, 2.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    (tmp_path / "T.json").write_text(json.dumps(shift))
    base = ["bev", str(tmp_path / "a.bin"), "--format", "kitti_bin", "-q"]
    assert main(base + ["--out", str(tmp_path / "f"), "--T", str(tmp_path / "T.json")]) == 0
    assert main(base + ["--out", str(tmp_path / "t"), "--T", json.dumps(shift)]) == 0
    assert (tmp_path / "f" / "bev.png").read_bytes() == (tmp_path / "t" / "bev.png").read_bytes()
    assert main(base + ["--out", str(tmp_path / "n")]) == 0
    assert (tmp_path / "n" / "bev.png").read_bytes() != (tmp_path / "t" / "bev.png").read_bytes()  # the shift applied
    capsys.readouterr()
    transposed = [list(r) for r in zip(*shift)]
    (tmp_path / "bad.json").write_text(json.dumps(transposed))
    assert main(base + ["--out", str(tmp_path / "b"), "--T", str(tmp_path / "bad.json")]) == 1
    err = capsys.readouterr().err
    assert f"{tmp_path / 'bad.json'}: last row is" in err and "sensors.T_ego_lidar" not in err, err
    assert main(base + ["--out", str(tmp_path / "r"), "--T", "[[1, 2], [3]]"]) == 2  # a usage error (probe26)
    assert "--T: must be a finite 4x4 matrix of numbers" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["geojson", "lanelet2"])
def test_a_map_file_over_the_size_limit_is_refused_before_it_is_parsed(tmp_path, monkeypatch, fmt):
    """A JSON map or Lanelet2 XML is parsed whole (~10x its size in memory): one of gigabytes exhausted
    the machine before anything was said. Over the limit it is refused, naming the file and how to
    raise the limit; under it, it reads."""
    from bevclassic.errors import InputError
    from bevclassic.vector.io import read_vector_map

    if fmt == "geojson":
        path = tmp_path / "m.geojson"
        square = [[1000, 1000], [1060, 1000], [1060, 1060], [1000, 1060], [1000, 1000]]
        feats = [{"type": "Feature", "properties": {"layer": "drivable_area"},
                  "geometry": {"type": "Polygon", "coordinates": [square]}}]
        # metres (coordinates beyond lon/lat range), padded past the small limit below
        path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}) + " " * 300_000)
    else:
        import os
        import shutil

        src = Path(os.environ.get("BEVCLASSIC_DATA", "../shared/data")) / "lanelet2-karlsruhe" / "mapping_example.osm"
        if not src.is_file():
            pytest.skip(f"{src} not found (set BEVCLASSIC_DATA)")
        path = tmp_path / "m.osm"
        shutil.copy(src, path)
    monkeypatch.setenv("BEVCLASSIC_MAX_MAP_FILE_MB", "0.1")
    with pytest.raises(InputError) as e:
        read_vector_map(path, fmt)
    assert str(path) in str(e.value) and "BEVCLASSIC_MAX_MAP_FILE_MB" in str(e.value), e.value
    monkeypatch.setenv("BEVCLASSIC_MAX_MAP_FILE_MB", "64")
    assert read_vector_map(path, fmt) is not None


def test_coarse_probe_counts_what_eval_retrieves(tmp_path, capsys):
    """eval/coarse_probe.py's top-1x1 / top-3x3 are eval's: its retrieval (a view of the map's index) gives
    each sample the top-1 cell Localizer.localize_sample reports."""
    from _eval_modules import load_eval

    from bevclassic.dataset import Dataset
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth import write_dataset

    probe = load_eval("coarse_probe")
    write_dataset(tmp_path / "d", seed=9, samples=4, level="noisy")
    ds = Dataset(tmp_path / "d")
    loc = Localizer(resolve("fast")[1])
    top1 = top3 = 0
    for s in ds:
        cell, truth = loc.localize_sample(ds, s).cell, ds.grid(s).cell_of(s.pose.xy)
        top1 += tuple(cell) == tuple(truth)
        # the format's rule written out, not SearchGrid.cells_within (the probe's own helper: no oracle of it)
        top3 += abs(cell[0] - truth[0]) <= 1 and abs(cell[1] - truth[1]) <= 1
    assert probe.main([str(tmp_path / "d"), "--variants", "{}"]) == 0
    assert f"{{}}: n 4, top-1x1 {top1}, top-3x3 {top3}," in capsys.readouterr().out
