"""The aligner's batched kernels give, bit for bit, what the one-heading-at-a-time path gave."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft as sfft

from bevclassic.geometry import EgoFrame
from bevclassic.ncc import GroupedMapSpectrum, MapSpectrum, irfft2_head, map_variance


def _bits(a: np.ndarray) -> np.ndarray:
    assert a.dtype == np.float32
    return a.view(np.uint32)


def _variance_by_rfft2(spec: MapSpectrum, mask: np.ndarray) -> np.ndarray:
    """map_variance as it was: one mask, zero-padded by hand and transformed by ``rfft2``."""
    oh, ow = spec.out_shape
    th, tw = spec.template_shape
    padded = np.zeros(spec.fft_shape, np.float32)
    padded[:th, :tw] = mask
    fm = np.conj(sfft.rfft2(padded, workers=1))
    c = spec.f_layers.shape[0]
    spectra = np.empty((c + 1,) + fm.shape, fm.dtype)
    spectra[:c] = fm[None] * spec.f_layers
    spectra[c] = fm * spec.f_sq
    sums = irfft2_head(spectra, spec.fft_shape, (oh, ow))
    return sums[c] - (sums[:c] * sums[:c]).sum(axis=0) / max(float(mask.sum()), 1.0)


AT_ROW, AT_COL = 13, 7


def _scene(seed: int, k: int, size: int = 61, th: int = 40):
    """Class-weighted binary map layers, k disc masks with holes (headings apart), templates on
    them with one class never seen, and a marking reach disc."""
    rng = np.random.default_rng(seed)
    layers = (rng.random((5, size, size)) < 0.3).astype(np.float32)
    layers[3:] *= np.float32(math.sqrt(10.0))  # the weighted marking classes
    yy, xx = np.mgrid[:th, :th]
    r = np.hypot(yy + 0.5 - th / 2, xx + 0.5 - th / 2)
    masks = np.stack([((r < th / 2) & (rng.random((th, th)) < 0.85)).astype(np.float32) for _ in range(k)])
    # the query: the map at (AT_ROW, AT_COL) under each mask, one marking class never seen
    # (its FFTs are skipped)
    t = layers[None, :, AT_ROW:AT_ROW + th, AT_COL:AT_COL + th] * masks[:, None]
    t[:, 4] = 0.0
    disc = (r <= th / 3).astype(np.float32)
    return layers, masks, t, (np.array([3, 4]), disc)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_map_variance_of_a_mask_stack_equals_each_mask_alone(seed):
    layers, masks, _t, _marking = _scene(seed, 7)
    spec = MapSpectrum(layers, masks.shape[1:])
    got = map_variance(spec, masks)
    assert got.shape == (7,) + spec.out_shape
    for k in range(len(masks)):
        ref = _variance_by_rfft2(spec, masks[k])
        assert np.array_equal(_bits(got[k]), _bits(ref))
        assert np.array_equal(_bits(map_variance(spec, masks[k])), _bits(ref))
    # and it is the variance: summed over the classes and the mask's pixels at a placement
    i, j = 5, 17
    sel = masks[2] > 0
    p = layers[:, i:i + masks.shape[1], j:j + masks.shape[2]][:, sel]
    assert got[2, i, j] == pytest.approx(((p - p.mean(axis=1, keepdims=True)) ** 2).sum(), rel=1e-4)


@pytest.mark.parametrize("seed,k", [(0, 1), (1, 5), (2, 12)])
def test_grouped_ncc_each_equals_one_heading_at_a_time(seed, k):
    layers, masks, t, marking = _scene(seed, k)
    spec = GroupedMapSpectrum(layers, masks.shape[1:], marking)
    got = spec.ncc_each(t, masks)
    # the level-0 path before batching: one template, its own variance (by rfft2), at a time
    ref = []
    for i in range(k):
        var = (_variance_by_rfft2(spec.specs[0], masks[i])
               + _variance_by_rfft2(spec.specs[1], spec.marking_mask(masks[i])))
        ref.append(spec.ncc(t[i:i + 1], masks[i:i + 1], var))
    ref = np.concatenate(ref)
    assert got.shape == ref.shape == (k,) + spec.out_shape
    assert np.array_equal(_bits(got), _bits(ref))
    for i in range(k):  # the query's own placement is each surface's peak
        assert np.unravel_index(int(np.argmax(got[i])), got[i].shape) == (AT_ROW, AT_COL)
        assert 0.6 < got[i, AT_ROW, AT_COL] < 1.0  # the never-seen class still counts in the variance


def test_rotate_masks_equals_the_masks_of_rotate_queries():
    from bevclassic.alignment._search import rotate_masks, rotate_queries, rotated_canvas_frame

    rng = np.random.default_rng(4)
    qframe = EgoFrame((50, 50), 1.0)
    valid = (rng.random((50, 50)) < 0.7).astype(np.float32)
    layers = rng.random((3, 50, 50)).astype(np.float32)
    layers[1] = 0.0
    canvas = rotated_canvas_frame(qframe, 36.0)
    yaws = np.radians([0.0, 17.5, 93.0, 211.0])
    _lay, ref = rotate_queries(layers, valid, qframe, yaws, canvas)
    got = rotate_masks(valid, qframe, yaws, canvas)
    assert got.shape == ref.shape and got.dtype == ref.dtype
    assert 0.2 < ref.mean() < 0.9 and not np.array_equal(got[0], got[2])  # turned, not empty
    assert np.array_equal(got, ref)


def test_rotate_queries_layers_are_the_masked_quotients():
    """Each turned class is the turned (layer * valid) over the turned valid, inside the mask, 0
    outside it and for a class the query never saw: the masked divide it replaced, bit for bit."""
    from bevclassic.alignment._search import rotate_queries, rotated_canvas_frame
    from bevclassic.geometry import rotated_stack

    rng = np.random.default_rng(5)
    qframe = EgoFrame((50, 50), 1.0)
    valid = (rng.random((50, 50)) < 0.7).astype(np.float32)
    layers = rng.random((3, 50, 50)).astype(np.float32) * np.float32(math.sqrt(10.0))
    layers[1] = 0.0
    canvas = rotated_canvas_frame(qframe, 36.0)
    yaws = np.radians([0.0, 17.5, 93.0])
    lay, mask = rotate_queries(layers, valid, qframe, yaws, canvas)
    out = rotated_stack(np.concatenate([layers * valid[None], valid[None]]), yaws,
                        dst_pixel_from_world=canvas.pixel_from_world(),
                        src_pixel_from_ego=qframe.pixel_from_ego(), dst_shape=canvas.shape, per_call=1)
    v = out[:, -1]
    ref = np.zeros_like(lay)
    for k in (0, 2):
        np.divide(out[:, k], np.maximum(v, np.float32(1e-6)), out=ref[:, k], where=v > 0.5)
    assert np.array_equal(mask, (v > 0.5).astype(np.float32))
    assert np.array_equal(_bits(lay), _bits(ref))
    assert not lay[:, 1].any() and lay[:, 0].max() > 1.0


def test_valid_radius_is_the_farthest_valid_pixel_corner():
    """The far-corner distance of the farthest valid pixel, measured on every pixel by brute force
    (the function measures only the first and last valid pixel of each row)."""
    from bevclassic.alignment._search import valid_radius_m

    rng = np.random.default_rng(8)
    for shape, res in (((40, 40), 0.5), ((31, 17), 2.0)):
        qframe = EgoFrame(shape, res)
        for p in (0.02, 0.5):
            valid = rng.random(shape) < p
            rows, cols = np.nonzero(valid)
            h, w = shape
            du = np.maximum(np.abs(cols - w / 2), np.abs(cols + 1 - w / 2))
            dv = np.maximum(np.abs(rows - h / 2), np.abs(rows + 1 - h / 2))
            assert valid_radius_m(valid, qframe) == float(np.sqrt(du * du + dv * dv).max() * res)
    one = np.zeros((10, 10), bool)
    one[0, 9] = True  # the top-right pixel: its far corner is the canvas corner
    assert valid_radius_m(one, EgoFrame((10, 10), 1.0)) == pytest.approx(math.hypot(5, 5))
    assert valid_radius_m(np.zeros((10, 10), bool), EgoFrame((10, 10), 1.0)) == 0.0


@pytest.mark.parametrize("resolution", [0.5, 1.0, 2.0])
def test_class_canvas_is_the_block_mean_of_the_window_and_the_known_mean_outside(resolution):
    """The aligner's map canvas against a brute-force one: each canvas pixel the mean of the
    window pixels it covers, the known mask where the window is, and each class' mean over the
    known pixels outside it; canvases inside the window, over its edges and around all of it."""
    from bevclassic.alignment._search import class_canvas
    from bevclassic.geometry import MapFrame
    from bevclassic.raster import MapRaster

    rng = np.random.default_rng(11)
    wres = 0.5
    wframe = MapFrame((100.0, 40.0, 161.0, 87.5), wres)  # 61 x 47.5 m: not whole 2 m pixels
    layers = rng.random((3,) + wframe.shape) < np.array([0.2, 0.5, 0.05])[:, None, None]
    window = MapRaster(layers, ("road", "lane_marking", "crosswalk"), wframe)
    classes = ("crosswalk", "road")
    f = int(round(resolution / wres))
    for bounds in ((110.0, 50.0, 130.0, 70.0), (90.0, 30.0, 121.0, 61.0), (150.0, 80.0, 171.0, 97.0),
                   (80.0, 20.0, 180.0, 100.0), (0.0, 0.0, 20.0, 20.0)):
        got, known, frame = class_canvas(window, classes, bounds, resolution)
        bx0, by0, bx1, by1 = frame.bounds
        assert bx0 <= bounds[0] and by0 <= bounds[1] and bx1 >= bounds[2] and by1 >= bounds[3]
        # the canvas at the window's resolution, zero outside the window, then block means
        h, w = frame.shape
        fine = np.zeros((len(classes), h * f, w * f))
        inside = np.zeros((h * f, w * f), bool)
        r0, c0 = int(round((by1 - wframe.bounds[3]) / wres)), int(round((wframe.bounds[0] - bx0) / wres))
        src = layers[[window.classes.index(c) for c in classes]]
        rs = slice(max(r0, 0), min(r0 + src.shape[1], h * f))
        cs = slice(max(c0, 0), min(c0 + src.shape[2], w * f))
        if rs.stop > rs.start and cs.stop > cs.start:
            fine[:, rs, cs] = src[:, rs.start - r0:rs.stop - r0, cs.start - c0:cs.stop - c0]
            inside[rs, cs] = True
        block = fine.reshape(len(classes), h, f, w, f).mean(axis=(2, 4))
        share = inside.reshape(h, f, w, f).mean(axis=(1, 3))
        assert np.array_equal(known, share > 0.5)
        ref = block.copy()
        if known.any() and not known.all():
            means = block[:, known].mean(axis=1)
            ref = block + (1.0 - share)[None] * means[:, None, None]
        assert got.dtype == np.float32 and got.shape == (len(classes), h, w)
        np.testing.assert_allclose(got, ref, atol=1e-6)
