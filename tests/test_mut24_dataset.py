"""Kill tests for the dataset, map-index, file-handling and dist mutants of the mut24 audit
(/work/wt/mut24_findings.md): a tiny hand-made dataset (a 100 m map, one 30 m x 20 m query) whose files and
values are known."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.dataset import Dataset, DatasetWriter, Sample
from bevclassic.errors import DatasetError
from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
from bevclassic.raster import CLASSES, BEVRaster, MapRaster


def _dataset(root, *, valid_cols: int = 50):
    """maps/m.png (a 20 m road along x) and one sample q0 with a 40 x 60 px query at 0.5 m/px whose columns
    from ``valid_cols`` on are unknown; layer 0 is 1 on rows 10-19 everywhere (also where unknown)."""
    fr = MapFrame((0.0, 0.0, 100.0, 100.0), 0.5)
    lay = np.zeros((len(CLASSES),) + fr.shape, bool)
    lay[0, 80:120, :] = True
    q = np.zeros((len(CLASSES), 40, 60), np.float32)
    q[0, 10:20, :] = 1.0
    valid = np.ones((40, 60), bool)
    valid[:, valid_cols:] = False
    with DatasetWriter(root, grid_cells=4) as w:
        rel = w.add_map("m", MapRaster(lay, CLASSES, fr))
        qr, vr = w.write_query("q0", BEVRaster(q, CLASSES, EgoFrame((40, 60), 0.5), valid))
        w.add_sample(Sample(id="q0", map=rel, pose=Pose2D(50.0, 50.0, 0.0), query=qr, query_valid=vr))
    return root


def test_the_writer_stores_unknown_pixels_as_no_class_with_a_validity_mask(tmp_path):
    """DSW01, DSW02: the format has no "unknown" bit: a pixel the query did not observe is written 0 in the
    bitmask, and the validity mask is written (queries/q0_valid.png) because some pixels are unknown; read
    back, the query's evidence is 1 only where observed."""
    ds = Dataset(_dataset(tmp_path / "ds"))
    s = ds["q0"]
    assert s.query_valid == "queries/q0_valid.png" and (ds.root / s.query_valid).is_file()
    q = ds.load_query(s)
    assert q.shape == (40, 60) and q.valid.sum() == 40 * 50 and not q.valid[:, 50:].any()
    assert q.layers[0].sum() == 10 * 50 and q.layers[0][:, 50:].max() == 0.0


def test_a_validity_mask_of_zeros_and_ones_reads_as_observed_where_not_zero(tmp_path):
    """DSR06: the format says a mask pixel is observed where it is not 0: a mask written 0 / 1 (not 0 / 255) is
    read as the writer's. DSR05: a mask of the transposed size is refused before decoding."""
    import cv2

    root = _dataset(tmp_path / "ds")
    mask = np.zeros((40, 60), np.uint8)
    mask[:, :30] = 1
    cv2.imwrite(str(root / "queries" / "q0_valid.png"), mask)
    ds = Dataset(root)
    assert ds.load_query(ds["q0"]).valid.sum() == 40 * 30
    cv2.imwrite(str(root / "queries" / "q0_valid.png"), np.ones((60, 40), np.uint8))
    with pytest.raises(DatasetError, match=r"validity mask shape \(60, 40\) != query shape \(40, 60\)"):
        Dataset(root).load_query(ds["q0"])


def test_a_path_into_a_sibling_folder_named_like_the_dataset_leads_outside(tmp_path):
    """DSR01: ``../ds_other/maps/m.png`` resolves to a folder whose name begins with the dataset folder's: it is
    still outside, and refused naming the file, line and key."""
    root = _dataset(tmp_path / "ds")
    other = _dataset(tmp_path / "ds_other")
    line = json.loads((root / "samples.jsonl").read_text())
    line["map"] = "../ds_other/maps/m.png"
    (root / "samples.jsonl").write_text(json.dumps(line) + "\n")
    assert (other / "maps" / "m.png").is_file()
    with pytest.raises(DatasetError, match=r"samples\.jsonl:1, key 'map': path '\.\./ds_other/maps/m\.png' leads outside"):
        ds = Dataset(root)
        ds.load_map(ds["q0"].map, sample=ds["q0"])
    ds = Dataset(root, allow_outside=True)
    assert ds.load_map(ds["q0"].map, sample=ds["q0"]).layers.shape == (len(CLASSES), 200, 200)


def test_a_sidecar_whose_bounds_are_upside_down_is_refused(tmp_path):
    """DSM01: bounds need y_max > y_min as well as x_max > x_min (a sidecar written [x0, y1, x1, y0])."""
    root = _dataset(tmp_path / "ds")
    (root / "maps" / "m.json").write_text(json.dumps({"resolution_m": 0.5, "bounds": [0, 100, 100, 0]}))
    ds = Dataset(root)
    with pytest.raises(DatasetError, match=r"m\.json.*key 'bounds'.*needs x_max > x_min and y_max > y_min"):
        ds.map_frame(ds["q0"].map, sample=ds["q0"])
