"""What is wrong with a file given as a torch checkpoint, said before (or instead of) ``torch.load``'s own words.

``torch.load`` of a JSON file or a PNG answered with ten lines on ``weights_only`` that advised loading it
with ``weights_only=False`` ("will likely succeed"): the file was no torch file at all. A checkpoint cut short
(a copy stopped) said "failed finding central directory. This is an internal miniz error ...".
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["torch_file_problem", "load_error_text"]

_ZIP_HEAD, _ZIP_END = b"PK\x03\x04", b"PK\x05\x06"
#: the end-of-central-directory record is the last 22 bytes plus a comment of at most 65535
_ZIP_TAIL = 22 + 65535


def _looks_like(head: bytes) -> str:
    if head.startswith(b"\x89PNG"):
        return "a PNG image"
    if head.startswith(b"\xff\xd8"):
        return "a JPEG image"
    if head.lstrip()[:1] in (b"{", b"["):
        return "a JSON file"
    if head.startswith(b"\x93NUMPY"):
        return "a numpy .npy file"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        return "some other binary file"
    return "a text file"


def torch_file_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be a ``torch.save`` file (a zip archive, or the legacy pickle format), from its
    first and last bytes; None when it may be one (``torch.load`` decides the rest)."""
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        return "is empty (0 bytes): not a torch file"
    with open(path, "rb") as f:
        head = f.read(16)
        if head.startswith(_ZIP_HEAD):
            f.seek(max(size - _ZIP_TAIL, 0))
            if _ZIP_END not in f.read():
                return "is a torch (zip) file without its end: a truncated file (copy cut short?)"
            return None
    if head[:1] == b"\x80":  # a pickle (protocol 2+): torch.save's legacy format
        return None
    return f"is not a torch file: it begins {head[:8]!r}, {_looks_like(head)}"


def load_error_text(exc: BaseException) -> str:
    """The first line of ``torch.load``'s error (the rest is advice about ``weights_only``)."""
    lines = [ln for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")
