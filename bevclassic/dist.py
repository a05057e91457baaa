"""Evaluation on a Dask cluster: ``bevclassic eval DATASET --out DIR --scheduler tcp://HOST:PORT``.

The samples run as tasks on an existing cluster (``dask scheduler`` + ``dask worker``,
dask-jobqueue on SLURM, Kubernetes); this process (the client) is the only writer of
predictions.jsonl, so resume, torn-line repair and "no sample lost" work as in a local
run (:func:`bevclassic.evaluation.evaluate` does all of that; this module only replaces
its local loop).

* A task is a short run of consecutive samples (the local pool's chunks: ordered by map
  and window, at most 8), so a worker keeps one window's index for the samples that
  share it. Each worker thread opens the dataset and builds the localizer once per run
  and keeps them between that run's tasks (:func:`_state`): a map and its index are loaded
  once per worker and run, not per task. Not across runs: workers outlive them, and a
  dataset rewritten in place between two runs (``synth --overwrite``) was read from the
  first run's records (every sample "no sample with id ...", or its old pose and window).
* A worker that dies mid-run loses nothing that was written: the scheduler re-runs its
  tasks on the others (Dask's own rescheduling; ``retries`` also re-runs a task that
  raised outside the per-sample error handling).
* A cluster left with no worker at all for ``connect_timeout_s`` (30 s) stops the run with that said
  (Dask would wait for one forever), as does a client that lost its scheduler; either way the written
  lines are kept and the same command resumes.
* Every worker must see the dataset at the same absolute path (a shared file system);
  this is checked on every worker before any task is sent.

Needs the ``dist`` extra (``pip install 'bevclassic[dist]'``, i.e. ``dask[distributed]``);
imported only when ``--scheduler`` is given.
"""
from __future__ import annotations

import json
import re
import threading
import time
import uuid
from concurrent.futures import CancelledError
from typing import Callable, Sequence

from .errors import BevError, ConfigError, MissingExtraError

__all__ = ["run_on_dask", "localize_chunk_task", "require_distributed", "check_scheduler_address",
           "code_fingerprint"]

#: the schemes a Dask scheduler listens on (distributed.comm's backends that cross processes)
SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")
_ADDRESS = re.compile(r"^(?:(?P<scheme>[^:/]*)://)?(?P<host>\[[0-9A-Fa-f:.%]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]+)$")

#: (thread, dataset folder, config JSON, allow_outside, run id) -> {"dataset", "localizer"} on a worker
_CACHE: dict[tuple, dict] = {}
_CACHE_LOCK = threading.Lock()


def require_distributed():
    try:
        import distributed
    except ImportError as exc:
        raise MissingExtraError(f"--scheduler needs Dask's distributed scheduler, which could not be "
                                f"imported ({exc}); install it with: pip install 'bevclassic[dist]'") from exc
    return distributed


def check_scheduler_address(address: str) -> str:
    """``address`` if it reads as a scheduler address (``[scheme://]HOST:PORT``), else a
    :class:`~bevclassic.errors.ConfigError` saying what is wrong. Checked before any work:
    distributed itself waits 60 s on a malformed one, then raises from its event loop."""
    m = _ADDRESS.match(address) if isinstance(address, str) else None
    form = "expected tcp://HOST:PORT (or tls://, ws://, wss://, ucx://), e.g. tcp://head:8786"
    if m is None:
        raise ConfigError(f"--scheduler {address!r} is not a Dask scheduler address: {form}")
    scheme, port = m.group("scheme"), int(m.group("port"))
    if scheme is not None and scheme not in SCHEMES:
        raise ConfigError(f"--scheduler {address!r}: {scheme!r} is not a scheme Dask speaks; {form}")
    if not 1 <= port <= 65535:
        raise ConfigError(f"--scheduler {address!r}: port {port} is not in 1..65535")
    return address


def _state(root: str, cfg_json: str, allow_outside: bool = False, run_id: str = "") -> dict:
    """This worker thread's dataset and localizer for the run ``run_id``, built on its first task and
    kept for its others; a worker serving another run drops the old ones (memory: one run's)."""
    key = (threading.get_ident(), root, cfg_json, allow_outside, run_id)
    state = _CACHE.get(key)
    if state is None:
        from ._malloc import keep_large_buffers
        from .evaluation import _open_state

        keep_large_buffers()  # a Dask worker process runs our tasks: large buffers reused, not mapped anew
        state = _open_state(root, json.loads(cfg_json), allow_outside)
        with _CACHE_LOCK:
            for k in [k for k in _CACHE if k[1:] != key[1:]]:
                del _CACHE[k]
            _CACHE[key] = state
    return state


def localize_chunk_task(root: str, cfg_json: str, ids: Sequence[str], allow_outside: bool = False,
                        run_id: str = "") -> list:
    """The task a worker runs: localize ``ids`` with the run's cached state (Predictions)."""
    from .evaluation import _localize_one

    state = _state(root, cfg_json, allow_outside, run_id)
    return [_localize_one(i, state) for i in ids]


_FINGERPRINT: list[str] = []


def code_fingerprint() -> str:
    """A short hash of this bevclassic's code and data files (``*.py``, ``*.json`` of the package), computed
    once per process: the client and every worker must run the same code, or one run mixes predictions of
    two versions (``__version__`` does not change between commits)."""
    if not _FINGERPRINT:
        import hashlib
        from pathlib import Path

        root = Path(__file__).resolve().parent
        h = hashlib.sha1()
        for f in sorted(p for ext in ("*.py", "*.json") for p in root.rglob(ext) if "__pycache__" not in p.parts):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
        _FINGERPRINT.append(f"{h.hexdigest()[:12]} ({root})")
    return _FINGERPRINT[0]


def _can_open(root: str, allow_outside: bool = False) -> str:
    """Run on every worker first: '' when the dataset opens there, else why not."""
    try:
        from .dataset import Dataset

        Dataset(root, allow_outside=allow_outside)
        return ""
    except Exception as exc:  # noqa: BLE001 - reported to the client as text
        return f"{type(exc).__name__}: {exc}"


def _workers_now(client) -> int | None:
    """How many workers the scheduler has now (None when it cannot be asked: a lost scheduler, whose
    cancelled tasks say so themselves)."""
    try:
        return len(client.scheduler_info()["workers"])
    except Exception:  # noqa: BLE001 - any failure to ask is "cannot tell", not "none"
        return None


def _as_completed_while_workers(distributed, client, futures, address: str, wait_s: float,
                                progress: Callable[[], str], *, poll_s: float = 0.1, check_every_s: float = 2.0):
    """``distributed.as_completed(futures)``, but a cluster left with no worker for ``wait_s`` raises
    BevError: Dask keeps such tasks waiting for a worker forever, so a run whose workers all died
    (killed, pre-empted, their job's time up) hung without a word."""
    ac = distributed.as_completed(futures, loop=client.loop)
    last_check = time.monotonic()
    none_since = None
    while not ac.is_empty():
        batch = ac.next_batch(block=False)
        if batch:
            none_since = None
            yield from batch
            continue
        time.sleep(poll_s)
        now = time.monotonic()
        if now - last_check < check_every_s:
            continue
        last_check = now
        if _workers_now(client) != 0:
            none_since = None
            continue
        none_since = now if none_since is None else none_since
        if now - none_since >= wait_s:
            raise BevError(f"the Dask cluster at {address} has had no worker for {now - none_since:.0f} s, so "
                           f"nothing is running ({progress()}); finished samples are kept in predictions.jsonl: "
                           f"start workers (dask worker {address}) and re-run to resume")


def run_on_dask(address: str, root: str, cfg: dict, ids: Sequence[str], writer,
                on_result: Callable | None = None, *, retries: int = 2, allow_outside: bool = False,
                connect_timeout_s: float = 30.0) -> None:
    """Localize ``ids`` on the cluster at ``address``, writing each prediction with
    ``writer`` (a :class:`~bevclassic.dataset.PredictionWriter`) as its task finishes."""
    check_scheduler_address(address)
    distributed = require_distributed()
    from .evaluation import chunk_ids

    why = None
    built: list = []

    class _Client(distributed.Client):  # keeps a handle on a client whose start fails (see below)
        def start(self, **kwargs):
            built.append(self)
            return super().start(**kwargs)

    try:
        client = _Client(address, timeout=f"{connect_timeout_s}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:  # ValueError: an address distributed cannot parse
        why = f"cannot reach the Dask scheduler at {address}: {exc}"
    except Exception as exc:  # noqa: BLE001 - e.g. a server that is no scheduler: its reply read as a
        # frame length gave a MemoryError of 3 EiB
        why = (f"cannot talk to a Dask scheduler at {address}: its answer is not Dask's "
               f"({type(exc).__name__}: {str(exc)[:200]}); is that the scheduler's address and port?")
    if why is not None:
        # a client whose handshake failed hangs 2 x timeout in close() (from __del__ at exit, with
        # a traceback): close it briefly now, then mark it closed so that __del__ does nothing
        for c in built:
            try:
                c.close(timeout=2)
            except Exception:  # noqa: BLE001 - best effort; what matters is the message below
                pass
            c.status = "closed"
            try:
                c._loop_runner.stop()
            except Exception:  # noqa: BLE001
                pass
        raise BevError(why)
    futures = []
    try:
        try:
            client.wait_for_workers(1, timeout=connect_timeout_s)
        except TimeoutError:
            raise BevError(f"the Dask scheduler at {address} has no workers "
                           f"(waited {connect_timeout_s:g} s); start some with: dask worker {address}") from None
        try:
            answers = client.run(_can_open, root, allow_outside)
        except Exception as exc:  # noqa: BLE001 - e.g. bevclassic not importable on a worker
            raise BevError(f"the Dask workers at {address} cannot run bevclassic ({type(exc).__name__}: {exc}); "
                           f"install the same bevclassic on every worker") from None
        here = code_fingerprint()
        try:
            codes = client.run(code_fingerprint)
        except Exception as exc:  # noqa: BLE001 - a worker whose bevclassic has no such function: older code
            raise BevError(f"the Dask workers at {address} run another bevclassic than this client "
                           f"({type(exc).__name__}: {exc}); install the same bevclassic on every worker") from None
        other = {w: code for w, code in codes.items() if code.split()[0] != here.split()[0]}
        if other:  # the task signature changed: "TypeError: localize_chunk_task() takes from 3 to 4 ..." after retries
            w, code = next(iter(other.items()))
            raise BevError(f"{len(other)} Dask worker(s) run other bevclassic code than this client (code {code} on "
                           f"{w}; here {here}); install the same bevclassic on every worker")
        bad = {w: why for w, why in answers.items() if why}
        if bad:
            w, why = next(iter(bad.items()))
            raise BevError(f"{len(bad)} Dask worker(s) cannot open the dataset {root} (every worker must see "
                           f"it at this path), e.g. {w}: {why}")
        n_workers = len(client.scheduler_info()["workers"])
        cfg_json = json.dumps(cfg)  # keys in their order: a mapping option's order means something (channels)
        run_id = uuid.uuid4().hex  # the workers' state is this run's: the dataset as it is now
        # submitted in window order: the scheduler runs earlier submissions first
        futures = [client.submit(localize_chunk_task, root, cfg_json, chunk, allow_outside, run_id, pure=False,
                                 retries=retries,
                                 key=f"bevclassic-localize-{chunk[0]}-{uuid.uuid4().hex[:12]}")
                   for chunk in chunk_ids(list(ids), n_workers)]
        finished = 0

        def progress() -> str:
            return f"{finished} of the {len(ids)} samples this run localizes written"

        for fut in _as_completed_while_workers(distributed, client, futures, address, connect_timeout_s, progress):
            try:
                preds = fut.result()
            except distributed.KilledWorker as exc:
                raise BevError(f"Dask gave up on a task after its workers died repeatedly ({exc}); finished "
                               f"samples are kept in predictions.jsonl, re-run to resume") from None
            except CancelledError as exc:  # the client lost its scheduler: every task left is cancelled
                said = " ".join(str(exc).split())
                lost = "scheduler-connection-lost" in said
                raise BevError((f"lost the connection to the Dask scheduler at {address} mid-run" if lost else
                                "a Dask task was cancelled by someone else than this run") +
                               f" ({said[:300]}); {progress()}; finished samples are kept in predictions.jsonl, "
                               f"re-run to resume") from None
            except Exception as exc:  # noqa: BLE001 - a task that failed outside the per-sample handling
                raise BevError(f"a Dask task failed after {retries} retries ({type(exc).__name__}: {exc}); "
                               f"finished samples are kept in predictions.jsonl, re-run to resume") from None
            for pred in preds:
                writer.write(pred)
                finished += 1
                if on_result:
                    on_result(pred)
            fut.release()
    finally:
        if futures:
            client.cancel([f for f in futures if not f.done()])
        client.close()
