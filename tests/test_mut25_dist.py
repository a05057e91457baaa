"""Kill tests for mut24's never-run DIS03 and DIS04, audited by mut25: a worker's cached state follows the run it
serves, and a worker is refused for other code, not for another install path."""
from __future__ import annotations

import pytest


def test_a_dask_worker_serving_another_run_drops_the_old_run_s_state(monkeypatch):
    from bevclassic import dist, evaluation

    monkeypatch.setattr(evaluation, "_open_state", lambda root, cfg, allow: {"root": root})
    monkeypatch.setattr(dist, "_CACHE", {})
    a = dist._state("/data", "{}", False, "run1")
    assert dist._state("/data", "{}", False, "run1") is a  # kept for the run's other tasks
    dist._state("/data", "{}", False, "run2")
    assert [k[4] for k in dist._CACHE] == ["run2"]


class _Reached(Exception):
    """Raised by the fake client once the checks before the first task have passed."""


def _fake_distributed(codes):
    from types import SimpleNamespace as NS

    from bevclassic import dist

    class Client:
        def __init__(self, address, timeout=None, set_as_default=False):
            pass

        def wait_for_workers(self, n, timeout=None):
            pass

        def run(self, fn, *args):
            return {"tcp://w1:1": ""} if fn is dist._can_open else dict(codes)

        def scheduler_info(self):
            raise _Reached

        def close(self):
            pass
    return NS(Client=Client, KilledWorker=RuntimeError)


@pytest.mark.parametrize("where", ["/elsewhere/bevclassic", None])
def test_a_worker_with_this_code_at_another_path_is_accepted_and_other_code_is_refused(monkeypatch, where):
    from bevclassic import dist
    from bevclassic.errors import BevError

    digest, _, _ = dist.code_fingerprint().partition(" ")
    code = f"{digest} ({where})" if where else f"0123456789ab ({dist.code_fingerprint().split(' ', 1)[1]})"
    monkeypatch.setattr(dist, "require_distributed", lambda: _fake_distributed({"tcp://w1:1": code}))
    if where:  # the same files at another install path: the checks pass and the run goes on
        with pytest.raises(_Reached):
            dist.run_on_dask("tcp://head:8786", "/data", {}, ["a"], None)
    else:
        with pytest.raises(BevError, match="run other bevclassic code than this client"):
            dist.run_on_dask("tcp://head:8786", "/data", {}, ["a"], None)
