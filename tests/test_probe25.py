"""Session 25, probe25: a demanding user's findings, each with the test that failed before its fix."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bevclassic.cli import main as cli_main


# --- a lidar BEV's sweep count is the sweeps placed, not the sweeps listed -------------------------------
def _sweeps_icp_cannot_place(root):
    """A current sweep (ground and a wall) and two earlier ones without ``rel_pose`` 400 m away, which ICP cannot
    place (nothing overlaps): the sensors object of such a sample."""
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-30, 30, (4000, 2)), np.full(4000, -1.8)]
    wall = np.c_[rng.uniform(-30, 30, 800), np.full(800, 8.0), rng.uniform(-1.8, 1.0, 800)]
    np.save(root / "now.npy", np.r_[ground, wall].astype(np.float32))
    far = np.c_[rng.uniform(400, 410, (200, 2)), np.full(200, -1.8)]
    np.save(root / "far1.npy", far.astype(np.float32))
    np.save(root / "far2.npy", (far + 5).astype(np.float32))
    return {"lidar": "now.npy", "lidar_format": "npy",
            "lidar_history": [{"lidar": f, "lidar_format": "npy"} for f in ("far1.npy", "far2.npy")]}


@pytest.mark.parametrize("name", ["lidar", "fusion", "auto"])
def test_a_sweep_icp_cannot_place_is_not_counted_as_fused(tmp_path, name):
    """probe24's left-over: frames_fused counted the sensors.lidar_history entries, also those ICP left out of
    the cloud (`bev` said "of 3 sweeps" and eval's prediction `frames` 3 of a BEV of one sweep)."""
    pytest.importorskip("scipy")
    from bevclassic.registry import create
    from bevclassic.stages import SensorInput

    sensors = _sweeps_icp_cannot_place(tmp_path)
    seg = create("segmenter", name, {})
    inputs = SensorInput(sensors=sensors, context={}, root=tmp_path)
    seg.segment(inputs)
    assert seg.frames_fused(inputs) == 1  # was 3
    # with the odometry given, both earlier sweeps are placed (and counted)
    for h in sensors["lidar_history"]:
        h["rel_pose"] = {"x": -1.0, "y": 0.0, "yaw": 0.0}
    placed = SensorInput(sensors=sensors, context={}, root=tmp_path)
    seg.segment(placed)
    assert seg.frames_fused(placed) == 3


def test_bev_says_the_sweeps_its_cloud_holds(tmp_path, capsys):
    pytest.importorskip("scipy")
    d = tmp_path / "d"
    assert cli_main(["synth", "--out", str(d), "--samples", "1", "--seed", "3", "--sensors", "lidar", "--frames",
                     "3", "--town-size", "600", "-q"]) == 0
    line = json.loads((d / "samples.jsonl").read_text())
    line["sensors"] = _sweeps_icp_cannot_place(d)
    (d / "samples.jsonl").write_text(json.dumps(line) + "\n")
    capsys.readouterr()
    assert cli_main(["bev", str(d), "--id", line["id"], "--out", str(tmp_path / "b")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert " points, " in first and "sweeps" not in first, first  # was "4800 points of 3 sweeps"
    assert json.loads((tmp_path / "b" / "bev.json").read_text())["sweeps"] == 1
