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


def junction_window():
    """(pose, window, grid) of a synthetic town's junction with a crossing in view, the pose 60 m west and 80 m
    south of the 500 m window's centre: a query there is unique in its window."""
    import numpy as np

    from bevclassic.grid import SearchGrid
    from bevclassic.raster import render_query
    from bevclassic.synth import make_town, sample_drive_pose

    town = make_town(41, size_m=600.0)
    rng = np.random.default_rng(7)
    for _ in range(200):
        p = sample_drive_pose(town, rng, margin_m=80.0)
        q = render_query(town.map, p)
        frac = q.layers.reshape(len(q.classes), -1).mean(axis=1)
        if frac[q.classes.index("drivable_area")] > 0.12 and frac[q.classes.index("ped_crossing")] > 0.002:
            break
    x0 = min(max(round((p.x + 60.0 - 250.0) * 2) / 2, town.bounds[0]), town.bounds[2] - 500.0)
    y0 = min(max(round((p.y - 80.0 - 250.0) * 2) / 2, town.bounds[1]), town.bounds[3] - 500.0)
    win = (x0, y0, x0 + 500.0, y0 + 500.0)
    return p, town.map.crop(win), SearchGrid(win, 10)


def with_twin(pose, window):
    """``window`` with the 160 m neighbourhood of ``pose`` copied 170-230 m away: (the twin's pose, the map).
    Two identical places; fails the test when the window has no room for the copy."""
    import numpy as np

    from bevclassic.geometry import Pose2D
    from bevclassic.raster import MapRaster

    lay = window.layers.copy()
    f = window.frame
    r0, c0 = f.rowcol(np.array([[pose.x - 80.0, pose.y + 80.0]]))[0]  # north-west corner of the patch
    n = int(round(160.0 / f.resolution))
    H, W = f.shape
    for dr, dc in ((460, 0), (-460, 0), (0, 460), (0, -460), (340, 0), (-340, 0), (0, 340), (0, -340)):
        if 0 <= r0 + dr and r0 + dr + n <= H and 0 <= c0 + dc and c0 + dc + n <= W and 0 <= r0 and r0 + n <= H \
                and 0 <= c0 and c0 + n <= W:
            break
    else:
        pytest.fail("no room for the twin in the window")
    lay[:, r0 + dr:r0 + dr + n, c0 + dc:c0 + dc + n] = lay[:, r0:r0 + n, c0:c0 + n]
    # rows grow southwards, columns eastwards
    twin = Pose2D(pose.x + dc * f.resolution, pose.y - dr * f.resolution, pose.yaw)
    return twin, MapRaster(lay, window.classes, f)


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
