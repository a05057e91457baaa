"""Session 26, tidy26: behaviours a fold of a repeated check keeps or pins (eval/results/tidy26_notes.md)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from bevclassic.errors import InputError

sys.path.insert(0, str(Path(__file__).parent))


# --- item 3: quaternion_matrix is the builders' one zero-quaternion check ------------------------------------
def _nuscenes_with_rotation(tmp_path, rotation):
    from test_builders import write_nuscenes_fixture

    root = tmp_path / "nus"
    write_nuscenes_fixture(root)
    p = root / "v1.0-trainval" / "ego_pose.json"
    rows = json.loads(p.read_text())
    rows[0]["rotation"] = rotation
    p.write_text(json.dumps(rows))
    return root


@pytest.mark.parametrize("rotation", [[0, 0, 0, 0], [0.0, -0.0, 0.0, 0.0], [1e-170, 0.0, 0.0, 1e-170]])
def test_nuscenes_quaternion_without_length_is_named(tmp_path, rotation):
    """A quaternion whose squares underflow has no length to normalise either: it was quaternion_matrix's bare
    ValueError (a traceback), the builder's own all-zeros test letting it through."""
    from bevclassic.builders import build_nuscenes

    with pytest.raises(InputError, match=r"is a zero quaternion .*: no rotation") as e:
        build_nuscenes(_nuscenes_with_rotation(tmp_path, rotation), tmp_path / "ds")
    assert e.value.file.endswith("ego_pose.json") and e.value.key == "ego_pose(ego_scene-0003_s0).rotation"
    assert not (tmp_path / "ds" / "samples.jsonl").exists()


def test_av2_quaternion_without_length_is_named(tmp_path):
    """The same in the AV2 pose feather: the first such row of the file (not the sweep's) is named, by timestamp."""
    pa = pytest.importorskip("pyarrow")
    pf = pytest.importorskip("pyarrow.feather")
    from conftest import real_data

    from bevclassic.builders.av2 import read_av2_poses

    src = Path(real_data("av2-pit-7fab2350"))
    t = pf.read_table(src / "city_SE3_egovehicle.feather")
    cols = {k: t.column(k).to_numpy().copy() for k in t.column_names}
    for q in ("qw", "qx", "qy", "qz"):
        cols[q][[7, 40]] = 1e-170
    log = tmp_path / "log"
    log.mkdir()
    pf.write_feather(pa.table(cols), log / "city_SE3_egovehicle.feather")
    with pytest.raises(InputError, match=f"the pose of timestamp {int(cols['timestamp_ns'][7])} has a zero "
                                         "quaternion: no rotation") as e:
        read_av2_poses(log)
    assert e.value.file.endswith("city_SE3_egovehicle.feather") and e.value.key == "qw"
    cols["qw"][[7, 40]] = 1.0  # a unit quaternion again: read, and the same matrix as the real row's
    pf.write_feather(pa.table(cols), log / "city_SE3_egovehicle.feather")
    assert np.allclose(read_av2_poses(log)[int(cols["timestamp_ns"][7])][:3, :3], np.eye(3))
