"""Session 22's cuts of the fast preset's CPU per query keep its outputs bit for bit: the inverse FFT
written over its input, p_2m's query features counted in place, the coarse peaks' heading modes in
one array."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bevclassic.geometry import EgoFrame
from bevclassic.raster import CLASSES, BEVRaster


@pytest.mark.parametrize("shape, out", [((150, 150), (125, 125)), ((160, 135), (50, 81)), ((243, 240), (1, 1))])
def test_irfft2_head_over_its_input_gives_the_same_bits(shape, out):
    import scipy.fft as sfft

    from bevclassic.ncc import irfft2_head

    rng = np.random.default_rng(sum(shape))
    spec = sfft.rfft2(rng.standard_normal((3, 2) + shape).astype(np.float32))
    want = irfft2_head(spec.copy(), shape, out)
    assert np.array_equal(want, sfft.irfft2(spec, s=shape)[..., :out[0], :out[1]])  # its definition
    mine = spec.copy()
    got = irfft2_head(mine, shape, out, overwrite=True)
    assert got.dtype == want.dtype and np.array_equal(got, want)
    kept = spec.copy()
    irfft2_head(kept, shape, out)
    assert np.array_equal(kept, spec)  # without overwrite the caller's spectrum is left alone


def _query_features_by_gather(query, frames_used):
    # the form before session 22: every valid pixel of every class gathered, then averaged
    v = np.asarray(query.valid, bool)
    n = int(v.sum())
    if n == 0:
        return {"valid_frac": 0.0, "structure": 0.0, "classes_seen": 0.0, "frames": float(frames_used)}
    lay = query.layers[:, v] > 0.5
    share = lay.mean(axis=1)
    other = [i for i, c in enumerate(query.classes) if c != "drivable_area"]
    structure = float(lay[other].any(axis=0).mean()) if other else 0.0
    return {"valid_frac": float(v.mean()), "structure": math.log1p(100.0 * structure),
            "classes_seen": float((share > 0.002).sum()), "frames": math.log2(max(1, frames_used))}


@pytest.mark.parametrize("seed", range(6))
def test_query_features_counted_in_place_equal_the_gathered_ones(seed):
    from bevclassic.integrity.features import _query_features

    rng = np.random.default_rng(seed)
    frame = EgoFrame.square(40.0, 0.5)
    # soft evidence around the 0.5 threshold, rare classes (shares near the 0.002 bar), holes in the valid mask
    layers = rng.random((len(CLASSES), *frame.shape)).astype(np.float32) ** rng.uniform(1, 12, (len(CLASSES), 1, 1))
    layers[seed % len(CLASSES)] = 0.5  # exactly at the threshold: not counted
    valid = rng.random(frame.shape) > [0.0, 0.3, 0.9, 0.999, 0.5, 1.0][seed]
    classes = CLASSES if seed != 4 else tuple(c for c in CLASSES if c == "drivable_area")
    if seed == 4:
        layers = layers[:1]
    q = BEVRaster(layers, classes, frame, valid)
    assert _query_features(q, 1 + seed) == _query_features_by_gather(q, 1 + seed)


def test_coarse_pairs_take_each_peaks_own_heading_modes():
    # the exhaustive coarse stage's pairs: every peak's heading profile in one array gives the
    # modes each profile gives alone (ties included: a flat profile is all maxima)
    from bevclassic.retrieval import _common as C
    from bevclassic.retrieval.pyramid import PyramidRetriever

    r = PyramidRetriever()
    cfg = r.config
    yaws = C.yaw_grid(cfg.coarse_rotations)
    rng = np.random.default_rng(7)
    vol = np.round(rng.random((cfg.coarse_rotations, 30, 30)), 2).astype(np.float32)  # many ties
    vol[:, 5, 5] = 2.0  # a flat profile on the best peak
    sep = math.radians(cfg.heading_separation_deg)
    want = []
    for i, j in C.nms_peaks(vol.max(0), cfg.peaks, cfg.nms_radius_m / cfg.coarse_resolution):
        for yaw, s in C.heading_modes(vol[:, i, j], yaws, cfg.headings_per_peak, min_separation=sep):
            want.append((s, i, j, yaw))
    assert len(want) > cfg.peaks  # several modes per peak
    assert r._pairs_from_volume(vol, yaws) == want


def test_rotated_stack_given_its_live_planes_draws_the_same_warps():
    # the aligner finds a level's live planes once and passes them with every batch of headings
    from bevclassic.alignment._search import live_planes, rotate_stacked_query, stacked_query
    from bevclassic.geometry import MapFrame

    rng = np.random.default_rng(5)
    qframe = EgoFrame.square(30.0, 0.5)
    layers = (rng.random((4, *qframe.shape)) > 0.6).astype(np.float32)
    layers[2] = 0.0  # a class the query never saw
    valid = (rng.random(qframe.shape) > 0.2).astype(np.float32)
    stack = stacked_query(layers, valid)
    assert live_planes(stack) == (0, 1, 3, 4)
    canvas = MapFrame((-22.0, -22.0, 22.0, 22.0), 0.5)
    yaws = np.radians([0.0, 17.3, 181.0])
    want = rotate_stacked_query(stack, qframe, yaws, canvas)
    got = rotate_stacked_query(stack, qframe, yaws, canvas, live_planes(stack))
    assert all(np.array_equal(a, b) for a, b in zip(got, want))
    assert not got[0][:, 2].any() and got[0][:, [0, 1, 3]].any()


@pytest.mark.parametrize("channels", [3, 4, 7, 9])
def test_rotated_stack_in_groups_of_four_warps_as_the_channels_last_stack(channels):
    # each group of 4 is transposed from the stack on its own: the same warps as groups cut from the
    # whole stack transposed channels last (the form before session 22), group sizes 4 + 3, 4 + 4 + 1 too
    import cv2

    from bevclassic.geometry import CV_FROM_CONTINUOUS, MapFrame, rotated_stack

    rng = np.random.default_rng(channels)
    qframe = EgoFrame.square(20.0, 0.5)
    stack = rng.random((channels, *qframe.shape)).astype(np.float32)
    tframe = MapFrame((-12.0, -12.0, 12.0, 12.0), 0.5)
    yaws = [0.3, 2.0]
    got = rotated_stack(stack, yaws, dst_pixel_from_world=tframe.pixel_from_world(),
                        src_pixel_from_ego=qframe.pixel_from_ego(), dst_shape=tframe.shape)
    hwc = np.ascontiguousarray(stack.transpose(1, 2, 0))
    inv = np.linalg.inv(CV_FROM_CONTINUOUS)
    for i, yaw in enumerate(yaws):
        cs, sn = math.cos(yaw), math.sin(yaw)
        rot = np.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]])
        m = (CV_FROM_CONTINUOUS @ (tframe.pixel_from_world() @ rot @ np.linalg.inv(qframe.pixel_from_ego())) @ inv)[:2]
        for g in range(0, channels, 4):
            part = cv2.warpAffine(np.ascontiguousarray(hwc[..., g:g + 4]), m, tframe.shape[::-1],
                                  flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            want = part.transpose(2, 0, 1) if part.ndim == 3 else part[None]
            assert np.array_equal(got[i, g:g + 4], want)
