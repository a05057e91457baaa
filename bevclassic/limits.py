"""Process-wide resource limits: a value set for this process, else an environment variable,
else a default (the raster size, the points of a cloud, the index cache's size)."""
from __future__ import annotations

import os
from typing import Any, Callable

from ._checks import is_finite_number
from .errors import InputError


_ALL: list["Limit"] = []


class Limit:
    """One limit. ``parse(value, where)`` turns a set or environment value into the limit, or
    raises naming ``where`` (the setter's name or the variable)."""

    def __init__(self, env: str, default: Any, parse: Callable[[Any, str], Any]):
        self.env, self.default, self.parse = env, default, parse
        self._override = None
        _ALL.append(self)

    def set(self, value, where: str) -> None:
        """This process's limit (None: back to the environment or the default)."""
        self._override = None if value is None else self.parse(value, where)

    def get(self):
        """The limit in force: the one set, else ``$env``, else the default (also for an empty variable)."""
        if self._override is not None:
            return self._override
        value = os.environ.get(self.env)
        return self.default if value is None or not value.strip() else self.parse(value, self.env)


def positive_number(value: Any, where: str, what: str) -> float:
    """A limit's value, a number or its text (an environment variable's, ``" 512 "``), as a positive finite
    float, else an InputError naming ``where`` and the value as given ("{what} must be a positive number, got
    '-3'")."""
    v = value
    if isinstance(value, str):
        try:
            v = float(value)
        except ValueError:
            pass
    if not is_finite_number(v, positive=True):
        raise InputError(f"{what} must be a positive number, got {value!r}", key=where)
    return float(v)


def overrides() -> dict[str, str]:
    """The limits set in this process, as the environment variables that give a child process the same
    (eval's pool workers are spawned: a limit set with ``set_max_raster_mb`` is this process's only)."""
    return {lim.env: repr(lim._override) for lim in _ALL if lim._override is not None}
