"""Third-party stages through the ``bevclassic.plugins`` entry-point group.

A tiny distribution is written to a temporary folder (a module plus a
``*.dist-info`` with ``entry_points.txt``) and put on ``PYTHONPATH`` of a fresh
interpreter, exactly as ``pip install`` would leave it; a second entry point is
broken on purpose.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

PLUGIN = '''
"""Toy plugin: always answers the centre cell, and puts the pose at its centre."""
from dataclasses import dataclass

import numpy as np

from bevclassic.geometry import Pose2D
from bevclassic.registry import register
from bevclassic.stages import Alignment, Candidate, Retrieval


@register("retriever", "toy-centre")
class CentreRetriever:
    """Toy plugin retriever: the centre cell, always."""

    @dataclass(frozen=True)
    class Config:
        offset: int = 0

    def __init__(self, config):
        self.config = config

    def prepare(self, window, grid):
        return grid

    def retrieve(self, query, index):
        n = index.cells
        cell = (n // 2 + self.config.offset, n // 2)
        scores = np.zeros((n, n))
        scores[cell] = 1.0
        return Retrieval((Candidate(cell, 1.0),), scores, 1.0)
'''

PLUGIN_CALLABLE = '''
"""Toy plugin registered by a zero-argument callable entry point."""
from dataclasses import dataclass


def setup():
    from bevclassic.geometry import Pose2D
    from bevclassic.registry import register
    from bevclassic.stages import Alignment

    @register("aligner", "toy-cell-centre")
    class CellCentreAligner:
        """Toy plugin aligner: the candidate cell's centre, heading 0."""

        @dataclass(frozen=True)
        class Config:
            confidence: float = 0.9

        def __init__(self, config):
            self.config = config

        def align(self, query, window, grid, candidate):
            x, y = grid.cell_center(*candidate.cell)
            return Alignment(Pose2D(x, y, 0.0), True, "", self.config.confidence)
'''

BROKEN = '''
raise RuntimeError("toy plugin is broken on purpose")
'''


@pytest.fixture
def plugin_path(tmp_path) -> Path:
    site = tmp_path / "site"
    site.mkdir()
    (site / "toyplug.py").write_text(PLUGIN)
    (site / "toyplug_setup.py").write_text(PLUGIN_CALLABLE)
    (site / "brokenplug.py").write_text(BROKEN)
    info = site / "toyplug-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toyplug\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent("""\
        [bevclassic.plugins]
        toy = toyplug
        toy_setup = toyplug_setup:setup
        broken = brokenplug
        """))
    return site


def _run(args, site: Path, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), str(REPO)] + [p for p in [env.get("PYTHONPATH")] if p])
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=120,
                          cwd=kw.get("cwd", REPO))


def test_plugins_cli_lists_entry_point_stages_and_reports_the_broken_one(plugin_path):
    out = _run(["-m", "bevclassic", "plugins", "--json"], plugin_path)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    stages = {(s["kind"], s["name"]): s for s in data["stages"]}
    toy = stages[("retriever", "toy-centre")]
    assert toy["source"] == "toyplug"
    assert toy["config"] == {"offset": 0}
    assert toy["summary"] == "Toy plugin retriever: the centre cell, always."
    assert stages[("aligner", "toy-cell-centre")]["config"] == {"confidence": 0.9}
    # the broken plugin is reported with its error and hides nothing else
    assert set(data["plugin_errors"]) == {"broken"}
    assert "RuntimeError: toy plugin is broken on purpose" in data["plugin_errors"]["broken"]
    assert ("retriever", "learned") in stages
    assert ("segmenter", "query") in stages

    text = _run(["-m", "bevclassic", "plugins"], plugin_path)
    assert text.returncode == 0, text.stderr
    assert "toy-centre" in text.stdout and "[toyplug]" in text.stdout
    assert "offset = 0" in text.stdout
    assert "plugin 'broken' failed to load: RuntimeError: toy plugin is broken on purpose" in text.stdout


def test_registry_builds_an_entry_point_stage_and_rejects_unknown_options(plugin_path):
    code = textwrap.dedent("""
        import numpy as np
        from bevclassic import registry
        from bevclassic.errors import ConfigError
        from bevclassic.grid import SearchGrid
        r = registry.create("retriever", "toy-centre", {"offset": 1})
        grid = SearchGrid((0.0, 0.0, 500.0, 500.0), 10)
        res = r.retrieve(None, r.prepare(None, grid))
        print(res.best.cell)
        try:
            registry.create("retriever", "toy-centre", {"ofset": 1})
        except ConfigError as e:
            print("ConfigError", e)
        print(sorted(registry.plugin_errors()))
    """)
    out = _run(["-c", code], plugin_path)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "(6, 5)"
    assert lines[1].startswith("ConfigError") and "did you mean 'offset'" in lines[1]
    assert lines[2] == "['broken']"


def _tiny_dataset(root: Path) -> None:
    """Two samples on a 200 m map (1 m/px), 4 x 4 grid, 40 m queries."""
    from bevclassic.dataset import DatasetWriter, Sample
    from bevclassic.geometry import EgoFrame, MapFrame, Pose2D
    from bevclassic.raster import CLASSES, MapRaster, render_query

    rng = np.random.default_rng(0)
    frame = MapFrame((0.0, 0.0, 200.0, 200.0), 1.0)
    layers = np.zeros((len(CLASSES),) + frame.shape, bool)
    layers[0, 90:110, :] = True
    layers[0, :, 40:60] = True
    layers[2] = rng.random(frame.shape) < 0.05
    m = MapRaster(layers, CLASSES, frame)
    with DatasetWriter(root, grid_cells=4) as w:
        rel = w.add_map("town", m)
        for i, (x, y) in enumerate([(50.0, 100.0), (150.0, 100.0)]):
            pose = Pose2D(x, y, 0.3)
            q = render_query(m, pose, EgoFrame.square(40.0, 1.0))
            qrel, vrel = w.write_query(f"s{i}", q)
            w.add_sample(Sample(f"s{i}", rel, None, pose, qrel, 1.0, query_valid=vrel))


def test_eval_uses_entry_point_stages_picked_by_name(plugin_path, tmp_path):
    data = tmp_path / "data"
    _tiny_dataset(data)
    run = tmp_path / "run"
    out = _run(["-m", "bevclassic", "eval", str(data), "--out", str(run), "--quiet", "--no-plots",
                "--set", "retriever.name=toy-centre", "--set", "aligner.name=toy-cell-centre"],
               plugin_path)
    assert out.returncode == 0, out.stdout + out.stderr
    preds = [json.loads(line) for line in (run / "predictions.jsonl").read_text().splitlines()]
    assert len(preds) == 2
    for p in preds:
        # the plugin retriever's centre cell of a 4 x 4 grid and the plugin aligner's cell centre
        assert p["cell"] == [2, 2]
        assert p["ok"] is True
        assert (p["pose"]["x"], p["pose"]["y"]) == (125.0, 75.0)
