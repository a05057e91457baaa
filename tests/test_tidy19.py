"""Session 19's tidy-up (eval/results/tidy19_notes.md): defects earlier sessions noticed and left, each
test asserting what a user now sees."""
from __future__ import annotations

import json

import numpy as np
import pytest

from test_dataset import _hand_made


# --- grid_cells / cell_m: one validator, each caller naming the value its own way ------------------
@pytest.mark.parametrize("given, field, problem", [
    ({"grid_cells": 0}, "grid_cells", "must be a positive integer"),
    ({"grid_cells": 2.5}, "grid_cells", "must be a positive integer"),
    ({"grid_cells": True}, "grid_cells", "must be a positive integer"),
    ({"grid_cells": "10"}, "grid_cells", "must be a positive integer"),
    ({"cell_m": -5}, "cell_m", "must be a positive number of metres, got -5"),
    ({"cell_m": "50"}, "cell_m", "must be a positive number of metres, got '50'"),
    ({"cell_m": True}, "cell_m", "must be a positive number of metres, got True"),
    ({"grid_cells": 10, "cell_m": 50}, "cell_m", "give grid_cells or cell_m, not both"),
])
def test_one_grid_check_for_the_reader_the_writer_and_localize(tmp_path, given, field, problem):
    """The reader said "must be positive, got -5" (cell_m) where the writer said "cell_m must be a positive
    number of metres", bc.localize "grid_cells: cells must be a positive integer or (rows, cols)" where the
    writer said "grid_cells must be a positive integer": four checks, four wordings."""
    import bevclassic as bc
    from bevclassic.dataset import Dataset, DatasetWriter
    from bevclassic.errors import DatasetError

    root = tmp_path / "d"
    _hand_made(root)
    head = json.loads((root / "dataset.json").read_text())
    head.pop("grid_cells")
    (root / "dataset.json").write_text(json.dumps(head | given))
    with pytest.raises(DatasetError) as read:
        Dataset(root)
    assert read.value.file == str(root / "dataset.json") and read.value.key == field
    with pytest.raises(ValueError) as wrote:
        DatasetWriter(tmp_path / "w", **given)
    assert not (tmp_path / "w").exists()
    q = np.zeros((6, 200, 200), np.float32)
    q[0, 90:110] = 1
    m = np.zeros((6, 400, 400), np.float32)
    m[0, 150:250] = 1
    with pytest.raises(ValueError) as called:
        bc.localize(q, m, resolution=0.5, bounds=(0, 0, 200, 200), **given)
    # the same problem, each naming the value as its user wrote it: dataset.json's key, the argument
    assert problem in read.value.reason
    assert str(wrote.value) == f"{field}: {read.value.reason}"
    # bc.localize also takes a (rows, cols) grid (the format's grid_cells is one number), and says so
    assert str(called.value) == str(wrote.value).replace("integer,", "integer or (rows, cols),")


def test_a_whole_float_grid_is_a_grid_everywhere():
    """JSON's 10.0 was read as 10 by the dataset reader and writer, refused by bc.localize and SearchGrid."""
    import bevclassic as bc
    from bevclassic.grid import SearchGrid

    assert SearchGrid((0, 0, 100, 100), 10.0).cells == 10
    assert SearchGrid((0, 0, 100, 100), (np.float64(2.0), 4)).cells == (2, 4)
    q = np.zeros((6, 200, 200), np.float32)
    q[0, 90:110] = 1
    m = np.zeros((6, 400, 400), np.float32)
    m[0, 150:250] = 1
    r = bc.localize(q, m, resolution=0.5, bounds=(0, 0, 200, 200), grid_cells=4.0)
    assert r.retrieval.cell_scores.shape == (4, 4)
    with pytest.raises(ValueError, match=r"^cells: must be a positive integer or \(rows, cols\), got 0$"):
        SearchGrid((0, 0, 100, 100), 0)
