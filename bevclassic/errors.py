"""Exception types that say where a problem is.

Every error about input data names the file, and where it applies the line
number and the key, so a user can find and fix the offending byte.
"""
from __future__ import annotations

from pathlib import Path


class BevError(Exception):
    """Base class of all bevclassic errors."""


class ConfigError(BevError, ValueError):
    """A configuration value or key is wrong (unknown key, bad type, bad value)."""


class InputError(BevError, ValueError):
    """Bad input data, located by file, line (1-based) and key.

    Parameters
    ----------
    message : str
        What is wrong.
    file : path-like, optional
        The file that holds the bad data.
    line : int, optional
        1-based line number inside ``file`` (JSON-lines files).
    key : str, optional
        The JSON key / field that is bad, dotted for nesting (``pose.yaw``).
    """

    def __init__(self, message: str, *, file: str | Path | None = None,
                 line: int | None = None, key: str | None = None):
        self.file = None if file is None else str(file)
        self.line = line
        self.key = key
        self.reason = message
        where = []
        if self.file is not None:
            where.append(self.file + (f":{line}" if line is not None else ""))
        if key is not None:
            where.append(f"key '{key}'")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class DatasetError(InputError):
    """A dataset in format v1 does not follow the format document."""


class ConfigFileError(InputError, ConfigError):
    """A settings file (a preset file, a p_2m table, a level file) cannot be read as JSON: located like
    bad input (file, line), and a configuration error to whoever catches those."""


class WorkerDiedError(BevError, RuntimeError):
    """A worker process of a run died (killed, out of memory, a native crash); finished work is kept."""


class MissingExtraError(BevError, ImportError):
    """An optional dependency is not installed; the message names the extra."""


def closest(name, choices, *, cutoff: float = 0.6) -> str | None:
    """The choice ``name`` was likely meant as: one equal to it but for case, else the closest by difflib at
    ``cutoff``; None when none is close."""
    import difflib

    names = [str(c) for c in choices]
    same = next((c for c in names if c.lower() == str(name).lower()), None)
    if same is not None:
        return same
    close = difflib.get_close_matches(str(name), names, n=1, cutoff=cutoff)
    return close[0] if close else None


def did_you_mean(name, choices, *, cutoff: float = 0.6) -> str:
    """``"; did you mean 'x'?"`` for the choice closest to ``name`` (:func:`closest`), else ``""``: the one
    hint of every "unknown name" error."""
    like = closest(name, choices, cutoff=cutoff)
    return f"; did you mean '{like}'?" if like is not None else ""
