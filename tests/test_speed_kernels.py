"""The vectorized forms of the retrieval's per-hypothesis steps give what the scalar forms give."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft as sfft

from bevclassic.grid import SearchGrid
from bevclassic.ncc import masked_ncc, masked_ncc_local, rspectrum
from bevclassic.retrieval import _common as C
from bevclassic.retrieval.pyramid import PyramidRetriever


@pytest.mark.parametrize("span", [1, 5])
def test_masked_ncc_local_with_shared_templates_equals_fft(span):
    # hypotheses share templates (``template=``) and patches in no particular order; span 1 is the
    # one-offset score of a pruned pair
    rng = np.random.default_rng(2)
    k, s = 3, 16
    size = s + span - 1
    patches = rng.random((4, k, size, size)).astype(np.float32)
    which = np.array([3, 0, 3, 1, 0, 3])
    template = np.array([2, 0, 0, 5, 2, 1])
    groups = np.array([0, 1, 0])
    w = (rng.random((6, 2, s, s)) > 0.3).astype(np.float32)
    vals = rng.random((6, k, s, s)).astype(np.float32) * w[:, groups]
    fft_shape = (sfft.next_fast_len(size, real=True),) * 2
    ref = masked_ncc(rspectrum(patches, fft_shape)[which], rspectrum(patches ** 2, fft_shape)[which],
                     vals[template], w[template], fft_shape=fft_shape, out_shape=(span, span), groups=groups)
    got = masked_ncc_local(patches, which, vals, w, span=span, groups=groups, template=template)
    assert got.shape == (6, k, span, span)
    assert np.abs(ref).max() > 0.05  # not all flat
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_parabolas_equal_the_scalar_fit():
    rng = np.random.default_rng(3)
    s0 = rng.random(200).astype(np.float32)
    sm = (s0 - rng.random(200) * 0.3).astype(np.float32)
    sp = (s0 - rng.random(200) * 0.3).astype(np.float32)
    # flat, a minimum, a line, an unknown neighbour
    sm[:4] = [s0[0], s0[1] + 1, s0[2] - 0.1, -np.inf]
    sp[:4] = [s0[0], s0[1] + 1, s0[2] + 0.1, s0[3] - 0.1]
    got = C.parabolas(sm, s0, sp)
    want = [C.parabola(a, float(b), c) for a, b, c in zip(sm, s0, sp)]
    assert got.dtype == np.float32
    assert [float(g) for g in got] == want
    assert want[:4] == [0.0, 0.0, 0.0, 0.0] and max(abs(v) for v in want[4:]) > 0.1


def test_indices_of_equals_index_of():
    grid = SearchGrid((100.0, 200.0, 600.0, 700.0), 10)
    pos = C.Positions.of(grid, 2.0)
    rng = np.random.default_rng(4)
    xy = np.column_stack([rng.uniform(90, 610, 300), rng.uniform(190, 710, 300)])
    xy[:4] = [(101.0, 699.0), (103.0, 695.0), (105.0, 693.0), (50.0, 800.0)]  # halves (to even), outside
    (ox, oy), res, (h, w) = pos.origin, pos.resolution, pos.shape

    def one(p):  # the scalar rule index_of was written with: round() halves to even, then clip
        return (int(np.clip(round((oy - float(p[1])) / res), 0, h - 1)),
                int(np.clip(round((float(p[0]) - ox) / res), 0, w - 1)))

    want = [one(p) for p in xy]
    assert pos.indices_of(xy) == want
    assert [pos.index_of(p) for p in xy] == want
    with pytest.raises(ValueError):
        pos.index_of((float("nan"), 300.0))


def _peaks_one_by_one(score, pos, centres, yaws, offs, t, step):
    """The per-centre loop the vectorized ``_local_peaks`` replaced."""
    span = 2 * t + 1
    out = []
    for p, (fi, fj) in enumerate(centres):
        s = score[p].copy()
        ii = fi - t + np.arange(span)
        jj = fj - t + np.arange(span)
        outside = (ii[:, None] < 0) | (ii[:, None] >= pos.shape[0]) | (jj[None] < 0) | (jj[None] >= pos.shape[1])
        s[:, outside] = -np.inf
        k, a, b = np.unravel_index(int(np.argmax(s)), s.shape)
        best = float(s[k, a, b])
        if not np.isfinite(best):
            out.append(None)
            continue
        da = C.parabola(s[k, a - 1, b], best, s[k, a + 1, b]) if 0 < a < span - 1 else 0.0
        db = C.parabola(s[k, a, b - 1], best, s[k, a, b + 1]) if 0 < b < span - 1 else 0.0
        dk = C.parabola(s[k - 1, a, b], best, s[k + 1, a, b]) if 0 < k < len(offs) - 1 else 0.0
        x, y = pos.world(int(ii[a]) + da, int(jj[b]) + db)
        yaw = yaws[p] + offs[k] + dk * step
        out.append((best, C.cell_of_point(pos.grid, (x, y)), float(x), float(y), float(yaw)))
    return out


def test_local_peaks_find_a_known_peak_and_equal_the_loop():
    grid = SearchGrid((0.0, 0.0, 100.0, 100.0), 10)
    pos = C.Positions.of(grid, 2.0)  # 51 x 51 positions
    t, offs, step = 2, np.radians([-2.5, 0.0, 2.5]), math.radians(2.5)
    centres = [(20, 30), (0, 50), (25, 25), (-5, 60)]  # inside, on a corner, inside, all offsets outside
    yaws = [0.3, -1.0, 2.0, 0.0]
    span = 2 * t + 1
    a, b = np.meshgrid(np.arange(span), np.arange(span), indexing="ij")
    score = np.empty((4, 3, span, span), np.float32)
    for p in range(4):
        # a paraboloid peaking 0.3 px south and 0.2 px east of offset (1, 3), heading 1 + 0.25 step
        for k in range(3):
            score[p, k] = 0.9 - 0.05 * ((a - 1.3) ** 2 + (b - 3.2) ** 2) - 0.04 * (k - 1.25) ** 2
    got = PyramidRetriever._local_peaks(score, pos, centres, yaws, offs, t, step)
    assert got == _peaks_one_by_one(score, pos, centres, yaws, offs, t, step)
    assert got[3] is None
    best, cell, x, y, yaw = got[0]
    i, j = 20 - t + 1.3, 30 - t + 3.2  # the peak's position index
    assert abs(x - 2.0 * j) < 0.05 and abs(y - (100.0 - 2.0 * i)) < 0.05
    assert abs(yaw - (0.3 + 0.25 * step)) < 0.01 * step
    assert cell == grid.cell_of((x, y))


def test_masked_ncc_local_rejects_channels_outside_the_weight_groups():
    # a channel whose group has no weights would silently score 0
    rng = np.random.default_rng(6)
    patches = rng.random((1, 3, 12, 12)).astype(np.float32)
    w = np.ones((1, 2, 10, 10), np.float32)
    vals = rng.random((1, 3, 10, 10)).astype(np.float32)
    for groups in (np.array([0, 1, 2]), np.array([0, 1]), np.array([0, -1, 1])):
        with pytest.raises(ValueError, match="groups"):
            masked_ncc_local(patches, np.array([0]), vals, w, span=3, groups=groups)
    ok = masked_ncc_local(patches, np.array([0]), vals, w, span=3, groups=np.array([0, 1, 1]))
    assert ok.shape == (1, 3, 3, 3) and np.isfinite(ok).all() and np.abs(ok).max() > 0
