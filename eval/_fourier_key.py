"""Fourier place key (offline gate for place_ceiling.py)."""
import math
import numpy as np


def fourier_setup(size, res, nfft, band_edges, harmonics, taper_m):
    """window (S,S) and complex sampling matrix (B*K, nfft*(nfft//2+1)) over rfft2 bins."""
    c = (np.arange(size) + 0.5 - size / 2) * res
    rho = np.hypot(c[None, :], c[:, None])
    w = np.where(rho < taper_m, 0.5 * (1 + np.cos(np.pi * rho / taper_m)), 0.0)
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
    return w.astype(np.float32), np.array(rows)


def patch_features(x, v, w, M, nfft, log, complex_out=False):
    """x, v: (n, S, S) values and validity (x not premultiplied) -> (n, B*K) features (their
    magnitudes; with ``complex_out`` the complex harmonics, whose phases turn with the heading)."""
    vw = v * w
    a = np.fft.rfft2(x * vw, s=(nfft, nfft))
    b = np.fft.rfft2(vw, s=(nfft, nfft))
    m = a[:, 0, 0] / np.maximum(b[:, 0, 0].real, 1e-6)
    f = a - m[:, None, None] * b
    norm = np.sqrt(np.maximum((vw ** 2).sum((1, 2)), 1e-6))
    mag = (np.abs(f) / norm[:, None, None]).reshape(len(x), -1)
    if log:
        mag = np.log(mag + 1e-3)
    z = mag @ M.real.T + 1j * (mag @ M.imag.T)
    return z.astype(np.complex64) if complex_out else np.abs(z).astype(np.float32)


def place_fourier(canvas, chans, ii, jj, size, res, opts):
    """(N, C, B*K) features of the places at canvas corners (ii x jj), as build_places orders them."""
    from numpy.lib.stride_tricks import sliding_window_view
    nfft = opts["nfft"]
    w, M = fourier_setup(size, res, nfft, opts["bands"], opts["harmonics"], opts["taper_m"])
    wm, Mm = fourier_setup(size, res, nfft, opts["bands"], opts["harmonics"], opts["mark_taper_m"])
    half = size // 2
    valid = canvas.valid.astype(np.float32)
    vwin = sliding_window_view(valid, (size, size))
    out = np.zeros((len(ii), len(jj), len(chans), M.shape[0]), np.complex64)
    for a, ci in enumerate(chans):
        mark = opts["marking"][a]
        if mark and opts["mark_taper_m"] <= 0:
            continue
        win = sliding_window_view(canvas.channels[ci], (size, size))
        for r0 in range(0, len(ii), 16):
            rr = ii[r0:r0 + 16] - half
            cc = jj - half
            x = win[rr][:, cc].reshape(-1, size, size)
            v = vwin[rr][:, cc].reshape(-1, size, size)
            out[r0:r0 + 16, :, a] = patch_features(x, v, wm if mark else w, Mm if mark else M, nfft,
                                                     opts["log"], True).reshape(len(rr), len(jj), -1)
    return out.reshape(len(ii) * len(jj), len(chans), -1)


def query_fourier(qc, chans, size, res, opts):
    """(C, B*K) features of a query pyramid level (same resolution as the canvas)."""
    nfft = opts["nfft"]
    assert abs(qc.frame.resolution - res) < 1e-6
    h, w_ = qc.weight.shape
    # query pixel centres; the window is evaluated at them directly
    e = qc.frame.pixel_centers_ego()
    rho = np.hypot(e[..., 0], e[..., 1])
    out = np.zeros((len(chans), len(opts["harmonics"]) * (len(opts["bands"]) - 1)), np.complex64)
    _, M = fourier_setup(size, res, nfft, opts["bands"], opts["harmonics"], opts["taper_m"])
    for a, ci in enumerate(chans):
        mark = opts["marking"][a]
        t = opts["mark_taper_m"] if mark else opts["taper_m"]
        if t <= 0:
            continue
        win = np.where(rho < t, 0.5 * (1 + np.cos(np.pi * rho / t)), 0.0).astype(np.float32)
        wt = qc.weight
        x = np.where(wt > 0, qc.values[ci] / np.maximum(wt, 1e-6), 0.0)
        out[a] = patch_features(x[None], wt[None], win, M, nfft, opts["log"], True)[0]
    return out
