"""Predictions in format v1: ``predictions.jsonl``, one line per sample, its reader and its writer.

A line holds the sample's ``id``, the chosen ``cell`` and ``pose``, ``score``, ``ok``, ``time_s`` and, when the
producer estimates it, ``p_2m`` and ``hypotheses`` (``docs/dataset-format.md``, Predictions); other keys are
kept (:attr:`Prediction.extra`). :class:`PredictionWriter` appends one line at a time, flushed and synced, so a
killed run loses at most the line being written, which :func:`read_predictions` repairs (a torn tail).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

from . import _io
from ._checks import finite_number, is_finite_number
from ._io import named_os_error, read_jsonl
from .errors import InputError
from .geometry import Pose2D

__all__ = ["Hypothesis", "Prediction", "read_predictions", "PredictionWriter", "DIGEST_KEY"]


def _whole(v):
    """A JSON number that is a whole number as an int (``10.0`` is ``10`` in JSON's data model, and
    writers such as numpy's floats or JavaScript give it so); anything else as it is."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


@dataclass(frozen=True)
class Hypothesis:
    """A pose the localizer could not rule out, with its own probability of being within 2 m."""

    pose: Pose2D
    p_2m: float

    def to_dict(self) -> dict:
        return {"pose": self.pose.to_dict(), "p_2m": float(self.p_2m)}


def _probability(v, *, key, **where) -> float:
    if not is_finite_number(v) or not 0.0 <= float(v) <= 1.0:
        raise InputError(f"must be a number in [0, 1], got {v!r}", key=key, **where)
    return float(v)


#: the keys of a prediction line the format defines; the others are kept in ``Prediction.extra``
_FORMAT_KEYS = frozenset({"id", "cell", "pose", "score", "ok", "time_s", "p_2m", "hypotheses"})


@dataclass(frozen=True)
class Prediction:
    """One line of predictions.jsonl.

    ``p_2m`` is the calibrated probability that ``pose`` is within 2 m of the truth
    (None when the producer wrote none: the integrity metrics are then absent, not
    zero); ``hypotheses`` are other poses the localizer could not rule out, best first.
    """

    id: str
    cell: tuple[int, int] | None
    pose: Pose2D | None
    score: float = 0.0
    ok: bool = True
    time_s: float = 0.0
    extra: dict = field(default_factory=dict)
    p_2m: float | None = None
    hypotheses: tuple[Hypothesis, ...] = ()
    #: where the line was read (file, 1-based line), for errors found when it is scored
    source: tuple[str, int] | None = field(default=None, compare=False, repr=False)

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"id": self.id}
        if self.cell is not None:
            d["cell"] = [int(self.cell[0]), int(self.cell[1])]
        if self.pose is not None:
            d["pose"] = self.pose.to_dict()
        d["score"] = float(self.score)
        d["ok"] = bool(self.ok)
        d["time_s"] = float(self.time_s)
        if self.p_2m is not None:
            d["p_2m"] = float(self.p_2m)
        if self.hypotheses:
            d["hypotheses"] = [h.to_dict() for h in self.hypotheses]
        for k, v in self.extra.items():
            d.setdefault(k, v)
        return d

    @classmethod
    def from_dict(cls, d: Any, *, file=None, line=None, extra: bool = True) -> "Prediction":
        """Parse one line; with ``extra`` False the keys beyond the format's are not kept (see
        :func:`read_predictions`)."""
        where = dict(file=file, line=line)
        if not isinstance(d, Mapping):
            raise InputError("each line must be a JSON object", **where)
        if not isinstance(d.get("id"), str):
            raise InputError("missing or non-string id", key="id", **where)
        cell = d.get("cell")
        if cell is not None:
            cell = [_whole(v) for v in cell] if isinstance(cell, list) else cell
            if (not isinstance(cell, list) or len(cell) != 2
                    or not all(isinstance(v, int) and not isinstance(v, bool) for v in cell)):
                raise InputError(f"must be [row, col] integers, got {cell!r}", key="cell", **where)
            cell = (cell[0], cell[1])
        pose = Pose2D.from_dict(d["pose"], key="pose", **where) if d.get("pose") is not None else None
        ok = d.get("ok", pose is not None)
        if not isinstance(ok, bool):
            raise InputError(f"must be true or false, got {ok!r}", key="ok", **where)
        score = d.get("score", 0.0)
        time_s = d.get("time_s", 0.0)
        for k, v in (("score", score), ("time_s", time_s)):
            finite_number(v, key=k, **where)
        if time_s < 0:
            raise InputError(f"must be >= 0 (seconds), got {time_s!r}", key="time_s", **where)
        p_2m = d.get("p_2m")
        if p_2m is not None:
            p_2m = _probability(p_2m, key="p_2m", **where)
        hyps = d.get("hypotheses")
        hyps = [] if hyps is None else hyps
        if not isinstance(hyps, list):  # {} or 0 too: not "no hypotheses"
            raise InputError(f"must be a list, got {type(hyps).__name__}", key="hypotheses", **where)
        hypotheses = []
        for i, h in enumerate(hyps):
            key = f"hypotheses[{i}]"
            if not isinstance(h, Mapping) or "pose" not in h:
                raise InputError("must be an object with 'pose' and 'p_2m'", key=key, **where)
            hypotheses.append(Hypothesis(Pose2D.from_dict(h["pose"], key=f"{key}.pose", **where),
                                         _probability(h.get("p_2m"), key=f"{key}.p_2m", **where)))
        others = {k: v for k, v in d.items() if k not in _FORMAT_KEYS} if extra else {}
        return cls(d["id"], cell, pose, float(score), ok, float(time_s), others, p_2m, tuple(hypotheses),
                   (str(file), line) if file is not None else None)


def _repair_torn_tail(path: Path) -> None:
    """Cut a last line without its newline (a kill mid-write), or end it when it is complete.
    Reads only the tail: the file is not loaded whole."""
    with open(path, "r+b") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return
        cut, pos = 0, size
        while pos > 0 and size - pos <= _io.MAX_LINE_BYTES:
            step = min(1 << 16, pos)
            pos -= step
            f.seek(pos)
            k = f.read(step).rfind(b"\n")
            if k >= 0:
                cut = pos + k + 1
                break
        if size - cut > _io.MAX_LINE_BYTES:  # no line of ours is this long: not cut, said
            raise InputError(f"last line longer than {_io.MAX_LINE_BYTES} bytes: not a predictions file?",
                             file=path)
        f.seek(cut)
        try:
            json.loads(f.read())
            f.seek(size)
            f.write(b"\n")  # a complete line that only lacks its newline
        except (json.JSONDecodeError, UnicodeDecodeError):
            f.truncate(cut)


def read_predictions(path: str | Path, *, repair_torn_tail: bool = False,
                     extra: bool = True) -> dict[str, Prediction]:
    """Read predictions.jsonl into {id: Prediction}; an id on two lines is an error naming both.

    A run killed mid-write can leave a last line without its newline. With
    ``repair_torn_tail`` such a line is cut off (it is re-done on resume); anywhere else a
    malformed line is an error naming the line. With ``extra`` False each line keeps only the
    format's keys, all that scoring reads: bevclassic's own lines also carry ``cell_scores`` and stage
    timings, about 7 KB a line in memory against 1 KB without (0.7 GB for a run of 100,000 samples).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", file=path)
    if repair_torn_tail:
        _repair_torn_tail(path)
    out: dict[str, Prediction] = {}
    lines: dict[str, int] = {}
    for line, obj in read_jsonl(path):
        p = Prediction.from_dict(obj, file=path, line=line, extra=extra)
        if p.id in lines:
            raise InputError(f"duplicate id {p.id!r}: also on line {lines[p.id]} (two runs wrote into one "
                             f"folder?)", file=path, line=line, key="id")
        lines[p.id] = line
        out[p.id] = p
    return out


#: key of a prediction line holding :meth:`~bevclassic.dataset.Dataset.digest` of its sample (toolkit extension)
DIGEST_KEY = "sample_digest"


class PredictionWriter:
    """Append predictions one line at a time, flushed and synced, so a killed run loses at most the line being
    written (which :func:`read_predictions` repairs). ``digests`` ({id: :meth:`~bevclassic.dataset.Dataset.digest`})
    are written into each line under :data:`DIGEST_KEY`. ``done`` holds the lines already in the file and those
    written since, without their keys beyond the format's (a resumed run of many samples held each line's
    ``cell_scores`` and timings a second time)."""

    def __init__(self, path: str | Path, *, digests: Mapping[str, str] | None = None,
                 guard: Callable[[], None] | None = None):
        self.path = Path(path)
        self.digests = digests or {}
        self.guard = guard  # called before each line: raises when this writer may no longer write (a lost lock)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.done: dict[str, Prediction] = (read_predictions(self.path, repair_torn_tail=True, extra=False)
                                            if self.path.exists() else {})
        self._f = open(self.path, "a", encoding="utf-8")

    def write(self, pred: Prediction) -> None:
        if self.guard is not None:
            self.guard()
        if pred.id in self.digests:
            pred = replace(pred, extra={**pred.extra, DIGEST_KEY: self.digests[pred.id]})
        try:
            self._f.write(json.dumps(pred.to_dict(), separators=(",", ":")) + "\n")
            self._f.flush()
            os.fsync(self._f.fileno())
        except OSError as e:
            raise self._named(e) from None
        self.done[pred.id] = replace(pred, extra={})

    def _named(self, e: OSError) -> OSError:
        """``e`` naming this file (a full disk said only "No space left on device")."""
        return named_os_error(e, self.path, " (the finished lines are kept; a re-run resumes)")

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._f.close()
            except OSError as e:  # the rest of a line that did not fit: repaired as a torn tail on resume
                raise self._named(e) from None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
