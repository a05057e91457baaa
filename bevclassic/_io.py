"""Reading JSON files with errors that name the file and the line: written once."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import InputError


def load_json(path: str | Path, *, what: str = "file", error: type[InputError] = InputError) -> Any:
    """Parse a JSON file; a missing file, malformed JSON or non-UTF-8 bytes raise ``error``
    naming the file (and the line for malformed JSON). ``what`` names the file in the
    not-found message ("map file", "nuScenes table" ...)."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} not found", file=path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise error(f"malformed JSON ({e.msg} at line {e.lineno} column {e.colno})",
                    file=path, line=e.lineno) from None
    except UnicodeDecodeError as e:
        raise error(f"not a UTF-8 text file ({e.reason})", file=path) from None
