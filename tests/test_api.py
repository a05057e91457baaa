"""The top-level Python API: the README example runs as written and lands on the truth."""
from __future__ import annotations

import math
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO


def _readme_example() -> str:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## Python API", 1)[1]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m, "README.md has no python block under '## Python API'"
    return m.group(1)


def test_readme_example_runs_and_finds_the_pose(monkeypatch, capsys):
    code = _readme_example()
    monkeypatch.chdir(REPO)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    truth = re.search(r"bc\.Pose2D\(([-\d.]+), ([-\d.]+), ([-\d.]+)\)", code).groups()
    tx, ty, tyaw = map(float, truth)
    result = ns["result"]
    assert result.ok, result.reason
    assert math.hypot(result.pose.x - tx, result.pose.y - ty) < 1.0
    assert abs(math.remainder(result.pose.yaw - tyaw, 2 * math.pi)) < math.radians(2)
    assert 0.0 <= result.p_2m <= 1.0
    assert "True Pose2D" in capsys.readouterr().out


def test_api_names_and_default_preset():
    import bevclassic as bc
    from bevclassic.localizer import LocalizerConfig
    from bevclassic.presets import DEFAULT_PRESET, preset

    assert bc.Localizer().config == LocalizerConfig.from_mapping(preset(DEFAULT_PRESET))
    assert bc.Localizer({}).config == LocalizerConfig()  # an explicit empty config keeps the plain defaults
    assert bc.preset("accurate")["aligner"]["name"] == "ecc"
    import bevclassic.evaluation  # noqa: F401  (the runner module must not shadow bc.evaluate)

    assert callable(bc.evaluate) and bc.evaluate.__module__ == "bevclassic.evaluation"
    assert bc.Dataset.__name__ == "Dataset"
    with pytest.raises(AttributeError):
        bc.no_such_name  # noqa: B018


def test_api_refuses_arrays_it_cannot_interpret():
    import bevclassic as bc

    bits = np.zeros((100, 100), np.uint8)
    with pytest.raises(ValueError, match="resolution"):
        bc.localize(np.zeros((200, 200), np.uint8), bits)  # no georeference for the map
    with pytest.raises(ValueError, match="uint8 bitmask"):
        bc.as_map(np.zeros((100, 100), np.float32), resolution=0.5, bounds=(0, 0, 50, 50))
    with pytest.raises(ValueError, match="C = 6"):
        bc.as_query(np.zeros((3, 200, 200), np.float32))
    with pytest.raises(ValueError, match="not inside the map"):
        bc.localize(np.zeros((200, 200), np.uint8), bits, resolution=0.5, bounds=(0, 0, 50, 50),
                    window=(0, 0, 100, 100))


def test_import_stays_cheap():
    code = ("import sys, bevclassic as bc; bc.Pose2D; "
            "heavy = [m for m in ('cv2', 'open3d', 'torch', 'matplotlib', 'scipy', 'bevclassic.localizer') "
            "if m in sys.modules]; print(heavy); sys.exit(bool(heavy))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr


def test_evaluate_without_config_runs_the_default_preset(tmp_path):
    import bevclassic as bc
    from bevclassic.presets import DEFAULT_PRESET
    from bevclassic.synth import write_dataset

    write_dataset(tmp_path / "ds", seed=5, samples=2, level="clean", town_size_m=600.0)
    run = bc.evaluate(tmp_path / "ds", tmp_path / "run", plots=False)
    assert run.new == 2 and run.metrics["preset"] == DEFAULT_PRESET
    assert run.metrics["splits"]["overall"]["recall_m"]["2"] == 1.0


def test_localize_names_grid_cells_as_the_caller_wrote_it():
    """bc.localize(grid_cells=0) said "cells must be ...", a name the caller never wrote (review18b)."""
    import bevclassic as bc

    q = np.zeros((6, 200, 200), np.float32)
    q[0, 90:110] = 1
    m = np.zeros((6, 1000, 1000), np.float32)
    m[0, 400:600] = 1
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match=r"^grid_cells: .*got " + str(bad)):
            bc.localize(q, m, resolution=0.5, bounds=(0, 0, 500, 500), grid_cells=bad)
