"""The rescore kernel (masked_ncc_shifted, templates in runs) against the masked NCC summed by hand."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.ncc import masked_ncc_shifted


def _brute(patches, which, vals, wts, groups, span, known, template, min_var=1e-4):
    """Per-channel masked NCC of every hypothesis at every offset, float64, straight from the sums
    (Padfield): over the template's weight, times the map's known mask when given; the score then
    scaled by the known share of the weight."""
    r_n, k_n = len(which), vals.shape[1]
    s = vals.shape[-1]
    out = np.zeros((r_n, k_n, span, span))
    for r in range(r_n):
        p, t = which[r], template[r]
        for c in range(k_n):
            w0 = wts[t, groups[c]].astype(np.float64)
            v0 = vals[t, c].astype(np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                q = np.where(w0 > 1e-6, v0 / w0, 0.0)
            for i in range(span):
                for j in range(span):
                    m = patches[p, c, i:i + s, j:j + s].astype(np.float64)
                    kn = np.ones_like(m) if known is None else known[p, i:i + s, j:j + s].astype(np.float64)
                    w = w0 * kn
                    n = max(w.sum(), 1e-3 if known is not None else 1e-9)
                    sq, qsq = (w * q).sum(), (w * q * q).sum()
                    a, b, b2 = (w * q * m).sum(), (w * m).sum(), (w * m * m).sum()
                    num = a - sq * b / n
                    var_m, var_q = b2 - b * b / n, qsq - sq * sq / n
                    if var_m > min_var * n and var_q > min_var * n:
                        score = num / np.sqrt(var_m * var_q)
                        if known is not None:
                            score *= np.clip(n / max(w0.sum(), 1e-6), 0.0, 1.0)
                        out[r, c, i, j] = score
    return out


@pytest.mark.parametrize("with_known, small_bank", [(False, False), (True, False), (False, True), (True, True)])
def test_masked_ncc_shifted_runs_equal_brute_force(with_known, small_bank, monkeypatch):
    # hypotheses as the rescore makes them: a patch at three consecutive templates (a pair's
    # headings), two pairs on one patch whose runs join (five templates), a lone template, runs
    # sharing a template, a hypothesis given twice; two weight groups. ``small_bank``: the template
    # bank holds fewer templates than a run (one per product's memory bound), so runs restart it
    import bevclassic.ncc as ncc

    if small_bank:
        monkeypatch.setattr(ncc, "_BATCH_FLOATS", 400)
    rng = np.random.default_rng(12)
    k, s, span, t_n = 3, 12, 3, 8
    size = s + span - 1
    patches = rng.random((6, k, size, size)).astype(np.float32)
    known = None
    if with_known:
        known = np.ones((6, size, size), np.float32)
        known[1, :, :5] = 0.0  # patches reaching past the map
        known[4, 9:] = 0.0
        # unknown only outside the second group's box (rows 2-9, columns 3-11 with the offsets):
        # partly known for the first group, fully for the second
        known[3, 12:] = 0.0
        patches *= known[:, None]  # the map is zero where it is unknown
    groups = np.array([0, 1, 0])
    wts = (rng.random((t_n, 2, s, s)) > 0.25).astype(np.float32) * rng.random((t_n, 2, s, s)).astype(np.float32)
    wts[:, 1] = 0.0
    wts[:, 1, 2:8, 3:10] = rng.random((t_n, 6, 7)) > 0.3
    vals = rng.random((t_n, k, s, s)).astype(np.float32) * wts[:, groups]
    runs = [(0, [2, 3, 4]), (1, [2, 3, 4]), (2, [0, 1, 2, 3, 4]), (3, [6]), (4, [4, 5, 6]), (5, [5, 6, 7]),
            (1, [3])]  # (1, 3) again: a hypothesis scored twice
    which = np.array([p for p, ts in runs for _ in ts])
    template = np.array([t for _, ts in runs for t in ts])
    got = masked_ncc_shifted(patches, which, vals, wts, span=span, groups=groups, known=known, template=template)
    ref = _brute(patches, which, vals, wts, groups, span, known, template)
    assert got.shape == (len(which), k, span, span)
    assert np.abs(ref).max() > 0.2 and np.abs(ref[:, 1]).max() > 0.05  # both groups score
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-5)
    np.testing.assert_array_equal(got[-1], got[4])  # the twice-given hypothesis, scored alike


def test_masked_ncc_shifted_known_everywhere_is_the_unmasked_score():
    # a map known under every patch takes the template's own moments: bit for bit the call without
    # ``known`` (the rescore passes ``known`` whenever any patch reaches past the map)
    rng = np.random.default_rng(5)
    k, s, span, t_n = 2, 10, 3, 4
    size = s + span - 1
    patches = rng.random((3, k, size, size)).astype(np.float32)
    wts = rng.random((t_n, 1, s, s)).astype(np.float32)
    vals = rng.random((t_n, k, s, s)).astype(np.float32) * wts
    which, template = np.array([0, 0, 1, 2, 2]), np.array([0, 1, 1, 2, 3])
    free = masked_ncc_shifted(patches, which, vals, wts, span=span, template=template)
    known = masked_ncc_shifted(patches, which, vals, wts, span=span, template=template,
                               known=np.ones((3, size, size), np.float32))
    assert np.abs(free).max() > 0.1
    np.testing.assert_array_equal(known, free)
