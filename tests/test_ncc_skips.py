"""Work the NCC kernels skip (zero rows of templates, classes absent from the map) changes no bit."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft as sfft

from bevclassic.ncc import GroupedMapSpectrum, MapSpectrum, joint_ncc, map_variance, padded_rfft2

AT_ROW, AT_COL = 9, 14


def _scene(seed: int, k: int, size: int = 57, th: int = 36):
    """Map layers with class 1 absent, disc masks with holes, and templates cut from the map at
    (AT_ROW, AT_COL) in which the query sees some of the absent class."""
    rng = np.random.default_rng(seed)
    layers = (rng.random((5, size, size)) < 0.3).astype(np.float32)
    layers[3:] *= np.float32(math.sqrt(10.0))
    layers[1] = 0.0
    yy, xx = np.mgrid[:th, :th]
    r = np.hypot(yy + 0.5 - th / 2, xx + 0.5 - th / 2)
    masks = np.stack([((r < th / 2) & (rng.random((th, th)) < 0.85)).astype(np.float32) for _ in range(k)])
    t = layers[None, :, AT_ROW:AT_ROW + th, AT_COL:AT_COL + th] * masks[:, None]
    t[:, 1] = (rng.random((k, th, th)) < 0.1) * masks  # seen by the query, not on the map
    return layers, masks, t, (np.array([3, 4]), (r <= th / 3).astype(np.float32))


def _unskipped(spec: MapSpectrum) -> MapSpectrum:
    """The same spectrum with every class taking part (the absent one's spectrum is zeros)."""
    spec.live = np.arange(spec.f_layers.shape[0])
    return spec


@pytest.mark.parametrize("seed", [0, 1])
def test_absent_class_changes_no_bit(seed):
    layers, masks, t, marking = _scene(seed, 4)
    spec = MapSpectrum(layers, masks.shape[1:])
    assert list(spec.live) == [0, 2, 3, 4] and not np.any(spec.f_layers[1])
    ref = _unskipped(MapSpectrum(layers, masks.shape[1:]))
    got = joint_ncc(spec, t, masks)
    assert np.array_equal(got, joint_ncc(ref, t, masks))
    assert np.array_equal(map_variance(spec, masks), map_variance(ref, masks))
    assert np.array_equal(spec.ncc(t, masks, map_variance(spec, masks[0])),
                          ref.ncc(t, masks, map_variance(ref, masks[0])))
    for i in range(len(masks)):  # still a correlation: the query's own placement wins
        assert np.unravel_index(int(np.argmax(got[i])), got[i].shape) == (AT_ROW, AT_COL)
        assert 0.5 < got[i, AT_ROW, AT_COL] < 1.0  # the class the map lacks costs score

    grouped = GroupedMapSpectrum(layers, masks.shape[1:], marking)
    ref_g = GroupedMapSpectrum(layers, masks.shape[1:], marking)
    _unskipped(ref_g.specs[0])
    assert np.array_equal(grouped.ncc_each(t, masks), ref_g.ncc_each(t, masks))


def test_padded_rfft2_skips_zero_rows_bit_for_bit():
    # marking templates are zero outside their disc, rotated masks in the corners
    rng = np.random.default_rng(3)
    t = rng.random((3, 2, 20, 17)).astype(np.float32)
    t[:, :, :6] = 0.0
    t[1, 0, 10:] = 0.0
    t[2, 1] = 0.0
    shape = (27, 32)
    got = padded_rfft2(t, shape)
    two_pass = sfft.fft(sfft.rfft(t, n=shape[1], axis=-1, workers=1), n=shape[0], axis=-2, workers=1)
    assert got.shape == two_pass.shape == (3, 2, 27, 17) and got.dtype == np.complex64
    assert np.array_equal(got, two_pass)
    padded = np.zeros((3, 2) + shape, np.float32)
    padded[..., :20, :17] = t
    np.testing.assert_allclose(got, sfft.rfft2(padded), atol=1e-4)
    assert not np.any(got[2, 1]) and np.abs(got[1, 0]).max() > 1.0
