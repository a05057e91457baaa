"""The eval/ scripts loaded as modules for their tests (the benchmarks are scripts, not a package)."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

EVAL = Path(__file__).resolve().parents[1] / "eval"


def load_eval(name: str):
    """``eval/<name>.py`` as module ``name``, loaded once per test session; ``eval/`` is on
    ``sys.path`` while it loads, for the scripts that import their siblings."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, EVAL / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    sys.path.insert(0, str(EVAL))
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        del sys.modules[name]
        raise
    finally:
        sys.path.remove(str(EVAL))
    return mod
