"""Feature channels shared by the retrievers: class groups, softened edges, pyramids.

A *channel* is one layer the retrievers correlate: a class, a union of classes
(``"ped_crossing+stop_line"``) or the softened boundary of one
(``"edge:drivable_area"``). Map channels live on a north-up *canvas* (a
:class:`~bevclassic.geometry.MapFrame` that covers the search window plus a border
of half a template, so that every position inside the window can be scored).
Query channels are rotated into north-up *templates* whose centre is the ego origin.

Unknown query pixels never count as "no class": query channels are carried
premultiplied by their validity weight ``w`` in [0, 1], and every correlation sums
over ``w`` only.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from .._checks import is_finite_number
from ..errors import ConfigError, InputError
from ..geometry import EgoFrame, MapFrame, grid_steps, rotated_stack
from ..raster import CLASSES, MARKING_CLASSES, BEVRaster, MapRaster, downsample

__all__ = ["ChannelSpec", "parse_channels", "channel_stack", "MapCanvas",
           "map_canvas", "QueryPyramid", "query_pyramid", "channel_variance", "channel_structure_m2",
           "active_channels", "support_groups",
           "apply_support", "MARKING_CLASSES", "templates", "disc_mask",
           "template_size", "edge_halo_px"]


@dataclass(frozen=True)
class ChannelSpec:
    """One correlated channel: the union of ``classes``, or its boundary when ``edge``."""

    name: str
    classes: tuple[str, ...]
    edge: bool
    weight: float


def parse_channels(weights: Mapping[str, float], *, where: str = "channels") -> tuple[ChannelSpec, ...]:
    """Parse ``{"drivable_area": 1.0, "ped_crossing+stop_line": 1.0, "edge:drivable_area": .5}``.

    Channels with weight 0 are dropped. Unknown class names or negative weights raise
    :class:`~bevclassic.errors.ConfigError`.
    """
    if not isinstance(weights, Mapping):
        raise ConfigError(f"{where}: must map channel names to weights, got {weights!r}")
    specs = []
    for name, weight in weights.items():
        if not isinstance(name, str):
            raise ConfigError(f"{where}: a channel name is a string of class names, got {name!r}")
        # a string ("0.5") or a bool (True) is no weight, whatever float() makes of it
        if not is_finite_number(weight) or weight < 0:
            raise ConfigError(f"{where}.{name}: weight must be a finite number >= 0, got {weight!r}")
        w = float(weight)
        body = name[5:] if name.startswith("edge:") else name
        classes = tuple(c.strip() for c in body.split("+"))
        for c in classes:
            if c not in CLASSES:
                raise ConfigError(f"{where}.{name}: unknown class '{c}' (classes: {', '.join(CLASSES)})")
        if w > 0:
            specs.append(ChannelSpec(name, classes, name.startswith("edge:"), w))
    if not specs:
        raise ConfigError(f"{where}: at least one channel needs a positive weight")
    return tuple(specs)


def _union(layers: np.ndarray, classes: Sequence[str], wanted: Sequence[str]) -> np.ndarray:
    out = np.zeros(layers.shape[1:], np.float32)
    for c in wanted:
        if c in classes:
            np.maximum(out, layers[classes.index(c)], out=out)
    return out


def _soft_edge(a: np.ndarray, valid: np.ndarray | None, sigma_px: float) -> np.ndarray:
    """Boundary band of a (H, W) class layer in [0, 1], softened by a Gaussian.

    The interior of a large area carries no position signal; its boundary does.
    Where ``valid`` is given, the border between observed and unknown pixels is not a
    boundary of the class.
    """
    import cv2

    k = np.ones((3, 3), np.uint8)
    a8 = (a >= 0.5).astype(np.uint8)
    band = (cv2.dilate(a8, k) - cv2.erode(a8, k)).astype(np.float32)
    if valid is not None:
        band *= cv2.erode(valid.astype(np.uint8), k).astype(np.float32)
    if sigma_px > 0:
        band = cv2.GaussianBlur(band, (0, 0), sigma_px)
        # a fixed scale (not the raster's own maximum), so that a map's channels are the
        # same whether computed whole, in strips or per window
        np.minimum(band * (1.0 / _edge_peak(float(sigma_px))), 1.0, out=band)
    return band


@functools.lru_cache(maxsize=32)
def _edge_peak(sigma_px: float) -> float:
    """Peak of the softened band of a straight boundary (the scale of :func:`_soft_edge`)."""
    import cv2

    r = int(math.ceil(4 * sigma_px)) + 4
    a8 = np.zeros((8, 2 * r), np.uint8)
    a8[:, r:] = 1
    k = np.ones((3, 3), np.uint8)
    band = (cv2.dilate(a8, k) - cv2.erode(a8, k)).astype(np.float32)
    return float(cv2.GaussianBlur(band, (0, 0), sigma_px).max())


def edge_halo_px(specs: Sequence[ChannelSpec], edge_sigma_m: float, resolution: float) -> int:
    """Raster pixels beyond a strip that its channels depend on (dilation plus blur reach)."""
    if not any(s.edge for s in specs):
        return 0
    return int(math.ceil(4 * edge_sigma_m / resolution)) + 3


def channel_stack(layers: np.ndarray, classes: Sequence[str], specs: Sequence[ChannelSpec], *,
                  resolution: float, edge_sigma_m: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(C, H, W) class layers -> (K, H, W) float32 channels in [0, 1]."""
    classes = tuple(classes)
    out = np.empty((len(specs),) + layers.shape[1:], np.float32)
    for i, s in enumerate(specs):
        u = _union(layers, classes, s.classes)
        out[i] = _soft_edge(u, valid, edge_sigma_m / resolution) if s.edge else u
    return out


def block_factor(coarse: float, fine: float, what: str) -> int:
    """How many ``fine`` pixels a ``coarse`` one averages; InputError when ``coarse`` is no whole multiple of
    ``fine`` (the map and query canvases, and the preflight that checks a dataset's maps before any work)."""
    f = coarse / fine
    r = round(f)
    if r < 1 or abs(f - r) > 1e-6:
        raise InputError(f"{what}: {coarse} m/px is not a whole multiple of {fine} m/px")
    return int(r)


def template_size(resolution: float, radius_m: float) -> int:
    """Even template side in pixels covering a disc of ``radius_m``."""
    return 2 * int(math.ceil(radius_m / resolution - 1e-9))


def disc_mask(size: int, resolution: float, radius_m: float) -> np.ndarray:
    """(size, size) float32 1 inside the disc of ``radius_m`` around the canvas centre."""
    c = (np.arange(size) + 0.5 - size / 2) * resolution
    return (c[:, None] ** 2 + c[None, :] ** 2 <= radius_m ** 2 + 1e-9).astype(np.float32)


@dataclass(frozen=True, eq=False)
class MapCanvas:
    """Map channels on a padded north-up canvas at one resolution.

    Attributes
    ----------
    channels : (K, H, W) float32
    frame : MapFrame
        Geometry of the canvas; the window starts ``pad`` pixels in from every edge.
    pad : int
        Border in pixels (half a template plus any extra search margin).
    valid : (H, W) float32
        Fraction of each canvas pixel covered by the map raster (0 = unknown map).
    """

    channels: np.ndarray
    frame: MapFrame
    pad: int
    valid: np.ndarray

    @property
    def complete(self) -> bool:
        """True when the map covers the whole canvas."""
        return bool(self.valid.min() >= 1.0 - 1e-6)


def map_canvas(window: MapRaster, window_bounds: Sequence[float], specs: Sequence[ChannelSpec], *,
               resolution: float, pad: int, edge_sigma_m: float, strip_px: int = 512) -> MapCanvas:
    """Channels of ``window`` on a canvas covering ``window_bounds`` plus ``pad`` pixels.

    Map outside the raster: zeros, with 0 in the validity channel (see "The map beyond a window" in
    :mod:`bevclassic.raster`). The canvas origin is the
    window's north-west corner minus the border, snapped to the map's pixel grid. The
    raster is processed in strips of about ``strip_px`` raster rows (plus the reach of the
    edge softening), so a city map never needs its channels at full resolution at once;
    the result does not depend on the strip size.
    """
    f = block_factor(resolution, window.resolution, "retrieval resolution")
    x0, y0, x1, y1 = (float(v) for v in window_bounds)
    res = window.resolution
    ncols = grid_steps(x1, x0, resolution, "up") + 2 * pad
    nrows = grid_steps(y1, y0, resolution, "up") + 2 * pad
    # snap the canvas corner onto the map raster's pixel grid
    mx0, _, _, my1 = window.frame.bounds
    cx0 = mx0 + grid_steps(x0 - pad * resolution, mx0, res, "nearest") * res
    cy1 = my1 + grid_steps(y1 + pad * resolution, my1, res, "nearest") * res
    frame = MapFrame((cx0, cy1 - nrows * resolution, cx0 + ncols * resolution, cy1), resolution)
    out = np.zeros((len(specs) + 1, nrows, ncols), np.float32)
    # the raster's pixel offset in the canvas at the raster's resolution
    c_off = grid_steps(mx0, cx0, res, "nearest")
    r_off = grid_steps(cy1, my1, res, "nearest")
    H, W = window.layers.shape[1:]
    c0, c1 = max(0, c_off), min(ncols * f, c_off + W)
    halo = edge_halo_px(specs, edge_sigma_m, res)
    step = max(1, strip_px // f)
    for R0 in range(0, nrows, step):
        R1 = min(nrows, R0 + step)
        a0, a1 = max(0, R0 * f - r_off), min(H, R1 * f - r_off)  # raster rows in this strip
        if a1 <= a0 or c1 <= c0:
            continue
        h0, h1 = max(0, a0 - halo), min(H, a1 + halo)
        feats = channel_stack(window.layers[:, h0:h1].astype(np.float32), window.classes, specs,
                              resolution=res, edge_sigma_m=edge_sigma_m)
        buf = np.zeros((len(specs) + 1, (R1 - R0) * f, ncols * f), np.float32)
        b0 = a0 + r_off - R0 * f
        buf[:-1, b0:b0 + a1 - a0, c0:c1] = feats[:, a0 - h0:a1 - h0, c0 - c_off:c1 - c_off]
        buf[-1, b0:b0 + a1 - a0, c0:c1] = 1.0
        out[:, R0:R1] = downsample(buf, f)
    return MapCanvas(out[:-1], frame, pad, out[-1])


@dataclass(frozen=True, eq=False)
class QueryPyramid:
    """Query channels at one resolution, premultiplied by their validity weight.

    Attributes
    ----------
    values : (K, h, w) float32, channel value x weight
    weight : (h, w) float32 in [0, 1], fraction of observed pixels
    frame : EgoFrame
    """

    values: np.ndarray
    weight: np.ndarray
    frame: EgoFrame


def _undivided_query(query: BEVRaster, r: float, step: int) -> str:
    """Why a query's edge cannot be averaged into the retriever's ``r`` m pixels, and which edges could: whole
    multiples of ``step`` query pixels (every resolution's factor)."""
    h, w = query.shape
    q = query.resolution

    def would(n: int) -> str:
        sizes = sorted({k * step for k in (n // step, -(-n // step)) if k > 0})
        return " or ".join(f"{k * q:g} m ({k} px)" for k in sizes)

    if w == h:
        fits = [f"an edge of {would(w)}"]
    else:
        fits = [f"a {name} of {would(n)}" for name, n in (("width", w), ("height", h)) if n % step]
    return (f"query {w} x {h} px at {q:g} m/px is {w * q:g} m x {h * q:g} m, not a whole number of the "
            f"retriever's {r:g} m pixels ({', '.join(fits)} would be; or crop or pad the query)")


def query_pyramid(query: BEVRaster, specs: Sequence[ChannelSpec], *, resolutions: Sequence[float],
                  edge_sigma_m: float) -> tuple[QueryPyramid, ...]:
    """Query channels area-averaged to each of ``resolutions`` (multiples of the query's)."""
    h, w = query.shape
    factors = [block_factor(r, query.resolution, "query resolution") for r in resolutions]
    for r, f in zip(resolutions, factors):
        if h % f or w % f:
            raise InputError(_undivided_query(query, r, math.lcm(*factors)), key="query")
    valid = query.valid.astype(np.float32)
    feats = channel_stack(query.layers, query.classes, specs, resolution=query.resolution,
                          edge_sigma_m=edge_sigma_m, valid=query.valid) * valid
    return tuple(QueryPyramid(downsample(feats, f), downsample(valid, f), EgoFrame((h // f, w // f), r))
                 for r, f in zip(resolutions, factors))


def support_groups(specs: Sequence[ChannelSpec], query: BEVRaster, *, radius_m: float,
                   margin_m: float, min_radius_m: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Support radius per weight group and the group of each channel.

    Perception reports painted markings only near the vehicle (beyond that, "no
    marking" is an absence of evidence, not evidence of absence). Channels made only
    of marking classes are therefore correlated inside the disc that holds the
    query's observed markings (their farthest pixel plus ``margin_m``); every other
    channel over the whole ``radius_m`` disc. A negative ``margin_m`` turns this
    off: one group, the whole disc, for every channel.

    Returns
    -------
    radii : (G,) float, metres (group 0 is the full disc)
    groups : (K,) int
    """
    is_mark = np.array([all(c in MARKING_CLASSES for c in s.classes) for s in specs])
    if margin_m < 0 or not is_mark.any():
        return np.array([radius_m]), np.zeros(len(specs), int)
    groups = is_mark.astype(int)
    marks = _union(query.layers, query.classes, MARKING_CLASSES) * query.valid
    ego = query.frame.pixel_centers_ego()
    rho = np.hypot(ego[..., 0], ego[..., 1])[marks >= 0.5]
    r_mark = float(rho.max()) + margin_m if rho.size else radius_m
    return np.array([radius_m, float(np.clip(r_mark, min_radius_m, radius_m))]), groups


def apply_support(vals: np.ndarray, wts: np.ndarray, radii: np.ndarray, groups: np.ndarray, *,
                  resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Restrict templates to each group's disc: -> vals (R, K, S, S), wts (R, G, S, S)."""
    size = vals.shape[-1]
    discs = np.stack([disc_mask(size, resolution, float(r)) for r in radii])  # (G, S, S)
    return vals * discs[groups][None], wts[:, None] * discs[None]


def channel_variance(q: QueryPyramid) -> np.ndarray:
    """(K,) weighted per-pixel variance of each query channel over its observed support."""
    n = float(q.weight.sum())
    if n <= 0:
        return np.zeros(q.values.shape[0])
    mu = q.values.sum((1, 2), dtype=np.float64) / n
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.where(q.weight > 1e-6, q.values.astype(np.float64) ** 2 / q.weight, 0.0).sum((1, 2))
    return sq / n - mu ** 2


def channel_structure_m2(q: QueryPyramid) -> np.ndarray:
    """(K,) observed structure of each query channel: its squared deviations from the mean,
    summed over the observed pixels, in m^2.

    For a binary channel covering a share ``p`` of the observed area ``A`` this is
    ``p (1 - p) A``, about the observed area of the rarer of "class" and "no class". It
    does not shrink with the size of the observed area, unlike the per-pixel variance,
    by which a stop line or a few divider dashes in a 100 m disc look like nothing.
    """
    n = float(q.weight.sum())
    return channel_variance(q) * n * q.frame.resolution ** 2


def active_channels(query: BEVRaster, specs: Sequence[ChannelSpec], *, min_area_m2: float,
                    edge_sigma_m: float, level: QueryPyramid, full: QueryPyramid | None = None) -> np.ndarray:
    """(K,) bool, the channels that take part in a retriever's score.

    With ``min_area_m2 >= 0``: those of which the query observed at least ``min_area_m2`` of
    structure (:func:`channel_structure_m2` at the query's own resolution, so thin markings
    are not averaged away first). With ``min_area_m2 < 0``: the older per-pixel variance
    test (> 1e-3) on ``level``, the retriever's own working resolution, which ignores rare
    markings; kept so the two can be compared. ``full``: the query's channels at its own
    resolution with ``edge_sigma_m``, when the caller has them already.
    """
    if min_area_m2 < 0:
        return channel_variance(level) > 1e-3
    if full is None:
        (full,) = query_pyramid(query, specs, edge_sigma_m=edge_sigma_m, resolutions=[query.resolution])
    return channel_structure_m2(full) >= min_area_m2


def templates(q: QueryPyramid, yaws: Sequence[float], *, resolution: float, size: int,
              radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the query into north-up templates, one per heading hypothesis.

    Parameters
    ----------
    q : QueryPyramid at ``resolution / s`` for an integer supersampling ``s >= 1``.
    yaws : sequence of float, radians (world heading of the ego x axis).
    resolution : float, metres per template pixel.
    size : int, even template side; the ego origin sits at its centre.
    radius_m : float, disc support (pixels farther than this get weight 0).

    Returns
    -------
    values : (R, K, size, size) float32, premultiplied by the weight
    weight : (R, size, size) float32
    """
    s = block_factor(resolution, q.frame.resolution, "template resolution")
    ext = size * resolution
    tframe = MapFrame((-ext / 2, -ext / 2, ext / 2, ext / 2), resolution / s)
    # hypotheses often share a heading (peaks of one road direction): rotate each heading once
    uniq, inverse = np.unique(np.asarray(yaws, float), return_inverse=True)
    warped = rotated_stack(np.concatenate([q.values, q.weight[None]], 0), uniq,
                           dst_pixel_from_world=tframe.pixel_from_world(), src_pixel_from_ego=q.frame.pixel_from_ego(),
                           dst_shape=tframe.shape)
    warped = downsample(warped, s)
    disc = disc_mask(size, resolution, radius_m)
    vals = warped[:, :-1] * disc
    wts = warped[:, -1] * disc
    if len(uniq) < len(inverse) or np.any(inverse != np.arange(len(inverse))):
        vals, wts = vals[inverse.ravel()], wts[inverse.ravel()]
    return vals, wts
