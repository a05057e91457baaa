"""Process-wide resource limits: a value set for this process, else an environment variable,
else a default (the raster size, the points of a cloud, the index cache's size)."""
from __future__ import annotations

import os
from typing import Any, Callable


class Limit:
    """One limit. ``parse(value, where)`` turns a set or environment value into the limit, or
    raises naming ``where`` (the setter's name or the variable)."""

    def __init__(self, env: str, default: Any, parse: Callable[[Any, str], Any]):
        self.env, self.default, self.parse = env, default, parse
        self._override = None

    def set(self, value, where: str) -> None:
        """This process's limit (None: back to the environment or the default)."""
        self._override = None if value is None else self.parse(value, where)

    def get(self):
        """The limit in force: the one set, else ``$env``, else the default (also for an empty variable)."""
        if self._override is not None:
            return self._override
        value = os.environ.get(self.env)
        return self.default if value is None or not value.strip() else self.parse(value, self.env)
