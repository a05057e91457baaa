"""Masked normalized cross-correlation (NCC): the one kernel of the retrievers and the aligner.

A query template ``q`` with weights ``w`` in [0, 1] (0 = the query did not observe the pixel)
is placed at every offset of map channels ``m``. Every sum below runs over the template's
weights only, so unknown query pixels neither match nor mismatch (Padfield, "Masked object
registration in the Fourier domain")::

    num_c   = sum w q_c m_c - (sum w q_c) (sum w m_c) / sum w
    var_q,c = sum w q_c^2 - (sum w q_c)^2 / sum w
    var_m,c = sum w m_c^2 - (sum w m_c)^2 / sum w

The correlated sums come from FFTs over a whole canvas (template spectra padded one axis at
a time, :func:`padded_rfft2`; the inverse only over the valid offsets, :func:`irfft2_head`)
or, for a few offsets, from direct sums (small matrix products). :func:`normalise` turns
them into scores in one of two ways (``combine``):

- ``"channel"``: every channel on its own, ``num_c / sqrt(var_q,c var_m,c)`` (the retrievers:
  :func:`masked_ncc`, :func:`masked_ncc_local`; their channels are then mixed by weight,
  :func:`combine`);
- ``"joint"``: one NCC of the stacked classes, ``sum_c num_c / sqrt(sum_c var_q,c sum_c var_m,c)``,
  as ``cv2.TM_CCOEFF_NORMED`` does for multi-channel images (the correlation aligner:
  :func:`joint_ncc` and its cheaper variants over a :class:`MapSpectrum`). Its numerator
  correlates the template centred on its masked mean, ``w (q_c - mean)``, and its map
  variance sums ``m_c^2`` over the classes before the FFT: one transform each instead of
  two and one per class.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["rspectrum", "padded_rfft2", "template_spectrum", "irfft2_head", "fast_shape", "normalise",
           "masked_ncc", "masked_ncc_local", "masked_ncc_shifted", "combine", "MapSpectrum", "joint_ncc", "joint_ncc_shared_var",
           "joint_ncc_centre_var", "map_variance", "GroupedMapSpectrum", "channel_sum", "live_channels",
           "support_box", "ncc_at", "placement_ncc"]

# masked_ncc_local: floats of the map windows copied at once (a few MB: they stay in cache)
_BATCH_FLOATS = 1 << 20
# joint mode: below this map variance (per mask pixel) a placement sees a (nearly) constant
# map: no evidence
_MIN_VAR_FRACTION = 1e-3


# -- FFTs shared by both modes --------------------------------------------------------------
def rspectrum(stack: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``rfft2`` of the last two axes zero-padded to ``shape`` (complex64)."""
    import scipy.fft as sfft

    return sfft.rfft2(np.asarray(stack, np.float32), s=shape, workers=1)


def padded_rfft2(small: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``rfft2`` of templates zero-padded to ``shape``, one axis at a time: the rows that are all
    zero padding are never transformed along the second axis (templates are smaller than
    the canvas)."""
    import scipy.fft as sfft

    a = sfft.rfft(np.asarray(small, np.float32), n=shape[1], axis=-1, workers=1)
    return sfft.fft(a, n=shape[0], axis=-2, workers=1)


def template_spectrum(t: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Conjugate spectrum of small templates padded to ``shape`` (cross-correlation):
    :func:`padded_rfft2`, conjugated."""
    a = padded_rfft2(t, shape)
    return np.conj(a, out=a)


def irfft2_head(spec: np.ndarray, shape: tuple[int, int], out: tuple[int, int], *,
                overwrite: bool = False) -> np.ndarray:
    """``irfft2(spec, s=shape)[..., :out[0], :out[1]]``, bit for bit, transforming only the rows kept.

    The inverse runs along the rows first (complex, every column), then along the columns
    for the first ``out[0]`` rows only; pocketfft's ``irfft2`` takes the same two passes and
    scales once at the end, as done here. A correlation keeps only its valid offsets, often a
    tenth of the FFT canvas, so most of the second pass (and, oddly, much of ``irfft2``'s own
    overhead) is skipped. ``overwrite``: ``spec`` (a temporary of the caller's) may be
    overwritten by the first pass, which then allocates no second spectrum (the same bits).
    """
    import scipy.fft as sfft

    h, w = int(shape[0]), int(shape[1])
    cols = sfft.ifft(spec, n=h, axis=-2, norm="forward", overwrite_x=overwrite, workers=1)[..., :out[0], :]
    r = sfft.irfft(cols, n=w, axis=-1, norm="forward", workers=1)[..., :out[1]]
    return r * r.dtype.type(1.0 / (h * w))


def _corr(tspec: np.ndarray, mspec: np.ndarray, shape, out) -> np.ndarray:
    return irfft2_head(tspec * mspec, shape, out, overwrite=True)


def fast_shape(shape: tuple[int, int]) -> tuple[int, int]:
    """The smallest FFT-friendly size >= ``shape`` (a prime side is several times slower)."""
    import scipy.fft as sfft

    return tuple(sfft.next_fast_len(int(n), real=True) for n in shape)


# -- the normalisation -----------------------------------------------------------------------
def normalise(num, var_q, var_m, n, *, combine: str, min_var: float) -> np.ndarray:
    """Masked NCC scores from the centred numerator and the two variances (see the module).

    ``"channel"``: all arrays broadcast together (the sums over one channel); a channel whose
    query or map variance is at most ``min_var`` per support pixel scores 0. ``"joint"``:
    ``num`` (K, ...) and ``var_m`` are sums over the classes, ``var_q`` and ``n`` (K,) one per
    template; a placement whose map variance is at most ``min_var`` per mask pixel, or a
    template with an empty mask, scores 0; scores are clipped to [-1, 1].
    """
    if combine == "channel":
        ok = (var_m > min_var * n) & (var_q > min_var * n)
        den = np.sqrt(np.maximum(var_m, 1e-12) * np.maximum(var_q, 1e-12))
        return np.where(ok, num / den, 0.0).astype(np.float32)
    if combine != "joint":
        raise ValueError(f"combine must be 'channel' or 'joint', got {combine!r}")
    n_safe = np.maximum(n, 1.0)
    shape = (-1,) + (1,) * (num.ndim - 1)
    floor = min_var * n_safe.reshape(shape)
    den = np.sqrt(np.maximum(var_q, 1e-12)).reshape(shape) * np.sqrt(np.maximum(var_m, floor))
    out = np.where(var_m > floor, num / den, 0.0)
    out[n < 1] = 0.0
    return np.clip(out, -1.0, 1.0).astype(np.float32)


# -- per-channel mode (the retrievers) -----------------------------------------------------------
def masked_ncc(map_spec: np.ndarray, map_sq_spec: np.ndarray, vals: np.ndarray, wts: np.ndarray, *,
               fft_shape: tuple[int, int], out_shape: tuple[int, int],
               map_valid_spec: np.ndarray | None = None, groups: np.ndarray | None = None,
               min_var: float = 1e-4) -> np.ndarray:
    """Per-channel normalized cross-correlation summed over the template's weight only.

    ``NCC = (sum w q m - sum w q * sum w m / N) / sqrt(var_q * var_m)`` with every sum
    taken over the weighted support ``w`` (Padfield, "Masked object registration in
    the Fourier domain"), so unknown query pixels neither match nor mismatch. With
    ``map_valid_spec`` the support is also restricted to where the map is known
    (``w(x) v(p + x)``), which costs ``2K + 1`` more inverse FFTs, and the NCC is
    scaled by the known fraction of the support (unknown map is no evidence either
    way, so a small overlap cannot look as good as a full one).

    Parameters
    ----------
    map_spec, map_sq_spec : complex, (K, Fh, Fw//2+1) or (R, K, Fh, Fw//2+1)
        Spectra of the map channels (zero where the map is unknown) and of their squares.
    vals : (R, K, S, S) float32, template values premultiplied by ``wts``
    wts : (R, S, S) or (R, G, S, S) float32, template weights in [0, 1], shared by all
        channels or one per group of channels
    groups : (K,) int, optional
        Weight group of each channel when ``wts`` is (R, G, S, S) (default: one each).
    fft_shape, out_shape : FFT size and the number of valid offsets kept.
    map_valid_spec : complex, (Fh, Fw//2+1) or (R, 1, Fh, Fw//2+1), optional
        Spectrum of the map's validity (1 known, 0 unknown).
    min_var : float
        Per-pixel variance below which a channel is flat (NCC 0 there).

    Returns
    -------
    (R, K, oh, ow) float32 NCC in [-1, 1].
    """
    wg = wts if wts.ndim == 4 else wts[:, None]
    if wg.shape[1] == 1:
        w4, tw = wg, template_spectrum(wg, fft_shape)
    else:
        groups = np.arange(wg.shape[1]) if groups is None else np.asarray(groups)
        w4, tw = wg[:, groups], template_spectrum(wg, fft_shape)[:, groups]
    qq = _squared_values(vals, w4)
    tv = template_spectrum(vals, fft_shape)
    a = _corr(tv, map_spec, fft_shape, out_shape)
    b = _corr(tw, map_spec, fft_shape, out_shape)
    b2 = _corr(tw, map_sq_spec, fft_shape, out_shape)
    if map_valid_spec is None:
        nn, sq, qsq = _template_moments(vals, w4, qq)
    else:
        nn = np.maximum(_corr(tw, map_valid_spec, fft_shape, out_shape), 1e-3)
        sq = _corr(tv, map_valid_spec, fft_shape, out_shape)
        qsq = _corr(template_spectrum(qq, fft_shape), map_valid_spec, fft_shape, out_shape)
    return _ncc_from_moments(a, b, b2, nn, sq, qsq, min_var=min_var,
                             support=None if map_valid_spec is None else w4.sum((2, 3))[..., None, None])


def masked_ncc_local(patches: np.ndarray, which: np.ndarray, vals: np.ndarray, wts: np.ndarray, *,
                     span: int, groups: np.ndarray | None = None, known: np.ndarray | None = None,
                     template: np.ndarray | None = None, min_var: float = 1e-4) -> np.ndarray:
    """:func:`masked_ncc` over a few offsets, by direct sums instead of FFTs.

    With ``span x span`` offsets per template the sums are small matrix products,
    cheaper than three (or ``3 + 2K + 1``) padded FFT correlations per channel.

    Parameters
    ----------
    patches : (P, K, S + span - 1, S + span - 1) float32 map channels around each hypothesis
        (zero where the map is unknown)
    which : (R,) int, patch of each template
    vals, wts, groups : as in :func:`masked_ncc`
    span : int, offsets per axis
    known : (P, S + span - 1, S + span - 1) float32, optional
        Where the map is known (1) around each hypothesis; as ``map_valid_spec`` of
        :func:`masked_ncc`.
    template : (R,) int, optional
        Row of ``vals`` / ``wts`` of each hypothesis (default: its own row), so that
        hypotheses sharing a template share its moments.

    Returns
    -------
    (R, K, span, span) float32, equal to :func:`masked_ncc` up to rounding.
    """
    return _by_group(_masked_ncc_box, patches, which, vals, wts, span=span, groups=groups, known=known,
                     template=template, min_var=min_var)


def _by_group(box_kernel, patches, which, vals, wts, *, span, groups, known, template, min_var) -> np.ndarray:
    """:func:`masked_ncc_local` or :func:`masked_ncc_shifted` (``box_kernel``) weight group by
    weight group, each over the box its weights cover."""
    wg = wts if wts.ndim == 4 else wts[:, None]
    k_n = vals.shape[1]
    groups = np.zeros(k_n, int) if wg.shape[1] == 1 else \
        np.arange(k_n) if groups is None else np.asarray(groups)
    if groups.shape != (k_n,) or (k_n and not 0 <= groups.min() <= groups.max() < wg.shape[1]):
        # a channel outside every group would be left at 0 without a word
        raise ValueError(f"groups must give each of the {k_n} channels one of the {wg.shape[1]} weight groups, "
                         f"got {groups.tolist()}")
    which = np.asarray(which, np.intp).ravel()
    # only the templates these hypotheses use
    used, tix = np.unique(np.arange(len(which)) if template is None else template, return_inverse=True)
    tix = tix.ravel()
    out = np.zeros((len(which), k_n, span, span), np.float32)
    # each weight group is summed over the box its weights cover, not the whole template:
    # outside it every term is 0 (the marking group's disc is often a fifth of the template)
    for g in range(wg.shape[1]):
        chans = np.flatnonzero(groups == g)
        box = support_box(np.any(wg[used, g] > 0, axis=0))
        if len(chans) == 0 or box is None:
            continue  # no channel, or no support: flat, NCC 0
        (r0, r1), (c0, c1) = ((b.start, b.stop) for b in box)
        # consecutive channels as a slice: a view of the patches, not a copy of every patch
        # (the kernels gather the patches their hypotheses use themselves)
        pick = slice(chans[0], chans[-1] + 1) if chans[-1] - chans[0] == len(chans) - 1 else chans
        out[:, chans] = box_kernel(
            patches[:, pick, r0:r1 + span - 1, c0:c1 + span - 1], which,
            vals[used[:, None], chans, r0:r1, c0:c1], wg[used, g:g + 1, r0:r1, c0:c1], tix, span=span,
            known=None if known is None else known[:, r0:r1 + span - 1, c0:c1 + span - 1], min_var=min_var)
    return out


def _masked_ncc_box(patches, which, vals, wts, tix, *, span, known, min_var):
    """:func:`masked_ncc_local` of channels that share one weight, over templates of any shape
    (the box of a template its weights cover): ``vals`` (T, K, h, w), ``wts`` (T, 1, h, w),
    ``tix`` (R,) the template of each hypothesis."""
    from numpy.lib.stride_tricks import sliding_window_view

    _, k_n, sh, sw = vals.shape
    r_n = len(which)
    o = span * span
    # one weight per channel in memory: gathers from a broadcast view are several times slower
    w4 = np.ascontiguousarray(np.broadcast_to(wts, vals.shape))
    qq = _squared_values(vals, w4)
    a, b, b2 = (np.empty((r_n, k_n, o), np.float32) for _ in range(3))
    if known is not None:
        nn, sq, qsq = (np.empty((r_n, k_n, o), np.float32) for _ in range(3))

    # patches with the same number n of hypotheses are done together, a few at a time: their
    # windows in one copy, their templates as the rows of one block (values, then weights, then
    # squared values), the products batched. Each product sees its block transposed, (S*S, 2n):
    # the layout (and so the BLAS call) of a gather along a last axis, which the one-column
    # products (a pruned pair) depend on bit for bit
    pats, of_patch = np.unique(which, return_inverse=True)
    order = np.argsort(of_patch.ravel(), kind="stable")  # hypotheses patch by patch
    counts = np.bincount(of_patch.ravel(), minlength=len(pats))
    starts = np.cumsum(counts) - counts
    parts = (vals, w4) if known is None else (vals, w4, qq)
    m, hw = len(parts), sh * sw
    step = max(1, _BATCH_FLOATS // (k_n * o * hw))

    def back(x, lo, hi):  # (B, K, O, columns lo..hi) -> (B, hi - lo, K, O)
        return x[..., lo:hi].transpose(0, 3, 1, 2)

    for n in np.unique(counts):
        same = np.flatnonzero(counts == n)
        for bp in (same[i:i + step] for i in range(0, len(same), step)):
            sel = order[starts[bp][:, None] + np.arange(n)]  # (B, n) hypotheses of each patch
            rows = np.empty((len(bp), m * n, k_n, hw), np.float32)
            for i, x in enumerate(parts):
                rows[:, i * n:(i + 1) * n] = x[tix[sel]].reshape(len(bp), n, k_n, hw)
            win = sliding_window_view(np.asarray(patches[pats[bp]], np.float32), (sh, sw), axis=(2, 3))
            win = win.reshape(len(bp), k_n, o, hw)
            vw = rows[:, :2 * n].transpose(0, 2, 3, 1)  # (B, K, S*S, 2n): values, then weights
            ab = _small_matmul(win, vw)  # (B, K, O, 2n)
            a[sel], b[sel] = back(ab, 0, n), back(ab, n, 2 * n)
            # the squared windows: the same float products as windows of the squared patch
            b2[sel] = back(_small_matmul(win * win, vw[..., n:]), 0, n)
            if known is not None:
                kw = sliding_window_view(np.asarray(known[pats[bp]], np.float32), (sh, sw), axis=(1, 2))
                wvq = np.concatenate([rows[:, n:2 * n], rows[:, :n], rows[:, 2 * n:]], axis=1)
                # (B, K, O, 3n): weights, values, squares
                kk = _small_matmul(kw.reshape(len(bp), 1, o, hw), wvq.transpose(0, 2, 3, 1))
                nn[sel], sq[sel], qsq[sel] = back(kk, 0, n), back(kk, n, 2 * n), back(kk, 2 * n, 3 * n)
    shape = (r_n, k_n, span, span)
    a, b, b2 = a.reshape(shape), b.reshape(shape), b2.reshape(shape)
    if known is None:  # the support of the weight shared by the channels: summed once
        nn, sq, qsq = (moment[tix] for moment in _template_moments(vals, wts, qq))
    else:
        nn, sq, qsq = np.maximum(nn.reshape(shape), 1e-3), sq.reshape(shape), qsq.reshape(shape)
    return _ncc_from_moments(a, b, b2, nn, sq, qsq, min_var=min_var,
                             support=None if known is None else w4.sum((2, 3))[tix][..., None, None])


def masked_ncc_shifted(patches: np.ndarray, which: np.ndarray, vals: np.ndarray, wts: np.ndarray, *,
                       span: int, groups: np.ndarray | None = None, known: np.ndarray | None = None,
                       template: np.ndarray | None = None, min_var: float = 1e-4) -> np.ndarray:
    """:func:`masked_ncc_local` by products of templates placed at every offset of a patch.

    The same sums as :func:`masked_ncc_local` (same arguments, same result up to the float
    summation order), laid out the other way round: instead of copying each map patch once
    per offset, each template is placed at every offset of a patch (zero elsewhere, built
    once per template), and the patches that use the same run of consecutive templates (a
    rescored pair's headings) are the rows of one product whose columns are those templates.
    Cheaper when many hypotheses share few templates (the place search's rescore: a few
    hundred pairs at a few dozen headings); :func:`masked_ncc_local` stays the kernel of
    the refine and the window mode, whose scores it defines bit for bit.
    """
    return _by_group(_masked_ncc_shifted_box, patches, which, vals, wts, span=span, groups=groups, known=known,
                     template=template, min_var=min_var)


def _masked_ncc_shifted_box(patches, which, vals, wts, tix, *, span, known, min_var):
    """:func:`masked_ncc_shifted` of channels sharing one weight, over a template box:
    ``vals`` (T, K, h, w), ``wts`` (T, 1, h, w), ``tix`` (R,) the template of each hypothesis."""
    from numpy.lib.stride_tricks import as_strided, sliding_window_view

    t_n, k_n, sh, sw = vals.shape
    r_n = len(which)
    o = span * span
    ph, pw = sh + span - 1, sw + span - 1
    length = ph * pw
    qq = _squared_values(vals, wts)  # the weight broadcast over the channels
    pats, of_patch = np.unique(which, return_inverse=True)
    # the distinct (patch, template) pairs, patch by patch, templates ascending; ``inv``: each
    # hypothesis's pair
    keys, inv = np.unique(of_patch.ravel() * t_n + np.asarray(tix).ravel(), return_inverse=True)
    pp, uu = np.divmod(keys, t_n)
    # runs: a patch's consecutive templates (the rescore's pair at its heading and the step either
    # side, templates ascending by heading). Runs of one first template and length are the rows
    # of one product whose columns are those templates side by side: a few times wider than one
    # template's nine offsets, which the products' shapes (a handful of rows) run far faster at
    first = np.flatnonzero(np.r_[True, (pp[1:] != pp[:-1]) | (uu[1:] != uu[:-1] + 1)])
    size = np.diff(np.r_[first, len(keys)])
    start, patch = uu[first], pp[first]
    order = np.lexsort((size, start))  # by first template, then length
    group = start[order] * (int(size.max(initial=1)) + 1) + size[order]
    bounds = np.flatnonzero(np.r_[True, group[1:] != group[:-1], True])
    # each patch and its square side by side: the map's sums and its squares' under a weight
    # are then one product
    sub = np.empty((len(pats), 2, k_n, length), np.float32)
    sub[:, 0] = patches[pats].reshape(len(pats), k_n, length)
    np.multiply(sub[:, 0], sub[:, 0], out=sub[:, 1])
    q_n = len(keys)
    # patches whose map is only partly known under this box: their pairs take the known-masked
    # moments (support, sums of the template's values and squares), one product per patch; the
    # rest (also a patch past the map's edge whose unknown part lies outside this box) the
    # template's own, as without ``known``
    part = np.zeros(len(pats), bool)
    if known is not None:
        kn = np.asarray(known[pats], np.float32)
        part = kn.reshape(len(pats), length).min(1, initial=1.0) < 1.0 - 1e-6
    a = np.empty((q_n, k_n, o), np.float32)
    bb = np.empty((q_n, 2, k_n, o), np.float32)
    # a bank of consecutive templates, each as the rows of one matrix per kind (its values per
    # channel, its weight, with ``known`` its squared values per channel) at each of the o offsets
    # of a patch, zero where the template does not reach. Written through a strided view whose
    # element (kind, template, da, db, i, j) is that slot's pixel (da + i, db + j): a block of
    # templates takes all its offsets in one assignment per kind, and the pixels a template does
    # not reach stay 0 for every template. The bank holds ~1 MB (it stays in cache: a larger one
    # is slower); a run past its end starts a new one at the run's first template
    kinds = k_n + 1
    cap = int(min(t_n, max(size.max(initial=1), _BATCH_FLOATS // 4 // (kinds * o * length))))
    slots = np.zeros((kinds, cap, o, ph, pw), np.float32)
    st = slots.strides
    view = as_strided(slots, shape=(kinds, cap, span, span, sh, sw),
                      strides=(st[0], st[1], span * st[2] + st[3], st[2] + st[4], st[3], st[4]), writeable=True)
    flat = slots.reshape(kinds, cap, o, length)
    b0 = b1 = 0
    # a group's runs a bounded number at a time: the gathered patches stay a few MB
    step = max(1, 4 * _BATCH_FLOATS // (2 * k_n * length))
    for g0, g1 in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        u0, n_t = int(start[order[g0]]), int(size[order[g0]])
        if u0 + n_t > b1:
            b0, b1 = u0, min(t_n, u0 + cap)
            m = b1 - b0
            view[:k_n, :m] = vals[b0:b1].transpose(1, 0, 2, 3)[:, :, None, None]
            view[k_n, :m] = wts[b0:b1, 0][:, None, None]
        cols = flat[:, u0 - b0:u0 - b0 + n_t].reshape(kinds, n_t * o, length)  # a view
        for lo in range(g0, g1, step):
            runs = order[lo:min(lo + step, g1)]
            n = len(runs)
            at = first[runs][:, None] + np.arange(n_t)  # (n, n_t) the runs' pairs
            x = sub[patch[runs]]  # (n, 2, K, L), in cache for the products that follow
            # per channel, its values' sums: (K, n, L) x (K, L, n_t o)
            av = _small_matmul(x[:, 0].transpose(1, 0, 2), cols[:k_n].transpose(0, 2, 1))
            a[at] = av.reshape(k_n, n, n_t, o).transpose(1, 2, 0, 3)
            # the map's and its squares' sums under the weight, every channel in one product
            bv = _small_matmul(x.reshape(n * 2 * k_n, length), cols[k_n].T)
            bb[at] = bv.reshape(n, 2, k_n, n_t, o).transpose(0, 3, 1, 2, 4)
    inv = inv.ravel()
    shape = (r_n, k_n, span, span)
    a, b, b2 = a[inv].reshape(shape), bb[inv, 0].reshape(shape), bb[inv, 1].reshape(shape)
    tix = np.asarray(tix).ravel()
    edge = part[pp][inv]  # the hypotheses on partly known patches
    out = np.empty(shape, np.float32)
    inner = ~edge
    if inner.any():
        nn, sq, qsq = (moment[tix[inner]] for moment in _template_moments(vals, wts, qq))
        out[inner] = _ncc_from_moments(a[inner], b[inner], b2[inner], nn, sq, qsq, min_var=min_var)
    if edge.any():
        # per partly known patch, its templates' weights, values and squared values against the
        # known mask's windows: (templates x kinds, h w) x (h w, o)
        nn, sq, qsq = (np.empty((q_n, c, o), np.float32) for c in (1, k_n, k_n))
        for p in np.flatnonzero(part).tolist():
            at = np.flatnonzero(pp == p)
            u = uu[at]
            kw = sliding_window_view(kn[p], (sh, sw)).reshape(o, sh * sw)
            mom = _small_matmul(np.concatenate([wts[u], vals[u], qq[u]], 1).reshape(-1, sh * sw), kw.T)
            mom = mom.reshape(len(at), 1 + 2 * k_n, o)
            nn[at], sq[at], qsq[at] = mom[:, :1], mom[:, 1:1 + k_n], mom[:, 1 + k_n:]
        ie = inv[edge]
        nn = np.maximum(nn[ie].reshape(-1, 1, span, span), 1e-3)
        sq, qsq = sq[ie].reshape(-1, k_n, span, span), qsq[ie].reshape(-1, k_n, span, span)
        out[edge] = _ncc_from_moments(a[edge], b[edge], b2[edge], nn, sq, qsq, min_var=min_var,
                                      support=wts.sum((2, 3))[tix[edge]][..., None, None])
    return out


def support_box(support: np.ndarray) -> tuple[slice, slice] | None:
    """(rows, columns) slices of the bounding box of a 2-D boolean ``support``; None when empty."""
    rows, cols = np.flatnonzero(support.any(axis=1)), np.flatnonzero(support.any(axis=0))
    if not len(rows):
        return None
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def _squared_values(vals: np.ndarray, w4: np.ndarray) -> np.ndarray:
    """``w q^2`` of templates premultiplied by their weights (``vals = w q``), float32."""
    vals = np.asarray(vals, np.float32)
    # divided everywhere, then zeroed: a masked ``np.divide(where=)`` runs element by element,
    # several times slower, for the same correctly rounded quotients
    qq = vals * vals
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(qq, w4, out=qq)
    np.copyto(qq, 0.0, where=~(w4 > 1e-6))
    return qq


def _template_moments(vals: np.ndarray, w4: np.ndarray, qq: np.ndarray):
    """Support ``nn``, ``sq`` = sum q and ``qsq`` = sum q^2 of each template over its own
    weights (the map known everywhere under it), each (R, K or 1, 1, 1) float32."""
    nn = np.maximum(w4.sum((2, 3), dtype=np.float64), 1e-9)[..., None, None].astype(np.float32)
    sq = vals.sum((2, 3), dtype=np.float64)[..., None, None].astype(np.float32)
    qsq = qq.sum((2, 3), dtype=np.float64)[..., None, None].astype(np.float32)
    return nn, sq, qsq


def _ncc_from_moments(a, b, b2, nn, sq, qsq, *, min_var: float, support: np.ndarray | None = None) -> np.ndarray:
    """Masked NCC from its correlated moments (Padfield): ``a`` = sum q*m, ``b`` = sum m,
    ``b2`` = sum m^2, ``nn`` = support, ``sq`` = sum q, ``qsq`` = sum q^2, all over the
    query's weights. ``support``: where the map is only partly known under the template, the
    sum of the template's own weights (``nn`` is then the known part of it); the score is
    scaled by the known share, so little known map cannot give a high score."""
    num = a - sq / nn * b
    var_m = b2 - b * b / nn
    var_q = qsq - sq * sq / nn
    out = normalise(num, var_q, var_m, nn, combine="channel", min_var=min_var)
    if support is not None:
        out *= np.clip(nn / np.maximum(support, 1e-6), 0.0, 1.0)
    return out


def _small_matmul(x: np.ndarray, y: np.ndarray, max_work: int = 1 << 18) -> np.ndarray:
    """``x @ y`` over (..., M, N) x (..., N, L), in chunks of the inner axis.

    Each product is kept below ``max_work`` multiply-adds: OpenBLAS runs such small
    products on the calling thread, while larger ones wake its thread pool, whose
    start-up and spinning cost several times the product itself at these sizes (and
    oversubscribes cores already used by a process pool).
    """
    step = max(64, max_work // max(1, x.shape[-2] * y.shape[-1]))
    out = np.matmul(x[..., :step], y[..., :step, :])
    for i in range(step, x.shape[-1], step):
        out += np.matmul(x[..., i:i + step], y[..., i:i + step, :])
    return out


def combine(ncc: np.ndarray, weights: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Weighted mean over the channel axis (axis 1) of the active channels."""
    w = np.where(active, weights, 0.0).astype(np.float32)
    s = float(w.sum())
    if s <= 0:
        return np.zeros(ncc.shape[:1] + ncc.shape[2:], np.float32)
    return np.tensordot(ncc, w / s, axes=([1], [0])).astype(np.float32)


# -- joint mode (the correlation aligner) ------------------------------------------------------
class MapSpectrum:
    """FFTs of one map canvas, reused by every template placed on it.

    Parameters
    ----------
    layers : (C, H, W) float32
        Map canvas (already class-weighted).
    template_shape : (h, w)
        Size of the templates that will be correlated with it.
    """

    def __init__(self, layers: np.ndarray, template_shape: tuple[int, int]):
        import scipy.fft as sfft

        c, h, w = layers.shape
        th, tw = template_shape
        if th > h or tw > w:
            raise ValueError(f"template {template_shape} larger than the map canvas {(h, w)}")
        self.shape = (h, w)
        self.template_shape = (th, tw)
        self.out_shape = (h - th + 1, w - tw + 1)
        self.fft_shape = (sfft.next_fast_len(h, real=True), sfft.next_fast_len(w, real=True))
        padded = np.zeros((c + 1,) + self.fft_shape, np.float32)
        padded[:c, :h, :w] = layers
        padded[c, :h, :w] = (layers * layers).sum(axis=0)
        f = sfft.rfft2(padded, workers=1)
        self.f_layers, self.f_sq = f[:c], f[c]
        self.layers = layers

    def variance(self, mask: np.ndarray) -> np.ndarray:
        """:func:`map_variance` under ``mask`` (as :meth:`GroupedMapSpectrum.variance`)."""
        return map_variance(self, mask)

    def ncc(self, templates: np.ndarray, masks: np.ndarray, var: np.ndarray) -> np.ndarray:
        """:func:`joint_ncc_shared_var` with the variance surface ``var`` (as
        :meth:`GroupedMapSpectrum.ncc`)."""
        return joint_ncc_shared_var(self, templates, masks, var)

    def ncc_each(self, templates: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """:func:`joint_ncc`: each template under its own mask's variance (as
        :meth:`GroupedMapSpectrum.ncc_each`)."""
        return joint_ncc(self, templates, masks)


def joint_ncc(spec: MapSpectrum, templates: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """NCC surfaces of K templates over the map canvas (valid placements only).

    Parameters
    ----------
    spec : MapSpectrum
    templates : (K, C, h, w) float32
    masks : (K, h, w) float32 in {0, 1}

    Returns
    -------
    (K, H - h + 1, W - w + 1) float32 in [-1, 1]; row ``i``, column ``j`` is the
    template's top-left corner at canvas pixel (row i, col j). Placements where the
    map is (nearly) constant under the mask score 0.
    """
    k = templates.shape[0]
    oh, ow = spec.out_shape
    qz, q_energy, n = _centred(templates, masks)
    # zero-pad by hand: scipy's ``s=`` padding is several times slower than a plain copy
    th, tw = spec.template_shape
    c = qz.shape[1]
    live = live_channels(qz)
    nl = len(live)
    small = np.empty((k, nl + 1, th, tw), np.float32)
    small[:, :nl] = qz[:, live]
    small[:, nl] = masks
    f = padded_rfft2(small, spec.fft_shape)
    fq, fm = f[:, :nl], f[:, nl]
    spectra = np.empty((k, c + 2) + f.shape[2:], f.dtype)
    spectra[:, 0] = channel_sum(fq, spec.f_layers, live, conj=True)
    spectra[:, 1:c + 1] = np.conj(fm)[:, None] * spec.f_layers[None]
    spectra[:, c + 1] = np.conj(fm) * spec.f_sq[None]
    sums = irfft2_head(spectra, spec.fft_shape, (oh, ow), overwrite=True)
    num, sm, smm = sums[:, 0], sums[:, 1:c + 1], sums[:, c + 1]
    var = smm - (sm * sm).sum(axis=1) / np.maximum(n, 1.0)[:, None, None]
    return _finish(num, q_energy, n, var)


def _centred(templates: np.ndarray, masks: np.ndarray, alone: bool = False):
    """(qz (K, C, h, w), query energy (K,), mask sizes (K,)): the templates centred
    on their mean under the mask, zero outside it. ``alone``: each energy summed as for its
    template alone (numpy sums a (1, C, h, w) block in another order than a row of a batch)."""
    k = templates.shape[0]
    n = masks.reshape(k, -1).sum(axis=1)
    n_safe = np.maximum(n, 1.0)
    means = (templates * masks[:, None]).sum(axis=(2, 3)) / n_safe[:, None]
    qz = (templates - means[:, :, None, None]) * masks[:, None]
    if alone:
        q_energy = np.concatenate([(z * z).sum(axis=(1, 2, 3)) for z in np.split(qz, k)])
    else:
        q_energy = (qz * qz).sum(axis=(1, 2, 3))
    return qz, q_energy, n


def _numerator(spec: MapSpectrum, templates: np.ndarray, masks: np.ndarray, alone: bool = False):
    """(num (K, oh, ow), query energy (K,), mask sizes (K,)) of the masked NCC (``alone``:
    as :func:`_centred`)."""
    k = templates.shape[0]
    oh, ow = spec.out_shape
    th, tw = spec.template_shape
    qz, q_energy, n = _centred(templates, masks, alone)
    live = live_channels(qz)
    fq = padded_rfft2(qz[:, live], spec.fft_shape)
    num = irfft2_head(channel_sum(fq, spec.f_layers, live, conj=True), spec.fft_shape, (oh, ow), overwrite=True)
    return num, q_energy, n


def channel_sum(spec: np.ndarray, map_spec: np.ndarray, live: np.ndarray, *, conj: bool = False) -> np.ndarray:
    """``sum_i t_i * map_spec[live[i]]`` with ``t_i = spec[:, i]`` (conjugated when ``conj``):
    (K, L, ...) x (C, ...) -> (K, ...). The spectrum of a correlation summed channel by
    channel: the same sums as ``.sum(axis=1)`` of the products without the (K, L, ...)
    temporaries, and about twice as fast as the equivalent ``einsum`` for a few channels."""
    if len(live) == 0:
        return np.zeros(spec.shape[:1] + spec.shape[2:], spec.dtype)
    first = np.conj(spec[:, 0]) if conj else spec[:, 0]
    out = first * map_spec[live[0]]
    for i in range(1, len(live)):
        out += (np.conj(spec[:, i]) if conj else spec[:, i]) * map_spec[live[i]]
    return out


def live_channels(stack: np.ndarray) -> np.ndarray:
    """Indices of the channels of a (K, C, h, w) template stack that are non-zero anywhere.

    A class the query never observes (e.g. no stop line in view) is constant under the
    mask, so its centred template is zero and adds nothing to a correlation: its FFTs
    are skipped (it still counts in the map variance)."""
    return np.flatnonzero(np.any(stack != 0, axis=(0, 2, 3)))


def _finish(num, q_energy, n, var) -> np.ndarray:
    """Joint NCC from its numerator and the map variance (broadcast to num's shape)."""
    # var is a sum over n pixels of variances <= 0.25 per class; tiny = constant map
    return normalise(num, q_energy, var, n, combine="joint", min_var=_MIN_VAR_FRACTION)


def map_variance(spec: MapSpectrum, mask: np.ndarray) -> np.ndarray:
    """The map's multi-class variance under ``mask`` (h, w) at every placement, (oh, ow).

    Summed over the mask's pixels and classes, as the denominator of :func:`joint_ncc`. A
    stack of masks (K, h, w) gives (K, oh, ow) in one batch of FFTs, each surface the same
    bits as its mask alone (pocketfft transforms each line of a batch as it would alone).
    """
    masks = np.asarray(mask, np.float32)
    if masks.ndim == 2:
        return map_variance(spec, masks[None])[0]
    k = masks.shape[0]
    oh, ow = spec.out_shape
    # padded one axis at a time: the same bits as ``rfft2`` of the zero-padded mask
    fm = template_spectrum(masks, spec.fft_shape)
    c = spec.f_layers.shape[0]
    spectra = np.empty((k, c + 1) + fm.shape[1:], fm.dtype)
    spectra[:, :c] = fm[:, None] * spec.f_layers[None]
    spectra[:, c] = fm * spec.f_sq
    sums = irfft2_head(spectra, spec.fft_shape, (oh, ow), overwrite=True)
    n = np.maximum(masks.sum(axis=(1, 2)), np.float32(1.0))[:, None, None]
    return sums[:, c] - (sums[:, :c] * sums[:, :c]).sum(axis=1) / n


def joint_ncc_shared_var(spec: MapSpectrum, templates: np.ndarray, masks: np.ndarray,
                         var: np.ndarray) -> np.ndarray:
    """Like :func:`joint_ncc`, with one map-variance surface ``var`` (oh, ow) for all K.

    For templates that differ by a fraction of a degree the masks, and so the map
    variance under them, are nearly the same at every placement; the variance is
    then computed once (:func:`map_variance`) and each template needs one FFT per
    class and one inverse FFT instead of ``2 C + 3``.
    """
    num, q_energy, n = _numerator(spec, templates, masks)
    return _finish(num, q_energy, n, var[None])


def joint_ncc_centre_var(spec: MapSpectrum, templates: np.ndarray, masks: np.ndarray,
                         centre: tuple[int, int]) -> np.ndarray:
    """Like :func:`joint_ncc`, with the map's variance taken at one placement only.

    For a small search window around ``centre`` (row, col of the output) the map
    variance under the mask changes little, while the numerator carries the peak;
    this needs one FFT per class and one inverse FFT instead of ``2 C + 3``.
    """
    num, q_energy, n = _numerator(spec, templates, masks)
    oh, ow = spec.out_shape
    th, tw = spec.template_shape
    r0 = int(np.clip(centre[0], 0, oh - 1))
    c0 = int(np.clip(centre[1], 0, ow - 1))
    patch = spec.layers[:, r0:r0 + th, c0:c0 + tw]  # (C, th, tw)
    s1 = np.einsum("chw,khw->kc", patch, masks)
    s2 = np.einsum("chw,khw->k", patch * patch, masks)
    var = s2 - (s1 * s1).sum(axis=1) / np.maximum(n, 1.0)
    return _finish(num, q_energy, n, var[:, None, None])


class GroupedMapSpectrum:
    """A map canvas split into two class groups with masks of their own: the area classes
    scored under the query's valid mask, the marking classes under that mask times ``disc``
    (the ground within the reach the query saw markings at). One joint NCC over both groups.

    The marking group is correlated over the bounding box of ``disc`` only (its templates are
    zero outside it): templates cropped to the box on a canvas cropped by the same margins,
    whose placements are the area group's (FFTs of about half the side at the finer levels).

    Parameters
    ----------
    layers : (C, H, W) float32, class-weighted map canvas.
    template_shape : (h, w)
    marking : (indices of the marking classes in ``layers``, disc (h, w) float32 in [0, 1])
    """

    def __init__(self, layers: np.ndarray, template_shape: tuple[int, int],
                 marking: tuple[np.ndarray, np.ndarray]):
        mark_idx, self.disc = marking
        self.mark = np.asarray(mark_idx)
        self.area = np.setdiff1d(np.arange(layers.shape[0]), self.mark)
        area = MapSpectrum(layers[self.area], template_shape)
        self.out_shape = area.out_shape
        #: the disc's bounding box in template pixels: rows, then columns (no marking seen: the
        #: whole template, whose marking masks are zero)
        self.box = support_box(self.disc > 0) or (slice(0, template_shape[0]), slice(0, template_shape[1]))
        r, c = self.box
        oh, ow = self.out_shape
        canvas = layers[self.mark, r.start:r.stop + oh - 1, c.start:c.stop + ow - 1]
        self.specs = (area, MapSpectrum(canvas, (r.stop - r.start, c.stop - c.start)))

    def marking_mask(self, mask: np.ndarray) -> np.ndarray:
        """The marking group's mask(s): ``mask`` (..., h, w) times the disc, cropped to its box."""
        return (mask * self.disc)[(Ellipsis,) + self.box]

    def variance(self, mask: np.ndarray) -> np.ndarray:
        """The map's variance under ``mask`` (h, w), each group under its own mask, (oh, ow);
        under each of a stack of masks (K, h, w), (K, oh, ow)."""
        return map_variance(self.specs[0], mask) + map_variance(self.specs[1], self.marking_mask(mask))

    def ncc(self, templates: np.ndarray, masks: np.ndarray, var: np.ndarray) -> np.ndarray:
        """(K, oh, ow) joint NCC of (K, C, h, w) templates with one variance surface ``var``."""
        return self._joint(templates, masks, var[None])

    def ncc_each(self, templates: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """(K, oh, ow) joint NCC of each template under its own mask's :meth:`variance`, in one
        batch of FFTs: the same bits as :meth:`ncc` of one template at a time (headings far
        apart, whose masks differ)."""
        return self._joint(templates, masks, self.variance(masks), alone=True)

    def _joint(self, templates: np.ndarray, masks: np.ndarray, var: np.ndarray, alone: bool = False) -> np.ndarray:
        """Both groups' numerators and query energies summed, over ``var`` ((1 or K), oh, ow)."""
        num_a, qe_a, n = _numerator(self.specs[0], templates[:, self.area], masks, alone)
        marks = templates[:, self.mark][(Ellipsis,) + self.box]
        num_m, qe_m, _ = _numerator(self.specs[1], marks, self.marking_mask(masks), alone)
        return _finish(num_a + num_m, qe_a + qe_m, n, var)


# -- one placement: the localizer's and the refiners' score of a pose -----------------------
def ncc_at(query, layers: np.ndarray, frame, pose, classes: tuple[str, ...], known: np.ndarray | None = None) -> float:
    """Masked multi-class (joint) NCC of the query placed at one ``pose`` on a map canvas, by direct sums
    (the query drawn into the canvas; the FFT kernels above score every offset at once).

    Parameters
    ----------
    query : BEVRaster
    layers : (C, H, W) float32, the map canvas of ``classes`` (``alignment._search.class_canvas``)
    frame : MapFrame of the canvas
    pose : world pose of the query's ego
    classes : the classes of ``layers`` (all present in the query)
    known : (H, W) bool, optional; where the canvas holds map data (others do not count)

    Returns
    -------
    float in [-1, 1]: the joint NCC over the query's observed pixels (-1 if none).
    """
    from .raster import project_query_to_map

    q = query.with_classes(classes)
    ql, m = project_query_to_map(q, pose, frame, interpolation="linear")
    if known is not None:
        m = m & known
    if float(m.sum()) < 1:
        return -1.0
    a = ql[:, m]
    b = layers[:, m]
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    den = math.sqrt(float((a * a).sum()) * float((b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0


def placement_ncc(query, window, pose) -> float:
    """Masked multi-class NCC of the query at ``pose`` on the window, at the map's resolution.

    The same score for any pose in any block (unweighted classes, no blur, only
    pixels the query observed and the window holds), so answers of different
    coarse candidates can be compared with it (``LocalizerConfig.select = "ncc"``).
    Returns a float in [-1, 1]; -1 when the query covers no pixel of the window.
    """
    from .alignment._search import class_canvas, common_classes

    classes = common_classes(query, window)
    if not classes:
        return -1.0
    half = 0.5 * math.hypot(*query.frame.extent_m) + 1.0
    layers, known, frame = class_canvas(window, classes, (pose.x - half, pose.y - half,
                                                        pose.x + half, pose.y + half),
                                        window.frame.resolution)
    return ncc_at(query, layers, frame, pose, classes, known)
