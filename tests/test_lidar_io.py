"""Point-cloud readers: fields kept exactly, truncated and mislabelled files refused.

The .pcd / .ply fixtures are written here byte by byte (not with open3d), so the reader is
checked against the file formats, not against itself.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from bevclassic.errors import InputError, MissingExtraError
from bevclassic.lidar.io import read_point_cloud

from conftest import REPO, real_data


def _sweep(n=300, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-40, 40, (n, 3)).astype(np.float32)
    inten = rng.uniform(0, 255, n).astype(np.float32)  # not whole numbers: exactness shows
    ring = rng.integers(0, 32, n).astype(np.uint16)
    return xyz, inten, ring


def _records(xyz, columns):
    """A structured array x, y, z + ``columns`` ({name: array}), little endian."""
    dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + [(k, v.dtype.newbyteorder("<")) for k, v in
                                                      columns.items()]
    rec = np.zeros(len(xyz), dt)
    rec["x"], rec["y"], rec["z"] = xyz.T
    for k, v in columns.items():
        rec[k] = v
    return rec


_PCD_TYPE = {"f": "F", "u": "U", "i": "I"}


def write_pcd(path, xyz, columns, *, data="binary", points=None):
    """A PCD v0.7 file; ``points`` overrides the declared count (a lying header)."""
    rec = _records(xyz, columns)
    names = rec.dtype.names
    n = len(rec) if points is None else points
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(rec.dtype[k].itemsize) for k in names),
        "TYPE " + " ".join(_PCD_TYPE[rec.dtype[k].kind] for k in names),
        "COUNT " + " ".join("1" for _ in names),
        f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", f"DATA {data}", ""])
    if data == "ascii":
        body = "".join(" ".join(repr(v.item()) for v in r) + "\n" for r in rec).encode()
    else:
        body = rec.tobytes()
    path.write_bytes(header.encode() + body)
    return path


_PLY_TYPE = {"<f4": "float", "<u2": "ushort", "<u1": "uchar"}


def write_ply(path, xyz, columns, *, ascii=False, vertices=None):
    rec = _records(xyz, columns)
    n = len(rec) if vertices is None else vertices
    props = [f"property {_PLY_TYPE[rec.dtype[k].str]} {k}" for k in rec.dtype.names]
    header = "\n".join(["ply", f"format {'ascii' if ascii else 'binary_little_endian'} 1.0",
                        f"element vertex {n}", *props, "end_header", ""])
    body = ("".join(" ".join(repr(v.item()) for v in r) + "\n" for r in rec).encode() if ascii
            else rec.tobytes())
    path.write_bytes(header.encode() + body)
    return path


# --- fields round-trip exactly ------------------------------------------------------------
@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_pcd_keeps_xyz_intensity_and_ring_exactly(tmp_path, data):
    pytest.importorskip("open3d")
    xyz, inten, ring = _sweep()
    p = write_pcd(tmp_path / f"s_{data}.pcd", xyz, {"intensity": inten, "ring": ring}, data=data)
    c = read_point_cloud(p)
    assert np.array_equal(c.xyz, xyz)
    assert c.intensity is not None and np.array_equal(c.intensity, inten)
    assert np.array_equal(c.ring, ring)


@pytest.mark.parametrize("ascii", [False, True])
def test_ply_keeps_xyz_and_intensity_exactly(tmp_path, ascii):
    pytest.importorskip("open3d")
    xyz, inten, _ = _sweep(seed=1)
    p = write_ply(tmp_path / "s.ply", xyz, {"intensity": inten}, ascii=ascii)
    c = read_point_cloud(p)
    assert np.array_equal(c.xyz, xyz)
    assert c.intensity is not None and np.array_equal(c.intensity, inten)


def test_rgb_is_not_intensity(tmp_path):
    pytest.importorskip("open3d")
    xyz, inten, _ = _sweep(seed=2)
    rgb = np.full(len(xyz), 0xFFFFFF, np.uint32).view(np.float32)  # white: "paint" if misread
    both = read_point_cloud(write_pcd(tmp_path / "both.pcd", xyz, {"rgb": rgb, "intensity": inten}))
    assert np.array_equal(both.intensity, inten)
    only_rgb = read_point_cloud(write_pcd(tmp_path / "rgb.pcd", xyz, {"rgb": rgb}))
    assert only_rgb.intensity is None and np.array_equal(only_rgb.xyz, xyz)


# --- lying headers and wrong formats are refused ---------------------------------------------
@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_truncated_pcd_is_refused(tmp_path, data):
    xyz, inten, _ = _sweep(500)
    p = write_pcd(tmp_path / "cut.pcd", xyz, {"intensity": inten}, data=data, points=2000)
    with pytest.raises(InputError, match="declares 2000 points") as e:
        read_point_cloud(p)
    assert e.value.file == str(p) and e.value.key == "POINTS" and "cut.pcd" in str(e.value)


def test_pcd_header_fields_must_agree(tmp_path):
    xyz, inten, _ = _sweep(100)
    p = write_pcd(tmp_path / "bad.pcd", xyz, {"intensity": inten})
    p.write_bytes(p.read_bytes().replace(b"SIZE 4 4 4 4", b"SIZE 4 4 4"))
    with pytest.raises(InputError, match="3 entries for 4 FIELDS") as e:
        read_point_cloud(p)
    assert e.value.key == "SIZE" and e.value.line == 4
    q = write_pcd(tmp_path / "wide.pcd", xyz, {"intensity": inten})
    q.write_bytes(q.read_bytes().replace(b"WIDTH 100", b"WIDTH 50"))
    with pytest.raises(InputError, match="not WIDTH x HEIGHT"):
        read_point_cloud(q)


def test_truncated_ply_is_refused(tmp_path):
    xyz, inten, _ = _sweep(500)
    for ascii in (False, True):
        p = write_ply(tmp_path / f"cut{ascii}.ply", xyz, {"intensity": inten}, ascii=ascii, vertices=2000)
        with pytest.raises(InputError, match="declares 2000 vertices") as e:
            read_point_cloud(p)
        assert e.value.file == str(p) and e.value.key == "element vertex"


def test_bin_format_override_checks_the_record_layout(tmp_path):
    xyz, inten, ring = _sweep(400)  # 400 x 20 bytes = 500 x 16 bytes: the size cannot tell
    nus = tmp_path / "a.pcd.bin"
    np.c_[xyz, inten, ring].astype("<f4").tofile(nus)
    with pytest.raises(InputError, match="likely --format nuscenes_bin") as e:
        read_point_cloud(nus, "kitti_bin")
    assert e.value.file == str(nus) and e.value.key == "lidar_format"
    kit = tmp_path / "b.bin"
    kxyz, kinten, _ = _sweep(500, seed=5)  # 500 x 16 bytes = 400 x 20 bytes
    np.c_[kxyz, kinten].astype("<f4").tofile(kit)
    with pytest.raises(InputError, match="does not look like nuscenes_bin.*likely --format kitti_bin"):
        read_point_cloud(kit, "nuscenes_bin")
    assert len(read_point_cloud(kit, "kitti_bin")) == 500
    assert np.array_equal(read_point_cloud(nus).ring, ring)


def test_open3d_missing_names_the_lidar_extra(tmp_path, monkeypatch):
    xyz, inten, _ = _sweep(100)
    p = write_pcd(tmp_path / "s.pcd", xyz, {"intensity": inten})
    monkeypatch.setitem(sys.modules, "open3d", None)  # import open3d -> ImportError
    with pytest.raises(MissingExtraError, match=r"bevclassic\[lidar\]"):
        read_point_cloud(p)


def test_default_imports_do_not_load_open3d():
    # the default preset and the lidar preset build their localizers without open3d
    code = ("import sys, bevclassic, bevclassic.dataset, bevclassic.evaluation, bevclassic.lidar\n"
            "from bevclassic.localizer import Localizer\n"
            "from bevclassic.presets import DEFAULT_PRESET, resolve\n"
            "for name in (DEFAULT_PRESET, 'lidar'):\n"
            "    Localizer(resolve(name)[1])\n"
            "assert 'open3d' not in sys.modules, 'open3d was imported'\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       env={"PYTHONPATH": str(REPO), "PATH": ""}, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


# --- the real sweeps still read -------------------------------------------------------------
def test_real_nuscenes_sweep_reads_and_refuses_kitti_override():
    sample = real_data("nuscenes-onenorth-0061", "sample")
    path = next(sample.glob("*LIDAR_TOP*.pcd.bin"))
    c = read_point_cloud(path)
    assert len(c) == 34688 and c.ring.max() == 31 and 0 <= c.intensity.min() and c.intensity.max() <= 255
    with pytest.raises(InputError, match="likely --format nuscenes_bin"):
        read_point_cloud(path, "kitti_bin")


def test_real_av2_sweeps_read():
    av2 = real_data("av2-pit-7fab2350")
    npz = read_point_cloud(av2 / "derived" / "315966265259836000.npz")
    assert len(npz) > 90_000 and npz.intensity is not None and npz.ring is not None
    pytest.importorskip("pyarrow")
    feather = read_point_cloud(av2 / "sensors" / "lidar" / "315966265259836000.feather")
    assert len(feather) == len(npz)
    assert np.allclose(feather.xyz, npz.xyz, atol=0.05) and np.array_equal(feather.intensity, npz.intensity)
