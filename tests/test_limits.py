"""One mechanism for the process-wide limits: set for the process, else the variable, else the default."""
from __future__ import annotations

import pytest

from bevclassic import mapindex as MI
from bevclassic import raster as R
from bevclassic.errors import InputError
from bevclassic.lidar import io as LIO
from bevclassic.limits import Limit


def _positive(v, where):
    v = float(v)
    if not v > 0:
        raise InputError("must be positive", key=where)
    return v


def test_a_limit_is_the_set_value_else_the_variable_else_the_default(monkeypatch):
    lim = Limit("BEVCLASSIC_TEST_LIMIT", 7.0, _positive)
    monkeypatch.delenv("BEVCLASSIC_TEST_LIMIT", raising=False)
    assert lim.get() == 7.0
    monkeypatch.setenv("BEVCLASSIC_TEST_LIMIT", "  ")  # empty: the default
    assert lim.get() == 7.0
    monkeypatch.setenv("BEVCLASSIC_TEST_LIMIT", "3")
    assert lim.get() == 3.0
    lim.set(5, "--limit")
    assert lim.get() == 5.0  # the process's own wins over the variable
    lim.set(None, "--limit")
    assert lim.get() == 3.0
    with pytest.raises(InputError, match="--limit"):
        lim.set(-1, "--limit")
    monkeypatch.setenv("BEVCLASSIC_TEST_LIMIT", "-2")
    with pytest.raises(InputError, match="BEVCLASSIC_TEST_LIMIT"):
        lim.get()


def test_the_three_limits_read_their_variables(monkeypatch):
    monkeypatch.setenv(R.MAX_RASTER_ENV, "12")
    monkeypatch.setenv(LIO.MAX_POINTS_ENV, "1e3")
    monkeypatch.setenv(MI.CACHE_MAX_ENV, "inf")
    assert (R.max_raster_mb(), LIO.max_points(), MI.cache_max_bytes()) == (12.0, 1000, float("inf"))
    for var in (R.MAX_RASTER_ENV, LIO.MAX_POINTS_ENV, MI.CACHE_MAX_ENV):
        monkeypatch.delenv(var)
    assert (R.max_raster_mb(), LIO.max_points(), MI.cache_max_bytes()) == (
        R.DEFAULT_MAX_RASTER_MB, LIO.DEFAULT_MAX_POINTS, MI.DEFAULT_CACHE_MAX_GB * 1e9)
