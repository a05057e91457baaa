"""The marking group of GroupedMapSpectrum, correlated over its disc's box only, scores what the
whole template scores (up to float rounding)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.ncc import GroupedMapSpectrum, MapSpectrum, _finish, _numerator, map_variance

AT_ROW, AT_COL = 11, 6


def _scene(seed: int, k: int, size: int = 70, th: int = 48, reach: float = 13.0):
    rng = np.random.default_rng(seed)
    layers = (rng.random((5, size, size)) < 0.3).astype(np.float32)
    layers[3:] *= np.float32(math.sqrt(10.0))
    yy, xx = np.mgrid[:th, :th]
    r = np.hypot(yy + 0.5 - th / 2, xx + 0.5 - th / 2)
    masks = np.stack([((r < th / 2) & (rng.random((th, th)) < 0.85)).astype(np.float32) for _ in range(k)])
    t = layers[None, :, AT_ROW:AT_ROW + th, AT_COL:AT_COL + th] * masks[:, None]
    return layers, masks, t, (np.array([3, 4]), (r <= reach).astype(np.float32))


def _whole_template(layers, masks, t, marking, var_masks):
    """The joint NCC with both groups over the whole template (the form before the box)."""
    mark, disc = marking
    area = np.setdiff1d(np.arange(layers.shape[0]), mark)
    sa, sm = MapSpectrum(layers[area], masks.shape[1:]), MapSpectrum(layers[mark], masks.shape[1:])
    var = map_variance(sa, var_masks) + map_variance(sm, var_masks * disc)
    num_a, qe_a, n = _numerator(sa, t[:, area], masks)
    num_m, qe_m, _ = _numerator(sm, t[:, mark], masks * disc[None])
    return _finish(num_a + num_m, qe_a + qe_m, n, var)


@pytest.mark.parametrize("seed,reach,th", [(0, 13.0, 48), (1, 6.5, 48), (2, 40.0, 48), (3, 9.0, 47)])
def test_marking_box_scores_the_whole_template(seed, reach, th):
    layers, masks, t, marking = _scene(seed, 4, reach=reach, th=th)
    spec = GroupedMapSpectrum(layers, masks.shape[1:], marking)
    side = spec.box[0].stop - spec.box[0].start
    assert side == np.any(marking[1] > 0, axis=1).sum() and (side < 30 if reach < 14 else side == th)
    got = spec.ncc(t, masks, spec.variance(masks[0]))
    ref = _whole_template(layers, masks, t, marking, masks[0])
    assert got.shape == ref.shape == (4, 71 - th, 71 - th)
    np.testing.assert_allclose(got, ref, atol=2e-6)
    each = spec.ncc_each(t, masks)
    np.testing.assert_allclose(each, np.concatenate([_whole_template(layers, masks[i:i + 1], t[i:i + 1], marking,
                                                                     masks[i]) for i in range(4)]), atol=2e-6)
    for i in range(4):  # the query's own placement wins
        assert np.unravel_index(int(np.argmax(each[i])), each[i].shape) == (AT_ROW, AT_COL)
        assert each[i, AT_ROW, AT_COL] > 0.99
