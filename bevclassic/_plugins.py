"""Import the built-in stage modules of a package, tolerating ones not shipped.

A stage module that exists but fails to import is an error (it is a bug); one that
is absent (an optional part of the toolkit not installed) is skipped.
"""
from __future__ import annotations

import importlib


def import_stage_modules(package: str, names: list[str]) -> list[str]:
    loaded = []
    for name in names:
        full = f"{package}.{name}"
        try:
            importlib.import_module(full)
        except ModuleNotFoundError as e:
            if e.name != full:
                raise
            continue
        loaded.append(name)
    return loaded
