"""Candidate places of a whole city: rotation-invariant ring descriptors in a k-d tree.

Searching a city map exhaustively costs the coarse stage one FFT correlation per heading
over the whole map, linear in its area. Instead every *place* of the map (a lattice of
``stride_m``) is described by the mean of each area channel over ``rings`` concentric
rings of the query disc (Scan Context's ring key: invariant to the unknown heading),
and the places are held in a :class:`scipy.spatial.cKDTree`. A query's ring means are
taken over its *observed* pixels only, so occlusion does not bias them; rings the query
observed too little of are left out by searching the tree of the ring prefix it did
observe (one tree per prefix length). Marking channels are not used: perception sees
paint only near the car, so its ring means far out would be biased low.

Only the best places then go to the coarse matched filter, over a few metres around
each, with every heading (:func:`local_matched_filter`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..raster import MARKING_CLASSES
from . import _features as F

__all__ = ["PlaceIndex", "build_places", "query_descriptor", "local_matched_filter"]


@dataclass(frozen=True, eq=False)
class PlaceIndex:
    """Ring descriptors of the places of a map (part of the map-level index).

    Attributes
    ----------
    xy : (N, 2) float32 world position of each place
    desc : (N, C, R) float32 ring means, z-scored per dimension and scaled by the
        square root of the channel weight
    mean, std : (C, R) float32 statistics used to z-score
    channels : (C,) int, the retriever channels described
    """

    xy: np.ndarray
    desc: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    channels: np.ndarray
    _trees: dict = field(default_factory=dict, repr=False)

    def inside(self, window) -> "PlaceIndex":
        x0, y0, x1, y1 = window
        m = (self.xy[:, 0] >= x0) & (self.xy[:, 0] <= x1) & (self.xy[:, 1] >= y0) & (self.xy[:, 1] <= y1)
        if m.all():
            return self
        return PlaceIndex(self.xy[m], self.desc[m], self.mean, self.std, self.channels)

    def nearest(self, q: np.ndarray, rings: int, k: int) -> np.ndarray:
        """Indices of the ``k`` places nearest to descriptor ``q`` (C, R) over its first ``rings`` rings."""
        from scipy.spatial import cKDTree

        if rings not in self._trees:
            self._trees[rings] = cKDTree(np.ascontiguousarray(self.desc[:, :, :rings].reshape(len(self.xy), -1)))
        k = min(k, len(self.xy))
        _, idx = self._trees[rings].query(q[:, :rings].reshape(-1), k=k)
        return np.atleast_1d(idx)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"places_xy": self.xy, "places_desc": self.desc, "places_mean": self.mean,
                "places_std": self.std, "places_channels": self.channels}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> "PlaceIndex":
        return cls(a["places_xy"], a["places_desc"], a["places_mean"], a["places_std"],
                   np.asarray(a["places_channels"]))


def place_channels(specs) -> np.ndarray:
    return np.array([i for i, s in enumerate(specs) if not all(c in MARKING_CLASSES for c in s.classes)])


def _ring_kernels(resolution: float, radius_m: float, rings: int) -> np.ndarray:
    size = F.template_size(resolution, radius_m)
    c = (np.arange(size) + 0.5 - size / 2) * resolution
    rho = np.hypot(c[None, :], c[:, None])
    edges = np.linspace(0.0, radius_m, rings + 1)
    return np.stack([((rho >= edges[r]) & (rho < edges[r + 1])).astype(np.float32) for r in range(rings)])


def build_places(canvas: F.MapCanvas, specs, *, radius_m: float, rings: int, stride_m: float,
                 map_bounds) -> PlaceIndex:
    """Ring means of ``canvas`` (raw channels with their validity) at every ``stride_m`` place of the map."""
    from scipy.signal import fftconvolve

    res = canvas.frame.resolution
    chans = place_channels(specs)
    kern = _ring_kernels(res, radius_m, rings)
    step = max(1, int(round(stride_m / res)))
    bx0, _, _, by1 = canvas.frame.bounds
    x0, y0, x1, y1 = map_bounds
    # canvas pixels whose corner (the position of a template centred there) is a place
    j0 = int(math.ceil((x0 - bx0) / res - 1e-6))
    i0 = int(math.ceil((by1 - y1) / res - 1e-6))
    jj = np.arange(j0, int(math.floor((x1 - bx0) / res + 1e-6)) + 1, step)
    ii = np.arange(i0, int(math.floor((by1 - y0) / res + 1e-6)) + 1, step)
    # a kernel of even size S centred on pixel corner (i, j) covers pixels i - S/2 .. i + S/2 - 1
    half = kern.shape[-1] // 2
    valid = canvas.valid.astype(np.float32)
    known = np.stack([fftconvolve(valid, k[::-1, ::-1], mode="full") for k in kern])  # (R, H+S-1, W+S-1)
    sel = np.ix_(ii + half - 1, jj + half - 1)
    kn = np.stack([k[sel] for k in known])  # (R, ni, nj)
    desc = np.empty((len(chans), rings, len(ii), len(jj)), np.float32)
    for a, ci in enumerate(chans):
        cv = canvas.channels[ci] * valid
        for r, k in enumerate(kern):
            desc[a, r] = fftconvolve(cv, k[::-1, ::-1], mode="full")[sel] / np.maximum(kn[r], 1e-6)
    desc = desc.reshape(len(chans), rings, -1).transpose(2, 0, 1)  # (N, C, R)
    xy = np.stack(np.meshgrid(bx0 + jj * res, by1 - ii * res, indexing="xy"), -1).reshape(-1, 2)
    mean = desc.mean(0)
    std = np.maximum(desc.std(0), 1e-3)
    w = np.sqrt(np.array([specs[c].weight for c in chans], np.float32))[:, None]
    z = ((desc - mean) / std * w).astype(np.float32)
    return PlaceIndex(xy.astype(np.float32), z, mean.astype(np.float32), std.astype(np.float32),
                      chans.astype(np.int64))


def query_descriptor(q: F.QueryPyramid, places: PlaceIndex, specs, *, radius_m: float,
                     min_coverage: float) -> tuple[np.ndarray, int]:
    """A query's ring descriptor (C, R), z-scored like the places, and how many rings (from the
    centre) it observed at least ``min_coverage`` of."""
    rings = places.mean.shape[1]
    ego = q.frame.pixel_centers_ego()
    rho = np.hypot(ego[..., 0], ego[..., 1])
    edges = np.linspace(0.0, radius_m, rings + 1)
    d = np.zeros((len(places.channels), rings), np.float32)
    n_ok = 0
    for r in range(rings):
        ring = (rho >= edges[r]) & (rho < edges[r + 1])
        wsum = float(q.weight[ring].sum())
        if wsum / max(int(ring.sum()), 1) < min_coverage:
            break
        n_ok += 1
        d[:, r] = q.values[places.channels][:, ring].sum(1) / wsum
    w = np.sqrt(np.array([specs[c].weight for c in places.channels], np.float32))[:, None]
    return ((d - places.mean) / places.std * w).astype(np.float32), n_ok


def local_matched_filter(templates: np.ndarray, coarse: np.ndarray, corners, span: int) -> np.ndarray:
    """Matched-filter scores of ``templates`` (R, K, S, S) on ``span x span`` offsets of the whitened
    coarse canvas (K, H, W) from each top-left corner ``(r, c)`` in ``corners`` -> (P, R, span, span)."""
    from numpy.lib.stride_tricks import sliding_window_view

    r_n, k_n, s, _ = templates.shape
    t = templates.reshape(r_n, k_n * s * s).T  # (K S S, R)
    out = np.empty((len(corners), r_n, span, span), np.float32)
    for p, (r0, c0) in enumerate(corners):
        patch = np.asarray(coarse[:, r0:r0 + s + span - 1, c0:c0 + s + span - 1], np.float32)
        win = sliding_window_view(patch, (s, s), axis=(1, 2))  # (K, span, span, S, S)
        win = win.transpose(1, 2, 0, 3, 4).reshape(span * span, k_n * s * s)
        out[p] = (win @ t).T.reshape(r_n, span, span)
    return out
