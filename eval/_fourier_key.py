"""A second rotation-invariant place key for eval/place_ceiling.py (offline only, not in the library).

Per channel, the 2-D Fourier magnitude ``|F|`` of a place's disc patch on the coarse canvas (its
mean over the window removed, a radial Hann taper) is nearly invariant to where in the patch the
scene sits, unlike the inner rings of the ring key, and turns with the scene. It is sampled in
polar frequency bands by the circular harmonics over the frequency angle, ``c_k = mean over the
band of |F| e^{-i k theta}``; ``|F|`` is centro-symmetric, so only even ``k`` are non-zero, and
``|c_k|`` is the rotation-invariant feature. A query's patch is its observed pixels only (the
weight enters the taper), and the spectrum is divided by the root of the window's energy so that
occluded sectors do not scale it. City_scale_notes.md "Session 13, desc13" has what it gave.
"""
from __future__ import annotations

import numpy as np


def hann(rho: np.ndarray, taper_m: float) -> np.ndarray:
    """The radial Hann taper: 1 at the centre, 0 from ``taper_m`` on (``taper_m`` 0: all 0)."""
    if taper_m <= 0:
        return np.zeros(rho.shape, np.float32)
    return np.where(rho < taper_m, 0.5 * (1 + np.cos(np.pi * np.minimum(rho, taper_m) / taper_m)), 0.0).astype(np.float32)


def sampling(res: float, nfft: int, band_edges, harmonics) -> np.ndarray:
    """(bands x harmonics, nfft * (nfft // 2 + 1)) complex weights over ``rfft2`` bins: row ``b K + j``
    is the mean over band ``b`` (radii ``band_edges[b] <= |f| nfft res < band_edges[b + 1]``) of
    ``e^{-i k_j theta}``, each half-plane bin counted for itself and its mirror."""
    fy = np.fft.fftfreq(nfft, res)[:, None]
    fx = np.fft.rfftfreq(nfft, res)[None, :]
    fr = np.hypot(fx, fy) * nfft * res  # in bins
    th = np.arctan2(fy, fx)
    mult = np.full(fr.shape, 2.0)
    mult[:, 0] = 1.0
    if nfft % 2 == 0:
        mult[:, -1] = 1.0
    rows = []
    for b0, b1 in zip(band_edges[:-1], band_edges[1:]):
        band = (fr >= b0) & (fr < b1)
        cnt = (band * mult).sum()
        for k in harmonics:
            rows.append((band * mult * np.exp(-1j * k * th) / cnt).ravel())
    return np.array(rows)


def patch_features(x: np.ndarray, v: np.ndarray, w: np.ndarray, M: np.ndarray, nfft: int, log: bool) -> np.ndarray:
    """(n, S, S) values ``x`` (not premultiplied) and validity ``v``, taper ``w`` -> (n, rows of M)
    complex harmonics ``c_k`` of ``|F|`` (their magnitudes are the key, their phases turn with the heading)."""
    vw = v * w
    a = np.fft.rfft2(x * vw, s=(nfft, nfft))
    b = np.fft.rfft2(vw, s=(nfft, nfft))
    m = a[:, 0, 0] / np.maximum(b[:, 0, 0].real, 1e-6)  # the window's weighted mean
    f = a - m[:, None, None] * b
    norm = np.sqrt(np.maximum((vw ** 2).sum((1, 2)), 1e-6))
    mag = (np.abs(f) / norm[:, None, None]).reshape(len(x), -1)
    if log:
        mag = np.log(mag + 1e-3)
    return (mag @ M.real.T + 1j * (mag @ M.imag.T)).astype(np.complex64)


def _patch_rho(size: int, res: float) -> np.ndarray:
    c = (np.arange(size) + 0.5 - size / 2) * res
    return np.hypot(c[None, :], c[:, None])


def place_fourier(canvas, chans, ii, jj, size: int, res: float, opts: dict) -> np.ndarray:
    """(N, C, rows of M) complex key of the places at canvas pixel corners ``ii x jj`` (rows
    ``ii``, columns ``jj``, in ``build_places``' order), each over the ``size`` pixels around it."""
    from numpy.lib.stride_tricks import sliding_window_view

    nfft = opts["nfft"]
    M = sampling(res, nfft, opts["bands"], opts["harmonics"])
    rho = _patch_rho(size, res)
    half = size // 2
    vwin = sliding_window_view(canvas.valid.astype(np.float32), (size, size))
    out = np.zeros((len(ii), len(jj), len(chans), M.shape[0]), np.complex64)
    for a, ci in enumerate(chans):
        taper = opts["mark_taper_m"] if opts["marking"][a] else opts["taper_m"]
        if taper <= 0:
            continue
        w = hann(rho, taper)
        win = sliding_window_view(canvas.channels[ci], (size, size))
        for r0 in range(0, len(ii), 16):
            rr, cc = ii[r0:r0 + 16] - half, jj - half
            x = win[rr][:, cc].reshape(-1, size, size)
            v = vwin[rr][:, cc].reshape(-1, size, size)
            out[r0:r0 + 16, :, a] = patch_features(x, v, w, M, nfft, opts["log"]).reshape(len(rr), len(jj), -1)
    return out.reshape(len(ii) * len(jj), len(chans), -1)


def query_fourier(qc, chans, size: int, res: float, opts: dict) -> np.ndarray:
    """(C, rows of M) complex key of a query pyramid level at the canvas' resolution, over its
    observed pixels (``size``: the places' patch, for the same frequency lattice)."""
    if abs(qc.frame.resolution - res) > 1e-6:
        raise ValueError(f"the query level must be at the canvas resolution {res}, got {qc.frame.resolution}")
    nfft = opts["nfft"]
    M = sampling(res, nfft, opts["bands"], opts["harmonics"])
    e = qc.frame.pixel_centers_ego()
    rho = np.hypot(e[..., 0], e[..., 1])
    wt = qc.weight
    out = np.zeros((len(chans), M.shape[0]), np.complex64)
    for a, ci in enumerate(chans):
        taper = opts["mark_taper_m"] if opts["marking"][a] else opts["taper_m"]
        if taper <= 0:
            continue
        x = np.where(wt > 0, qc.values[ci] / np.maximum(wt, 1e-6), 0.0)
        out[a] = patch_features(x[None], wt[None], hann(rho, taper), M, nfft, opts["log"])[0]
    return out
