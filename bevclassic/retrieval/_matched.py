"""The coarse level's score: a linear matched filter against locally whitened map channels.

Shapes: ``R`` heading hypotheses, ``K`` channels, ``S x S`` templates, ``F = (Fh, Fw)``
FFT size. A correlation output ``(oh, ow)`` at offset ``(i, j)`` puts the template's
top-left corner on map pixel ``(i, j)``. The exact masked NCC of the finer levels is
:mod:`bevclassic.ncc`.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..ncc import channel_sum, irfft2_head, live_channels, template_spectrum

__all__ = ["local_normalize", "matched_filter", "matched_filter_quarter"]


def local_normalize(channels: np.ndarray, disc: np.ndarray, *, floor: float) -> np.ndarray:
    """Whiten map channels by their mean and std over a disc around each pixel.

    A query-independent stand-in for the map half of NCC that lets the coarse stage
    sum all channels before one inverse FFT.
    """
    from scipy.signal import fftconvolve

    k = disc / disc.sum()
    out = np.empty_like(channels)
    for i, c in enumerate(channels):
        mu = fftconvolve(c, k, mode="same")
        var = fftconvolve(c * c, k, mode="same") - mu * mu
        out[i] = (c - mu) / np.sqrt(np.maximum(var, floor ** 2))
    return out.astype(np.float32)


def matched_filter(map_hat_spec: np.ndarray, vals: np.ndarray, wts: np.ndarray, weights: np.ndarray,
                   active: np.ndarray, *, fft_shape, out_shape,
                   groups: np.ndarray | None = None) -> np.ndarray:
    """Coarse score: zero-mean, unit-variance query channels against whitened map channels.

    The query is normalized per channel and heading over its own weighted support; the
    channels are combined in the Fourier domain, so each heading costs one inverse FFT.
    ``wts`` and ``groups`` as in :func:`bevclassic.ncc.masked_ncc`.

    Returns
    -------
    (R, oh, ow) float32, roughly NCC-scaled.
    """
    q = _matched_templates(vals, wts, weights, active, groups)
    live = _live(q)
    spec = template_spectrum(q[:, live], fft_shape)
    total = channel_sum(spec, map_hat_spec, live)
    return irfft2_head(total, fft_shape, out_shape, overwrite=True).astype(np.float32)


def matched_filter_quarter(map_hat_specs: Sequence[np.ndarray], map_shape: tuple[int, int], vals: np.ndarray,
                           wts: np.ndarray, weights: np.ndarray, active: np.ndarray, *, out_shape,
                           fft_shapes: Sequence[tuple[int, int]],
                           groups: np.ndarray | None = None) -> np.ndarray:
    """:func:`matched_filter` for the templates and their 90, 180, 270 deg rotations.

    Correlating ``rot90(T, k)`` with the map equals correlating ``T`` with
    ``rot90(map, -k)`` and turning the result back, so only a quarter of the
    template spectra are computed. ``map_hat_specs[k]`` is the spectrum of
    ``rot90(map, -k)`` (``k = 0..3``) zero-padded to ``fft_shapes[k]`` (at least the
    turned map's own shape: at exactly that shape the correlation is circular, but its
    wrap-around never reaches the kept offsets), ``map_shape`` the ``(H, W)`` of the
    unrotated map canvas.

    Returns
    -------
    (4 R, oh, ow) float32; row ``k R + r`` is template ``r`` turned by ``k x 90 deg``
    counter-clockwise (``np.rot90`` of the template).
    """
    q = _matched_templates(vals, wts, weights, active, groups)
    live = _live(q)
    q = q[:, live]
    s = q.shape[-1]
    h, w = map_shape
    oh, ow = out_shape
    spec = {}
    out = np.empty((4 * q.shape[0], oh, ow), np.float32)
    for k in range(4):
        turned = (h, w) if k % 2 == 0 else (w, h)
        shape = tuple(fft_shapes[k])
        if shape not in spec:
            spec[shape] = template_spectrum(q, shape)
        total = channel_sum(spec[shape], map_hat_specs[k], live)
        # only the placements that keep the template inside the turned canvas are transformed
        # back (the wrap-around rows are never kept); turned back, they start at the output's corner
        inside = (turned[0] - s + 1, turned[1] - s + 1)
        full = np.rot90(irfft2_head(total, shape, inside, overwrite=True), k, axes=(-2, -1))
        out[k * q.shape[0]:(k + 1) * q.shape[0]] = full[:, :oh, :ow]
    return out


def _live(q: np.ndarray) -> np.ndarray:
    """Channels of matched templates (R, K, S, S) that are not all zero (the inactive ones
    are scaled by 0: they add nothing, so their spectra are not computed); at least one."""
    live = live_channels(q)
    return live if len(live) else np.array([0])


def _matched_templates(vals, wts, weights, active, groups) -> np.ndarray:
    """Zero-mean, unit-variance, channel-weighted templates (R, K, S, S) of the matched filter."""
    wg = wts if wts.ndim == 4 else wts[:, None]
    w4 = wg if groups is None or wg.shape[1] == 1 else wg[:, np.asarray(groups)]
    n = np.maximum(w4.sum((2, 3), dtype=np.float64), 1e-9)  # (R, K or 1)
    mu = vals.sum((2, 3), dtype=np.float64) / n
    with np.errstate(divide="ignore", invalid="ignore"):
        qsq = np.where(w4 > 1e-6, vals * vals / w4, 0.0).sum((2, 3), dtype=np.float64)
    sd = np.sqrt(np.maximum(qsq / n - mu ** 2, 1e-12))
    cw = np.where(active, weights, 0.0)
    cw = cw / max(cw.sum(), 1e-12)
    scale = (cw[None, :] / (sd * n)).astype(np.float32)  # (R, K)
    return (vals - mu[..., None, None].astype(np.float32) * w4) * scale[..., None, None]
