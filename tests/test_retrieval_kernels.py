"""The fast correlation kernels of the pyramid retriever equal the plain FFT ones."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft as sfft

from bevclassic.ncc import fast_shape, masked_ncc, masked_ncc_local, masked_ncc_shifted, rspectrum
from bevclassic.retrieval._matched import matched_filter, matched_filter_quarter


@pytest.mark.parametrize("padded", [False, True])
def test_matched_filter_quarter_equals_turned_templates(padded):
    rng = np.random.default_rng(0)
    k, s = 3, 8
    canvas = rng.standard_normal((k, 41, 53)).astype(np.float32)  # not square, prime sides: both turned shapes
    t = rng.random((2, k, s, s)).astype(np.float32)
    w = (rng.random((2, s, s)) > 0.2).astype(np.float32)
    weights, active = np.array([1.0, 0.5, 2.0]), np.array([True, True, False])
    turned_t = np.concatenate([np.rot90(t, i, axes=(-2, -1)) for i in range(4)])
    turned_w = np.concatenate([np.rot90(w, i, axes=(-2, -1)) for i in range(4)])
    out = (41 - s + 1, 53 - s + 1)
    ref = matched_filter(rspectrum(canvas, canvas.shape[1:]), turned_t * turned_w[:, None], turned_w, weights,
                         active, fft_shape=canvas.shape[1:], out_shape=out)
    specs, shapes = [], []
    for i in range(4):
        c = np.ascontiguousarray(np.rot90(canvas, -i, axes=(1, 2)))
        # zero-padded to an FFT-friendly size, as the pyramid index does, or circular at the own size
        shapes.append(fast_shape(c.shape[1:]) if padded else c.shape[1:])
        specs.append(rspectrum(c, shapes[-1]))
    if padded:
        assert shapes[0] == (45, 54) and shapes[1] == (54, 45)
    got = matched_filter_quarter(specs, canvas.shape[1:], t * w[:, None], w, weights, active, out_shape=out,
                                 fft_shapes=shapes)
    assert got.shape == ref.shape == (8,) + out
    np.testing.assert_allclose(got, ref, atol=1e-4 * np.abs(ref).max())


def _patches(rng, n, k, size, with_known):
    """``n`` random map patches of ``k`` channels, zero where a random 20 % is unknown (with_known)."""
    known = (rng.random((n, size, size)) > 0.2).astype(np.float32) if with_known else None
    patches = rng.random((n, k, size, size)).astype(np.float32)
    if with_known:
        patches *= known[:, None]
    return patches, known


@pytest.mark.parametrize("with_known", [False, True])
@pytest.mark.parametrize("boxes", [False, True])
def test_masked_ncc_local_equals_fft(with_known, boxes):
    # boxes: the second group's weights cover a small off-centre box and the first group's miss the
    # first rows, so each group is summed over its own box only
    rng = np.random.default_rng(1)
    k, s, span = 4, 20, 5
    size = s + span - 1
    patches, known = _patches(rng, 3, k, size, with_known)
    which = np.array([0, 2, 2, 1, 0])
    groups = np.array([0, 1, 0, 1])
    w = (rng.random((5, 2, s, s)) > 0.3).astype(np.float32)
    if boxes:
        w[:, 0, :5] = 0.0
        w[:, 1] = 0.0
        w[:, 1, 3:11, 12:17] = rng.random((5, 8, 5)) > 0.3
    vals = rng.random((5, k, s, s)).astype(np.float32) * w[:, groups]
    fft_shape = (sfft.next_fast_len(size, real=True),) * 2
    kw = {"map_valid_spec": rspectrum(known, fft_shape)[which][:, None]} if with_known else {}
    ref = masked_ncc(rspectrum(patches, fft_shape)[which], rspectrum(patches ** 2, fft_shape)[which], vals, w,
                     fft_shape=fft_shape, out_shape=(span, span), groups=groups, **kw)
    got = masked_ncc_local(patches, which, vals, w, span=span, groups=groups, known=known)
    assert got.shape == ref.shape == (5, k, span, span)
    assert np.abs(ref[:, 1]).max() > 0.05  # the second group is not flat
    np.testing.assert_allclose(got, ref, atol=1e-4)


@pytest.mark.parametrize("with_known, chunked, groups", [(False, False, (0, 1, 0, 1)), (True, False, (0, 1, 0, 1)),
                                                     (True, True, (0, 1, 0, 1)), (True, False, (0, 0, 0, 1))])
def test_masked_ncc_shifted_equals_local(with_known, chunked, groups, monkeypatch):
    # hypotheses share templates and patches (one twice on one patch), templates of two weight
    # groups, one a small off-centre box: the shifted layout gives masked_ncc_local's scores,
    # also when a template's hypotheses are taken a few at a time (the memory bound), and for
    # groups of consecutive channels (a slice of the patches) as well as interleaved ones
    import bevclassic.ncc as ncc

    if chunked:
        monkeypatch.setattr(ncc, "_BATCH_FLOATS", 400)  # 1-2 hypotheses per product
    rng = np.random.default_rng(2)
    k, s, span = 4, 18, 3
    patches, known = _patches(rng, 4, k, s + span - 1, with_known)
    which = np.array([0, 2, 2, 1, 0, 3, 3, 1])
    template = np.array([1, 0, 2, 1, 1, 2, 0, 0])
    groups = np.array(groups)
    w = (rng.random((3, 2, s, s)) > 0.3).astype(np.float32) * rng.random((3, 2, s, s)).astype(np.float32)
    w[:, 1] = 0.0
    w[:, 1, 2:9, 10:16] = rng.random((3, 7, 6)) > 0.3
    vals = rng.random((3, k, s, s)).astype(np.float32) * w[:, groups]
    ref = masked_ncc_local(patches, which, vals, w, span=span, groups=groups, known=known, template=template)
    got = masked_ncc_shifted(patches, which, vals, w, span=span, groups=groups, known=known, template=template)
    assert got.shape == ref.shape == (8, k, span, span)
    assert np.abs(ref[:, 1]).max() > 0.05 and np.abs(ref[:, 0]).max() > 0.05
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6)
    with pytest.raises(ValueError, match="groups"):
        masked_ncc_shifted(patches, which, vals, w, span=span, groups=np.array([0, 1, 0, 2]), template=template)



def test_masked_ncc_shifted_over_the_blas_cap():
    # products past _small_matmul's 2^18 multiply-adds (24 hypotheses of one template) run in its
    # chunks of the inner axis: masked_ncc_local's scores up to the summation order
    rng = np.random.default_rng(5)
    k, s, span = 4, 18, 3
    patches, known = _patches(rng, 6, k, s + span - 1, False)
    which = rng.integers(0, 6, 24)
    template = np.zeros(24, int)
    template[::5] = 1
    w = (rng.random((2, 1, s, s)) > 0.3).astype(np.float32) * rng.random((2, 1, s, s)).astype(np.float32)
    vals = rng.random((2, k, s, s)).astype(np.float32) * w
    assert (template == 0).sum() * 2 * k * (s + span - 1) ** 2 * span * span > 1 << 18
    ref = masked_ncc_local(patches, which, vals, w, span=span, known=None, template=template)
    got = masked_ncc_shifted(patches, which, vals, w, span=span, known=None, template=template)
    assert np.abs(ref).max() > 0.05
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6)


def _modes_by_hand(p, yaws, k, sep):
    """Circular local maxima, best first, each at least ``sep`` from every better one kept."""
    from bevclassic.geometry import wrap_angle

    n = len(p)
    out = []
    for i in sorted(range(n), key=lambda i: -p[i]):  # a stable sort: ties keep index order
        if not (p[i] >= p[i - 1] and p[i] >= p[(i + 1) % n]):
            continue
        if all(abs(wrap_angle(yaws[i] - y)) >= sep for y, _ in out):
            out.append((float(wrap_angle(yaws[i])), float(p[i])))
        if len(out) == k:
            break
    return out


def test_heading_modes_rows_are_the_circular_maxima_by_hand():
    # rows with untested (-inf) headings, flat rows and fewer maxima than asked for; the place
    # search takes every row at once, the window search one profile at a time
    from bevclassic.retrieval._common import heading_modes, heading_modes_rows, yaw_grid

    rng = np.random.default_rng(3)
    yaws = yaw_grid(36)
    prof = rng.random((200, 36)).astype(np.float32)  # distinct values: no ties to order
    prof[::3, rng.integers(0, 36, 30)] = -np.inf
    prof[2] = -np.inf
    prof[7, 35] = 2.0  # a maximum on the last heading: its neighbour is the first
    for k, sep in ((2, np.radians(30.0)), (3, np.radians(10.0)), (1, 0.0)):
        want = [_modes_by_hand(p.astype(float), yaws, k, sep) for p in prof]
        assert list(heading_modes_rows(prof, yaws, k, min_separation=sep)) == want
        assert [heading_modes(p, yaws, k, min_separation=sep) for p in prof] == want
    assert heading_modes(prof[7], yaws, 1, min_separation=0.0)[0][1] == 2.0
    flat = heading_modes(np.full(36, 0.5), yaws, 2, min_separation=0.5)  # every heading a maximum
    assert [s for _, s in flat] == [0.5, 0.5] and abs(math.remainder(flat[0][0] - flat[1][0], 2 * math.pi)) >= 0.5


def test_local_matched_filter_runs_equal_per_heading():
    # headings in runs of 3 consecutive indices (wrapping past the last template, a place whose two
    # modes coincide): one product per run gives the per-heading products' scores
    from bevclassic.retrieval.places import heading_indices, local_matched_filter

    rng = np.random.default_rng(4)
    r_n, k, s, span = 12, 3, 9, 5
    t = rng.standard_normal((r_n, k, s, s)).astype(np.float32)
    t[:, 1] = 0.0  # a channel the query did not observe
    t[:, 2, :2] = t[:, 2, :, 6:] = 0.0  # a channel on a box of its own (markings near the car)
    coarse = rng.standard_normal((k, 60, 60)).astype(np.float32)
    corners = [(int(a), int(b)) for a, b in rng.integers(0, 60 - s - span + 2, (30, 2))]
    prof = rng.random((30, r_n))
    prof[0] = np.cos(np.linspace(0, 2 * np.pi, r_n, endpoint=False))  # one maximum: its mode twice
    prof[1, -1] = 5.0  # a mode on the last heading: its run wraps
    heads = heading_indices(prof, 2, 1)
    assert (heads[0, :3] == heads[0, 3:]).all() and (heads[1] == 0).any() and (heads[1] == r_n - 1).any()
    ref = local_matched_filter(t, coarse, corners, span, heads)
    got = local_matched_filter(t, coarse, corners, span, heads, run=3)
    brute = np.array([[[[(t[h] * coarse[:, r + a:r + a + s, c + b:c + b + s]).sum() for b in range(span)]
                        for a in range(span)] for h in hs] for (r, c), hs in zip(corners, heads)])
    np.testing.assert_allclose(ref, brute, atol=1e-4)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    with pytest.raises(ValueError, match="runs"):
        local_matched_filter(t, coarse, corners, span, heads[:, ::-1], run=3)
    with pytest.raises(ValueError, match="run must"):
        local_matched_filter(t, coarse, corners, span, heads, run=4)


def test_a_hypothesis_given_twice_is_searched_once(monkeypatch):
    # the place search's pairs of two places can meet at one pose and heading: each distinct
    # (centre, heading, reach) is searched once, and every position gets its own result
    from bevclassic.retrieval.pyramid import PyramidRetriever

    r = PyramidRetriever()
    calls = []

    def fake(q, canvas, pos, centres, yaws, *a, search_m, **kw):
        calls.append([(c, y, search_m) for c, y in zip(centres, yaws)])
        return [None if c == (9, 9) else (float(c[0] + y), c, float(c[0]), float(c[1]), y) for c, y in zip(centres, yaws)]

    monkeypatch.setattr(r, "_local_search", fake)
    centres = [(1, 2), (3, 4), (1, 2), (9, 9), (1, 2), (9, 9)]
    yaws = [0.5, 0.5, 0.5, 0.1, 0.7, 0.1]
    reaches = [4.0, 4.0, 4.0, 4.0, 4.0, 2.0]
    got = r._search_hypotheses(None, None, None, centres, yaws, reaches, None, None, None,
                               resolution=2.0, span_deg=5.0, step_deg=2.5)
    searched = [h for part in calls for h in part]
    assert sorted(searched) == sorted(set(zip(centres, yaws, reaches)))  # each once
    assert got == [(1.5, (1, 2), 1.0, 2.0, 0.5), (3.5, (3, 4), 3.0, 4.0, 0.5), (1.5, (1, 2), 1.0, 2.0, 0.5), None,
                   (1.7, (1, 2), 1.0, 2.0, 0.7), None]


def test_place_harmonics_zero_needs_no_headings_from_phases():
    from bevclassic.retrieval.pyramid import PyramidRetriever

    with pytest.raises(ValueError, match="place_harmonics 0"):
        PyramidRetriever.Config(place_harmonics=0, place_noise={})
    PyramidRetriever.Config(place_harmonics=0, place_noise={}, place_headings=0, place_phase_weight=0.0)
