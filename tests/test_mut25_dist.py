"""Kill test for mut24's never-run DIS03, audited by mut25: a worker's cached state follows the run it serves."""
from __future__ import annotations


def test_a_dask_worker_serving_another_run_drops_the_old_run_s_state(monkeypatch):
    from bevclassic import dist, evaluation

    monkeypatch.setattr(evaluation, "_open_state", lambda root, cfg, allow: {"root": root})
    monkeypatch.setattr(dist, "_CACHE", {})
    a = dist._state("/data", "{}", False, "run1")
    assert dist._state("/data", "{}", False, "run1") is a  # kept for the run's other tasks
    dist._state("/data", "{}", False, "run2")
    assert [k[4] for k in dist._CACHE] == ["run2"]
