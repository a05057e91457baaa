"""Session 22's tidy-up (eval/results/tidy22_notes.md): defects earlier sessions found and left (probe12-21 and
tidy21 notes), each test asserting what a user now sees."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from bevclassic.synth import write_dataset

    d = tmp_path_factory.mktemp("small") / "d"
    write_dataset(d, seed=22, samples=3)
    return d


# --- a run's completion: metrics.json last, and of this call ---------------------------------------------
def test_a_run_stopped_while_its_plots_are_drawn_is_unfinished_until_the_same_eval_finishes_it(
        small_dataset, tmp_path, monkeypatch):
    """probe21: a SIGTERM while the plots were drawn left metrics.json without report.md, and eval-compare read
    the folder as a finished run. metrics.json is now written last; the next eval writes the report."""
    import bevclassic as bc
    import bevclassic.plots
    from bevclassic.errors import InputError
    from bevclassic.report import load_run

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt  # what the CLI's SIGTERM handler raises, mid-way through the plots

    out = tmp_path / "r"
    with monkeypatch.context() as m:
        m.setattr(bevclassic.plots, "write_plots", stopped)
        with pytest.raises(KeyboardInterrupt):
            bc.evaluate(small_dataset, out)
    assert not (out / "report.md").exists()
    with pytest.raises(InputError, match="run the same eval command again"):
        load_run(out)
    run = bc.evaluate(small_dataset, out)
    assert run.new == 0 and (out / "report.md").is_file() and (out / "error_cdf.png").is_file()
    metrics, record = load_run(out)
    assert metrics["call"] == record["call"]["id"] and metrics["splits"]["overall"]["n"] == 3


def test_a_call_stopped_mid_way_is_not_read_as_the_earlier_calls_finished_run(small_dataset, tmp_path,
                                                                               monkeypatch):
    """probe16: a call stopped mid-way kept the earlier call's metrics.json (n 2) beside its own config.json
    (limit None), and eval-compare showed n 2 as this run's."""
    import bevclassic as bc
    import bevclassic.evaluation as E
    from bevclassic.errors import InputError
    from bevclassic.report import load_run

    out = tmp_path / "r"
    bc.evaluate(small_dataset, out, limit=2, plots=False)
    assert load_run(out)[0]["splits"]["overall"]["n"] == 2

    def stopped(sample_id, state=None):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(E, "_localize_one", stopped)
        with pytest.raises(KeyboardInterrupt):
            bc.evaluate(small_dataset, out, plots=False)
    with pytest.raises(InputError, match=r"unfinished: the eval started at .* stopped before it wrote its "
                                         r"metrics.json \(the metrics.json and report.md there, if any, are an "
                                         r"earlier call's\)"):
        load_run(out)
    bc.evaluate(small_dataset, out, plots=False)
    assert load_run(out)[0]["splits"]["overall"]["n"] == 3

