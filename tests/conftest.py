"""Shared fixtures. Real data lives outside the repo (its licence forbids copying it)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = Path(os.environ.get("BEVCLASSIC_DATA", REPO.parent / "shared" / "data"))


def real_data(*parts: str) -> Path:
    """Path inside the real-data folder, or skip the test saying what is missing."""
    p = DATA_DIR.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not found: {p} (set BEVCLASSIC_DATA to the shared data folder)")
    return p


def grid_roads(rng, size_px: int, first: int, widths: tuple[int, int], gaps: tuple[int, int]):
    """(axis, start, width) in pixels of a toy town's straight roads: rows (axis 0), then
    columns (axis 1), each axis from ``first`` on, every road's width and the gap after it
    drawn from ``rng.integers(*widths)`` and ``rng.integers(*gaps)`` in that order."""
    roads = []
    for axis in (0, 1):
        pos = first
        while pos < size_px - 10:
            width = int(rng.integers(*widths))
            roads.append((axis, pos, width))
            pos += width + int(rng.integers(*gaps))
    return roads


@pytest.fixture
def data_dir() -> Path:
    return real_data()


@pytest.fixture(scope="session", autouse=True)
def _isolated_environment():
    # the tests assert the default raster limit and write their map indexes beside their own
    # datasets: a user's BEVCLASSIC_MAX_RASTER_MB or BEVCLASSIC_INDEX_CACHE must neither change an
    # outcome nor receive the tests' files. Session scope: before every module's fixtures (tests of
    # the variables set them themselves)
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("BEVCLASSIC_MAX_RASTER_MB", raising=False)
        mp.delenv("BEVCLASSIC_INDEX_CACHE", raising=False)
        yield
