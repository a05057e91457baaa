"""Kill tests for the alignment mutants of the mut24 audit (/work/wt/mut24_findings.md): the fine search's
block, canvases and rotated queries, the feature aligner and RANSAC, against values known by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geometry import MapFrame
from bevclassic.grid import SearchGrid
from bevclassic.raster import MapRaster
from bevclassic.stages import Candidate


def test_the_search_block_is_clipped_to_the_window_on_every_side():
    """ALS02: a grid a little larger than the map crop (the crop snaps outwards, the grid need not): the block
    of the top-right cell stops at the window's top and right edges, not the grid's."""
    from bevclassic.alignment._search import search_region

    window = MapRaster(np.zeros((1, 196, 196), bool), ("a",), MapFrame((2.0, 2.0, 100.0, 100.0), 0.5))
    grid = SearchGrid((0.0, 0.0, 101.0, 101.0), 4)
    assert search_region(window, grid, Candidate((0, 3), 1.0)).block == (50.5, 50.5, 100.0, 100.0)
    assert search_region(window, grid, Candidate((3, 0), 1.0)).block == (2.0, 2.0, 50.5, 50.5)
