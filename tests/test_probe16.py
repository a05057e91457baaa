"""Session 16's probe (eval/results/probe16_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file / line / key, or the right result)."""
from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from bevclassic.errors import InputError


def _png(path, img: np.ndarray, depth: int, color: int = 0) -> None:
    """A grey PNG of ``depth`` bits per pixel written by hand (cv2 writes only 8 and 16)."""
    h, w = img.shape
    per = 8 // depth
    rows = []
    for r in range(h):
        vals = np.concatenate([img[r].astype(np.uint8), np.zeros((-w) % per, np.uint8)]).reshape(-1, per)
        packed = np.zeros(len(vals), np.uint8)
        for k in range(per):
            packed |= (vals[:, k] << (8 - depth * (k + 1))).astype(np.uint8)
        rows.append(b"\x00" + packed.tobytes())

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"".join(rows)))
                     + chunk(b"IEND", b""))


# --- a query PNG of fewer than 8 bits is refused from its header, not decoded scaled ---------------
def test_a_query_png_of_4_or_1_bit_is_refused_naming_line_key_and_depth(tmp_path):
    import cv2

    from bevclassic.dataset import validate_dataset
    from bevclassic.synth import write_dataset

    d = tmp_path / "d"
    write_dataset(d, seed=31, samples=2, town_size_m=800.0)
    lines = [json.loads(t) for t in (d / "samples.jsonl").read_text().splitlines()]
    q = cv2.imread(str(d / lines[0]["query"]), cv2.IMREAD_UNCHANGED)
    # drivable_area alone, as a 4-bit grey PNG: the decoder gives 17 (bits 0 and 4), which read as
    # drivable_area + carpark_area without a word
    _png(d / lines[0]["query"], (q & 1).astype(np.uint8), 4)
    assert cv2.imread(str(d / lines[0]["query"]), cv2.IMREAD_UNCHANGED).max() == 17
    _png(d / lines[1]["query"], (q & 1).astype(np.uint8), 1)  # PIL's Image.fromarray(bool mask).save
    _, errors, _ = validate_dataset(d)
    assert len(errors) == 2, errors
    assert "samples.jsonl:1, key 'query'" in errors[0] and "8-bit PNG bitmask, got grayscale at 4 bit" in errors[0]
    assert "samples.jsonl:2, key 'query'" in errors[1] and "at 1 bit" in errors[1]
