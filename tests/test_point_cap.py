"""A point cloud promising more points than $BEVCLASSIC_MAX_POINTS is refused before it is read,
naming the file, the field that promises them, the limit and how to raise it."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.errors import InputError
from bevclassic.lidar import io as LIO
from bevclassic.lidar.io import read_point_cloud

from test_lidar_io import _sweep, write_pcd, write_ply


@pytest.fixture(autouse=True)
def _no_override():
    LIO.set_max_points(None)
    yield
    LIO.set_max_points(None)


def _refused(path, field, n, limit, fmt=None):
    with pytest.raises(InputError) as e:
        read_point_cloud(path, fmt)
    msg = str(e.value)
    assert e.value.file == str(path) and e.value.key == field, msg
    assert f"{n:,}" in msg and f"limit of {limit:,} points" in msg and LIO.MAX_POINTS_ENV in msg, msg
    return e.value


@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_pcd_header_promising_too_many_points_is_refused_before_reading(tmp_path, data):
    xyz, inten, _ = _sweep(300)
    # 600 million points declared over 300 records: refused by the default cap from the header alone
    lying = write_pcd(tmp_path / "big.pcd", xyz, {"intensity": inten}, data=data, points=600_000_000)
    err = _refused(lying, "POINTS", 600_000_000, LIO.DEFAULT_MAX_POINTS)
    assert err.line == 10  # the POINTS line of the header


def test_ply_header_promising_too_many_vertices_is_refused(tmp_path):
    xyz, inten, _ = _sweep(300)
    lying = write_ply(tmp_path / "big.ply", xyz, {"intensity": inten}, vertices=400_000_000)
    err = _refused(lying, "element vertex", 400_000_000, LIO.DEFAULT_MAX_POINTS)
    assert err.line == 3


def test_every_format_honours_a_lowered_cap_and_reads_at_it(tmp_path, monkeypatch):
    xyz, inten, ring = _sweep(300)
    import importlib.util

    files = {}
    if importlib.util.find_spec("open3d") is not None:  # .pcd / .ply are read with it; the rest without
        files["POINTS"] = write_pcd(tmp_path / "s.pcd", xyz, {"intensity": inten})
        files["element vertex"] = write_ply(tmp_path / "s.ply", xyz, {"intensity": inten})
    rec = np.column_stack([xyz, inten, ring.astype(np.float32)]).astype("<f4")
    rec.tofile(tmp_path / "s.pcd.bin")
    files["file size"] = tmp_path / "s.pcd.bin"
    np.save(tmp_path / "s.npy", rec[:, :4])
    files["shape"] = tmp_path / "s.npy"
    np.savez(tmp_path / "s.npz", xyz=xyz, intensity=inten)
    files["xyz"] = tmp_path / "s.npz"
    if importlib.util.find_spec("pyarrow") is not None:
        import pyarrow as pa
        import pyarrow.feather as feather

        feather.write_feather(pa.table({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": inten}),
                              str(tmp_path / "s.feather"))
        files["rows"] = tmp_path / "s.feather"
    monkeypatch.setenv(LIO.MAX_POINTS_ENV, "299")
    for field, path in files.items():
        _refused(path, field, 300, 299)
    monkeypatch.setenv(LIO.MAX_POINTS_ENV, "300")  # at the cap: read as before
    for path in files.values():
        cloud = read_point_cloud(path)
        np.testing.assert_array_equal(cloud.xyz, xyz)
    # the setter wins over the environment
    LIO.set_max_points(100)
    _refused(files["shape"], "shape", 300, 100)
    LIO.set_max_points(None)
    assert len(read_point_cloud(files["shape"])) == 300


def test_an_array_of_few_rows_but_too_many_values_is_refused(tmp_path):
    LIO.set_max_points(1000)
    wide = tmp_path / "wide.npy"
    np.save(wide, np.zeros((60, 1000), np.float32))  # 60 rows, 60,000 values: no point cloud
    with pytest.raises(InputError, match=r"60,000 values \(60 rows\)") as e:
        read_point_cloud(wide)
    assert e.value.key == "shape"
    npz = tmp_path / "wide.npz"
    np.savez(npz, xyz=np.zeros((60, 3), np.float32), intensity=np.zeros(20_000, np.float32))
    with pytest.raises(InputError, match="intensity says 20,000 points"):
        read_point_cloud(npz)


def test_an_npz_named_npy_is_an_error_not_a_traceback(tmp_path):
    path = tmp_path / "s.npy"
    with open(path, "wb") as f:
        np.savez(f, xyz=np.zeros((60, 3), np.float32))
    with pytest.raises(InputError, match="npz archive"):
        read_point_cloud(path)


@pytest.mark.parametrize("bad", ["0", "-5", "many", "2.5", "inf"])
def test_an_invalid_limit_names_the_variable(tmp_path, monkeypatch, bad):
    np.save(tmp_path / "s.npy", _sweep(300)[0])
    monkeypatch.setenv(LIO.MAX_POINTS_ENV, bad)
    with pytest.raises(InputError, match=f"key '{LIO.MAX_POINTS_ENV}'.*positive whole number.*{bad!r}"):
        read_point_cloud(tmp_path / "s.npy")
    with pytest.raises(InputError, match="max_points"):
        LIO.set_max_points(-1)
    monkeypatch.setenv(LIO.MAX_POINTS_ENV, "1e6")
    assert LIO.max_points() == 1_000_000
