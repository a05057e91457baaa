"""Session 22 mend: small review findings (review22a) in the retrieval, alignment, CLI, evaluation,
learned and vector modules."""
from __future__ import annotations

import pytest

from bevclassic import registry
from bevclassic.config import ConfigError, from_mapping

# float options whose sign or size carries meaning, so "a finite number" is their range: a negative
# marking_margin_m / min_channel_area_m2 switches the marking disc / structure test off, a negative
# place_search_min_km2 the place search
UNBOUNDED_ON_PURPOSE = {"channels", "marking_margin_m", "min_channel_area_m2", "place_search_min_km2"}


@pytest.mark.parametrize("kind, name", [("retriever", "pyramid"), ("retriever", "correlation"),
                                        ("retriever", "descriptors"), ("aligner", "orb"), ("aligner", "sift"),
                                        ("aligner", "akaze"), ("aligner", "ecc"), ("aligner", "correlation")])
def test_every_float_option_has_a_range(kind, name):
    (entry,) = [d for d in registry.describe(kind) if d["name"] == name]
    unbounded = [k for k, v in entry["ranges"].items()
                 if v == "a finite number" and k.rsplit(".", 1)[-1] not in UNBOUNDED_ON_PURPOSE]
    assert unbounded == []


@pytest.mark.parametrize("kind, name, key, value", [
    ("retriever", "pyramid", "whiten_floor", 0.0),       # divided by zero in local_normalize
    ("retriever", "pyramid", "whiten_floor", -0.05),
    ("retriever", "pyramid", "final_skip_margin", 1.5),  # a margin is in [0, 1]
    ("retriever", "pyramid", "final_skip_margin", -0.1),
    ("retriever", "pyramid", "place_min_coverage", 0.0),
    ("retriever", "descriptors", "edge_sigma_m", 1000.0),  # 29 s prepare; its siblings cap it at 50
    ("retriever", "descriptors", "min_ring_coverage", 1.5),
    ("retriever", "descriptors", "min_ring_coverage", -0.5),
    ("aligner", "orb", "max_scale_error", -0.1),
    ("aligner", "sift", "max_scale_error", -0.1),
    ("aligner", "akaze", "max_scale_error", -0.1),
    ("aligner", "ecc", "max_ncc_loss", -0.1),            # an NCC loss is in [0, 2]
    ("aligner", "ecc", "max_ncc_loss", 3.0),
])
def test_out_of_range_option_is_refused_by_key(kind, name, key, value):
    cls = registry.get(kind, name).cls.Config
    with pytest.raises(ConfigError, match=key):
        from_mapping(cls, {key: value}, where=f"{kind}[{name}]")
    with pytest.raises(ConfigError, match=key):  # built directly too
        cls(**{key: value})
    cls()  # the defaults are in range


# --- #15: bc.evaluate leaves the caller's OpenCV thread count as it was ----------------------------------
@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from bevclassic.synth import write_dataset

    d = tmp_path_factory.mktemp("small") / "d"
    write_dataset(d, seed=22, samples=2)
    return d


def test_evaluate_in_process_restores_the_callers_opencv_threads(small_dataset, tmp_path):
    import cv2

    import bevclassic as bc

    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(3)  # a caller's choice other than the 1 a run uses
        run = bc.evaluate(small_dataset, tmp_path / "run", workers=1, plots=False)
        assert (run.new, run.errors) == (2, 0)
        assert cv2.getNumThreads() == 3
    finally:
        cv2.setNumThreads(before)


# --- #23: every CLI failure goes through cli.failed(), so --json always gets its object -----------------
def test_presets_json_overwrite_prints_the_error_object(capsys):
    import json

    from bevclassic.cli import main

    assert main(["presets", "--json", "--overwrite"]) == 2
    out, err = capsys.readouterr()
    assert json.loads(out) == {"error": "--overwrite applies to --write", "exit_code": 2}
    assert err.strip() == "bevclassic presets: error: --overwrite applies to --write"


def test_no_cli_command_formats_its_error_by_hand():
    import re
    from pathlib import Path

    import bevclassic.cli as cli

    by_hand = [f"{p.name}:{i}" for p in sorted(Path(cli.__file__).parent.glob("*.py")) if p.name != "__init__.py"
               for i, line in enumerate(p.read_text().splitlines(), 1)
               if re.search(r'print\(f?"bevclassic [^"]*error:', line)]
    assert by_hand == []


# --- #20: one margin formula behind Retrieval.margin -----------------------------------------------------
def test_learned_retriever_reports_the_margin_every_retriever_does():
    from types import SimpleNamespace

    import numpy as np

    from bevclassic.grid import SearchGrid
    from bevclassic.learned.retriever import LearnedIndex, LearnedRetriever

    grid = SearchGrid((0.0, 0.0, 40.0, 40.0), 4)
    logits = np.full((4, 4), -5.0)
    logits[0, 0], logits[0, 1], logits[3, 3] = 2.0, 1.5, 1.0  # (0, 1) is inside the best cell's 3x3 block
    r = LearnedRetriever.__new__(LearnedRetriever)  # no model file: the network's logits are given
    r.config = SimpleNamespace(candidates=3)
    r.logits = lambda query, index: logits
    out = r.retrieve(SimpleNamespace(valid=np.ones((2, 2), bool)), LearnedIndex(grid, None))
    p = np.exp(logits - logits.max())
    p /= p.sum()
    assert out.best.cell == (0, 0)
    # (best - best outside the 3x3 block) / best, as retrieval._common.margin_of (the plain difference is 0.32)
    assert out.margin == pytest.approx((p[0, 0] - p[3, 3]) / p[0, 0], rel=1e-9)
    assert out.margin == pytest.approx(1 - np.exp(-1.0))


def test_dataset_subcommand_failure_keeps_its_subcommand_prefix(tmp_path, capsys):
    from pathlib import Path

    from bevclassic.cli import main

    demo = Path(__file__).resolve().parents[1] / "maps" / "demo_town.geojson"
    assert main(["dataset", "from-map", str(demo), "--samples", "1", "--res", "0.3", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bevclassic dataset from-map: error: --res 0.3: the 100 m BEV query is not a whole number")
    assert not (tmp_path / "d").exists()
