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


@pytest.fixture
def data_dir() -> Path:
    return real_data()
