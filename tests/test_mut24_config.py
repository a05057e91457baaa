"""Kill tests for the config mutants of the mut24 audit (/work/wt/mut24_findings.md): option ranges at their
bounds, and the coercion of option values."""
from __future__ import annotations

import pytest

from bevclassic.config import Range
from bevclassic.errors import ConfigError


def test_an_open_upper_bound_refuses_the_bound_itself():
    """CFG02: ``lt=1.0`` is ``< 1``: ``fine_min_coarse_ratio`` 1.0 would search no pair but the best one (and
    ``place_refine_min_ratio`` likewise), so the bound is open."""
    from bevclassic.retrieval.pyramid import PyramidRetriever

    r = Range(0.0, 1.0, hi_open=True)
    assert 0.0 in r and 0.999999 in r and 1.0 not in r
    assert 1.0 in Range(0.0, 1.0)
    with pytest.raises(ConfigError, match=r"fine_min_coarse_ratio: 1\.0 is out of range \(allowed: in \[0, 1\)\)"):
        PyramidRetriever.Config(fine_min_coarse_ratio=1.0)
    assert PyramidRetriever.Config(fine_min_coarse_ratio=0.99).fine_min_coarse_ratio == 0.99
