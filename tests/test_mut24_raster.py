"""Kill tests for the raster and vector-rasterizer mutants of the mut24 audit (/work/wt/mut24_findings.md):
each asserts a value known by hand on a small synthetic raster."""
from __future__ import annotations

import numpy as np

from bevclassic.geometry import EgoFrame
from bevclassic.raster import BEVRaster


def test_a_layer_exactly_at_the_threshold_is_set_in_the_bitmask():
    """RAS01: ``to_bitmask`` sets a class where its evidence is at least the threshold (the dataset writer's
    ``>= 0.5`` rule); an unknown pixel stays 0 whatever its evidence."""
    layers = np.zeros((2, 4, 4), np.float32)
    layers[0, 0, 0] = 0.5
    layers[0, 0, 1] = 0.49
    layers[1, 1, 1] = 0.5
    valid = np.ones((4, 4), bool)
    valid[1, 1] = False
    bits = BEVRaster(layers, ("a", "b"), EgoFrame((4, 4), 1.0), valid).to_bitmask()
    want = np.zeros((4, 4), np.uint8)
    want[0, 0] = 1
    np.testing.assert_array_equal(bits, want)
    assert BEVRaster(layers, ("a", "b"), EgoFrame((4, 4), 1.0)).to_bitmask(0.49)[0, 1] == 1
