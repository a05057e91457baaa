"""What the two readers of OSM XML (:mod:`.osm`, :mod:`.lanelet2`) share: opening a plain or compressed file, the
lines of an element or a tag in it (on an error path only: neither parser keeps line numbers), and their two
refusals, a tag key or an element id given twice."""
from __future__ import annotations

import contextlib
import re
from pathlib import Path
from typing import Iterator, Sequence

from ..errors import InputError

__all__ = ["xml_opener", "xml_lines", "lines_of", "line_of", "check_unique_tags", "given_twice"]


def xml_opener(path: Path):
    """How to open ``path`` as the bytes of its OSM XML: ``open``, ``gzip.open`` or ``bz2.open`` by its
    ending, whatever its case; None for a ``.pbf`` (or another ending)."""
    name = path.name.lower()
    if name.endswith(".osm"):
        return open
    if name.endswith(".osm.gz"):
        import gzip

        return gzip.open
    if name.endswith(".osm.bz2"):
        import bz2

        return bz2.open
    return None


def xml_lines(path: Path) -> Iterator[str]:
    """The text lines of an OSM XML, plain or compressed (1-based with ``enumerate(..., 1)``), on an error path
    only; nothing for a ``.pbf``. A name of another ending (a Lanelet2 map read as ``--format lanelet2``) is
    read as plain XML."""
    import io

    name = path.name.lower()
    opener = xml_opener(path) or (None if name.endswith(".pbf") else open)
    if opener is None:
        return
    try:
        # the wrapper closed too: left to the collector, it was an "unclosed file" ResourceWarning
        with opener(path, "rb") as f, io.TextIOWrapper(f, encoding="utf-8", errors="replace") as text:
            yield from text
    except (OSError, EOFError):  # a compressed file cut short: the lines read so far were searched
        return


def _element_start(element: str, eid: str) -> re.Pattern:
    return re.compile(rf"<{element}\s[^>]*?\bid\s*=\s*[\"']{re.escape(eid)}[\"']")


def lines_of(path: Path, element: str, eid: str | None, *, first: bool = False) -> list[int]:
    """The 1-based lines of every ``<element ... id='eid'`` in the file (only the first: ``first``)."""
    if eid is None:
        return []
    pat = _element_start(element, eid)
    out = []
    with contextlib.closing(xml_lines(path)) as rows:  # closed at once when the first is enough
        for i, text in enumerate(rows, 1):
            if pat.search(text):
                out.append(i)
                if first:
                    break
    return out


def line_of(path: Path, element: str, eid: str | None) -> int | None:
    """The 1-based line of ``<element ... id='eid'`` in the file, else None."""
    lines = lines_of(path, element, eid, first=True)
    return lines[0] if lines else None


def _second_tag_line(path: Path, element: str, eid: str, key: str) -> int | None:
    """The 1-based line of the second ``<tag k='key'`` inside ``<element id='eid'>``, else None."""
    start = _element_start(element, eid)
    tag = re.compile(r"<tag\s[^>]*?\bk\s*=\s*[\"']" + re.escape(key) + r"[\"']")
    inside, seen = False, 0
    with contextlib.closing(xml_lines(path)) as rows:
        for i, text in enumerate(rows, 1):
            if not inside:
                m = start.search(text)
                if m is None:
                    continue
                inside, text = True, text[m.end():]
            seen += len(tag.findall(text))
            if seen >= 2:
                return i
            if f"</{element}>" in text:
                return None
    return None


def check_unique_tags(pairs: Sequence[tuple[str, str]], element: str, eid, path: Path, xml: Path) -> None:
    """Refuse an element whose tags ``pairs`` ((key, value), in file order) give one key twice (``highway=footway``
    and ``highway=primary``): OSM's data model has one value a key (the API refuses such an element), while
    libosmium keeps both (a reader takes the first it meets) and a dict the last, so a hand-edited file's way read
    as either, without a word. Names ``path`` and the second tag's line in the XML ``xml`` (``path`` or its
    decompressed copy)."""
    keys = [k for k, _ in pairs]
    if len(set(keys)) == len(keys):
        return
    k = next(key for i, key in enumerate(keys) if key in keys[:i])
    values = [v for key, v in pairs if key == k]
    raise InputError(f"tag {k!r} given twice ({', '.join(map(repr, values))}): an element has one value a key, "
                     f"and readers differ on which one counts", file=path,
                     line=_second_tag_line(xml, element, str(eid), k), key=f"{element} {eid}.{k}")


def given_twice(path: Path, xml: Path, element: str, eid: str, *, map_kind: str) -> InputError:
    """The error of an element id given twice in ``path`` (searched in the XML ``xml``), naming both lines when
    the file has lines: which of the two ``map_kind`` elements was meant cannot be told."""
    lines = lines_of(xml, element, eid)
    where = f" (lines {' and '.join(map(str, lines[:2]))})" if lines else ""
    return InputError(f"{element} {eid} is given twice{where}: an id names one element of {map_kind}, which of "
                      f"the two was meant cannot be told", file=path, line=lines[1] if len(lines) > 1 else None,
                      key=f"{element} {eid}")
