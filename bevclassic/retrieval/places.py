"""Candidate places of a whole city: rotation-invariant ring descriptors, searched exactly.

Searching a city map exhaustively costs the coarse stage one FFT correlation per heading
over the whole map, linear in its area. Instead every *place* of the map (a lattice of
``stride_m``) is described, per channel and each of ``rings`` concentric rings of
the query disc, by the magnitudes of the ring's first circular harmonics (the ring mean is
Scan Context's ring key; all are invariant to the unknown heading). A query's
coefficients are taken over its *observed* pixels only, so occlusion does not bias the
ring means; rings the query observed too little of are left out of the distance (the
distance is over the ring prefix it did observe). Marking channels are described over
their inner rings only: perception sees paint only near the car, so farther out their
ring means would be biased low. Each dimension's squared distance is weighted by the
inverse of its noise (:data:`PLACE_NOISE`, how far a query's descriptor lies from that of
the place nearest its truth): the inner ring's harmonics, which the 8 m lattice offset
alone turns over, count for little.

:meth:`PlaceIndex.best` ranks every place by its exact distance to the query (one
matrix-vector product; at 25 km^2 390,000 places x 90 dimensions), ranks the best of them
again with the distance their harmonics' *phases* add (the magnitudes cannot tell a
junction from one with its rings turned against each other), and keeps the best place of
each block of the map, so the candidates are distinct spots rather than the neighbours of
one street. The phases also give each place's heading (:meth:`PlaceIndex.heading_profiles`):
the coarse matched filter then scores a few metres around each place at only its best
headings (:func:`heading_indices`, :func:`local_matched_filter`) instead of all of them.
How the retriever uses them, one query at a time, is :mod:`~bevclassic.retrieval.place_search`:
it scores the best pairs again at the fine level, because the 4 m filter ranks a city's
look-alikes above the truth far more often than the 2 m masked NCC does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..geometry import grid_steps
from ..raster import MARKING_CLASSES
from . import _features as F

__all__ = ["PlaceIndex", "QueryDescriptor", "build_places", "query_descriptor", "heading_indices",
           "local_matched_filter", "PLACE_NOISE", "noise_weights"]


#: headings (an even lattice) over which :meth:`PlaceIndex.phase_distances` lines up the phases
PHASE_HEADINGS = 36

#: principal directions of the places' descriptors whose distance bounds the full one from
#: below in :meth:`PlaceIndex.best`'s pool (16 of 72 hold ~93 % of the spread at 25 km2)
PRUNE_DIMS = 16


@dataclass(frozen=True, eq=False)
class PlaceIndex:
    """Ring descriptors of the places of a map (part of the map-level index).

    Attributes
    ----------
    xy : (N, 2) float32 world position of each place
    desc : (N, C, R, H+1) float32 magnitudes of each ring's circular harmonics 0..H,
        z-scored per dimension and scaled by the square root of the channel weight
    mean, std : (C, R, H+1) float32 statistics used to z-score
    channels : (C,) int, the retriever channels described
    coef : (N, C, R, H) complex64, the harmonics 1..H themselves (their phases give
        the heading), divided by the ``std`` of their magnitudes and scaled like ``desc``
    scale : (C, R, H+1) float32, the factor each z-scored dimension was multiplied by (the
        square root of its weight; 0: a dimension not described, e.g. a marking channel's outer
        rings); a query is described with it
    """

    xy: np.ndarray
    desc: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    channels: np.ndarray
    coef: np.ndarray
    scale: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False)

    def inside(self, window) -> "PlaceIndex":
        x0, y0, x1, y1 = window
        m = (self.xy[:, 0] >= x0) & (self.xy[:, 0] <= x1) & (self.xy[:, 1] >= y0) & (self.xy[:, 1] <= y1)
        if m.all():
            return self
        return PlaceIndex(self.xy[m], self.desc[m], self.mean, self.std, self.channels,
                          self.coef[m], self.scale)

    def best(self, q: "QueryDescriptor", n: int, block_m: float, *, phase_weight: float = 0.0,
             pool: int = 0, with_distances: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Indices of the ``n`` places most similar to query descriptor ``q`` over its observed
        rings, at most one per ``block_m`` square block of the map, most similar first.

        Neighbouring places of one street look alike, so the nearest places in descriptor
        space crowd around a few spots; one per block spreads the same budget over ``n``
        distinct spots. The distances are exact (a matrix-vector product over all places, or
        for the phase pool :meth:`_nearest`'s pruned search).
        With ``phase_weight > 0`` the best ``pool`` places by magnitude are ranked again by
        magnitude distance plus ``phase_weight`` times their :meth:`phase_distances` (the
        magnitudes cannot tell a scene from one with its rings turned against each other).
        ``with_distances``: also the distances that ranked them (ascending), ``(indices, distances)``.
        """
        m = len(self.xy)
        if phase_weight > 0 and 0 < pool < m and q.rings > 0:
            part, d2 = self._nearest(q, pool)
        else:
            d2 = self.distances(q.mag, q.rings)
            part = np.arange(m)
            if phase_weight > 0 and 0 < pool < m:  # no ring observed: every distance ties
                part = np.argpartition(d2, pool - 1)[:pool]
                d2 = d2[part]
        if phase_weight > 0 and pool > 0 and m > 0:
            d2 = d2 + phase_weight * self.phase_distances(q, part)
        blocks = self.blocks(block_m)[part]
        m = len(d2)
        take = min(m, 32 * n)
        while True:
            sub = np.argpartition(d2, take - 1)[:take] if take < m else np.arange(m)
            sub = sub[np.argsort(d2[sub], kind="stable")]
            _, first = np.unique(blocks[sub], return_index=True)
            if len(first) >= n or take == m:
                break
            take = min(m, 4 * take)
        first.sort()
        keep = sub[first[:n]]
        return (part[keep], d2[keep]) if with_distances else part[keep]

    def heading_profiles(self, q: "QueryDescriptor", idx: np.ndarray, yaws: np.ndarray) -> np.ndarray:
        """(len(idx), len(yaws)) ``Re sum_{c,r,k>=1} a_place conj(a_query) e^{i k yaw}``: how well
        the query turned by each heading matches each place's harmonics.

        Rotating the scene by ``yaw`` multiplies harmonic ``k`` by ``exp(-i k yaw)``
        (:mod:`~bevclassic.retrieval.descriptors`), so the profile peaks at the heading that
        lines the query's phases up with the place's."""
        return _profiles(self.coef[idx], q, yaws)

    def phase_distances(self, q: "QueryDescriptor", idx: np.ndarray) -> np.ndarray:
        """(len(idx),) the part of the complex distance ``min_yaw |a_place - e^{-ik yaw} a_query|^2``
        of harmonics ``k >= 1`` that the magnitudes do not see: ``2 (sum |a_p| |a_q| - max_yaw profile)``,
        0 when one heading lines every phase up. The maximum is taken over :data:`PHASE_HEADINGS` headings."""
        c = self.coef[idx]
        prof = _profiles(c, q, np.arange(PHASE_HEADINGS) * (2 * np.pi / PHASE_HEADINGS))
        mags = np.abs(c).reshape(len(idx), -1) @ np.abs(q.coef).reshape(-1)
        return 2.0 * np.maximum(mags - prof.max(1), 0.0)

    def distances(self, q: np.ndarray, rings: int, idx: np.ndarray | None = None) -> np.ndarray:
        """(N,) squared distance of every place (or ``(len(idx),)`` of the places ``idx``) to
        descriptor ``q`` over its first ``rings`` rings."""
        cols, flat = self._described()
        qv = self._ring_vector(q, rings)
        norms = self._cache["norms"][:, rings]
        if idx is not None:
            norms, flat = norms[idx], flat[idx]
        return norms - 2.0 * (flat @ qv[cols]) + float(qv @ qv)

    def _ring_vector(self, q: np.ndarray, rings: int) -> np.ndarray:
        """Descriptor ``q`` over its first ``rings`` rings (the others 0), flattened like a place's."""
        qm = np.zeros(self.desc.shape[1:], np.float32)
        qm[:, :rings] = q[:, :rings]
        return qm.reshape(-1)

    def _described(self) -> tuple[np.ndarray, np.ndarray]:
        """The described dimensions (flat indices) and a contiguous (N, D') copy of the places'
        descriptors over them; builds the per-ring cumulative norms too."""
        if "norms" not in self._cache:
            per_ring = np.einsum("ncrh,ncrh->nr", self.desc, self.desc)
            self._cache["norms"] = np.concatenate([np.zeros((len(self.xy), 1), np.float32),
                                                   np.cumsum(per_ring, 1, dtype=np.float32)], 1)
        if "described" not in self._cache:
            # the dimensions with scale 0 (e.g. a marking channel's outer rings) are 0 at every
            # place; the product is memory-bound, so a contiguous copy without them (~80 % of
            # the dimensions) reads ~80 % of the bytes; built once, like the norms
            cols = np.flatnonzero(np.broadcast_to(self.scale, self.desc.shape[1:]).reshape(-1) != 0)
            self._cache["described"] = (cols, np.ascontiguousarray(self.desc.reshape(len(self.xy), -1)[:, cols]))
        return self._cache["described"]

    def _pruning(self, rings: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_nearest`'s lower bound over the first ``rings`` rings (cached): the mean and the
        :data:`PRUNE_DIMS` principal directions of the places' described dimensions (found on
        every ~20,000th place), each place's projection on them and its shrunk squared norm."""
        key = ("principal", rings)
        if key not in self._cache:
            cols, flat = self._described()
            # the described dimensions of the first ``rings`` rings
            seen = np.flatnonzero(np.unravel_index(cols, self.desc.shape[1:])[1] < rings)
            sample = flat[::max(1, len(flat) // 20_000)][:, seen].astype(np.float64)
            mu = np.zeros(len(cols))
            mu[seen] = sample.mean(0)
            basis = np.zeros((len(cols), min(PRUNE_DIMS, len(seen), len(sample))))
            basis[seen] = np.linalg.svd(sample - mu[seen], full_matrices=False)[2][:basis.shape[1]].T
            b32, mu32 = basis.astype(np.float32), mu.astype(np.float32)
            # (flat - mu) @ basis without an (N, D') temporary; the other rings' rows are 0
            proj = flat @ b32 - mu32 @ b32
            # the bound is a float32 sum of large terms: each place's norm is shrunk by 1e-4 of
            # itself to leave room for the rounding (the bound only gets weaker)
            shrunk = np.einsum("nk,nk->n", proj, proj) * np.float32(1 - 1e-4)
            self._cache[key] = (mu32, b32, proj, shrunk)
        return self._cache[key]

    def warm(self) -> "PlaceIndex":
        """Build the search's caches of the map now (:meth:`_described` and :meth:`_pruning` for
        every number of rings a query can observe), not in the first query: they belong to the
        map (~0.4 s at 25 km2), and a first query that built them took ~4x the time of the next.
        Returns ``self``."""
        if len(self.xy):
            self._described()
            for rings in range(1, self.desc.shape[2] + 1):
                self._pruning(rings)
        return self

    def _nearest(self, q: "QueryDescriptor", k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` places of least :meth:`distances` over the query's rings (any order) and
        those distances.

        Exact, but most places are ruled out by a lower bound: the distance in the
        :data:`PRUNE_DIMS` principal directions of the places' descriptors over those rings (a
        projection on orthonormal directions never lengthens a difference). Among the ``2k``
        places of least bound, the ``k``-th least distance ``t`` bounds the ``k``-th nearest
        place's, so only the places whose bound is within ``t`` (~2-5 % at 25 km2) are measured
        exactly. The directions are found once per number of rings, on every ~20,000th place."""
        rings = q.rings
        cols, _ = self._described()
        mu, basis, proj, shrunk = self._pruning(rings)
        qv = self._ring_vector(q.mag, rings)
        z = (qv[cols] - mu) @ basis
        zz, qq = float(z @ z), float(qv @ qv)
        lb = shrunk - 2.0 * (proj @ z) + zz
        m = len(lb)
        first = np.arange(m)
        if 2 * k < m:
            # ~2k places of least bound without a selection over every place: those at most the
            # bound that ~2k / 16 of every 16th place stay under (any k or more places give a valid
            # t, ones of small bound a tight one)
            sample = lb[::16]
            j = min(len(sample) - 1, 2 * k // 16)
            first = np.flatnonzero(lb <= np.partition(sample, j)[j])
            if len(first) < k:
                first = np.sort(np.argpartition(lb, 2 * k - 1)[:2 * k])
        t = float(np.partition(self.distances(q.mag, rings, first), k - 1)[k - 1])
        cand = np.flatnonzero(lb <= t + 1e-4 * (zz + qq + abs(t)))
        if len(cand) < k:  # only if the rounding room were too small: measure every place
            cand = np.arange(m)
        d = self.distances(q.mag, rings, cand)
        keep = np.argpartition(d, k - 1)[:k]
        return cand[keep], d[keep]

    def blocks(self, block_m: float) -> np.ndarray:
        """(N,) int64 id of each place's ``block_m`` square of the map (cached): :meth:`best` keeps one
        place per block, and a second shortlist skips the blocks a first one holds."""
        key = ("blocks", float(block_m))
        if key not in self._cache:
            lo = self.xy.min(0) if len(self.xy) else np.zeros(2, np.float32)
            b = np.floor((self.xy - lo) / block_m).astype(np.int64)
            self._cache[key] = b[:, 0] * (int(b[:, 1].max(initial=0)) + 1) + b[:, 1]
        return self._cache[key]

    def arrays(self) -> dict[str, np.ndarray]:
        return {"places_xy": self.xy, "places_desc": self.desc, "places_mean": self.mean,
                "places_std": self.std, "places_channels": self.channels, "places_coef": self.coef,
                "places_scale": self.scale}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> "PlaceIndex":
        # every array is required: without the phases the search would silently test every
        # heading, without the scale a query would be described unlike the places
        return cls(a["places_xy"], a["places_desc"], a["places_mean"], a["places_std"],
                   np.asarray(a["places_channels"]), a["places_coef"], np.asarray(a["places_scale"], np.float32))


def _profiles(c: np.ndarray, q: "QueryDescriptor", yaws: np.ndarray) -> np.ndarray:
    """:meth:`PlaceIndex.heading_profiles` of the places' harmonics ``c`` (P, C, R, H)."""
    h = c.shape[-1]
    # z_k = sum_{c,r} a_place conj(a_query) of each harmonic k as one product over the places'
    # contiguous rows: a block matrix whose column k holds harmonic k's query coefficients
    # (a per-harmonic product would run over strided columns, several times slower)
    qk = np.zeros((math.prod(c.shape[1:-1]), h, h), np.complex64)
    qk[:, np.arange(h), np.arange(h)] = np.conj(q.coef).reshape(-1, h)
    z = c.reshape(len(c), -1) @ qk.reshape(-1, h)
    # Re(z_k e^{i k yaw}) = Re z_k cos(k yaw) - Im z_k sin(k yaw)
    ang = np.outer(np.arange(1, h + 1), yaws)
    return np.concatenate([z.real, z.imag], 1) @ np.concatenate([np.cos(ang), -np.sin(ang)])


#: the noise of each place descriptor dimension, per channel: per ring (None: not fitted, weight 1,
#: i.e. a noise as large as the map's own spread) the mean squared difference of harmonics 0..2's
#: z-scored magnitudes between a query and the place nearest its truth, in units of the map's own
#: spread (1). Valid for the settings it was measured at: 5 rings of a 50 m disc on the 8 m
#: lattice of the 4 m coarse level (edge sigma 3 m), marking channels over their inner 2 rings.
#: Measured by ``eval/place_ceiling.py --noise`` on synthetic noisy queries (city_scale_notes.md);
#: the inner ring's harmonics 1-2 are noisier than the map's spread (the
#: 10 m ring turns over within the up to 5.7 m between the truth and its nearest place), so the
#: inverse-noise weights keep them from outvoting the outer rings.
PLACE_NOISE: dict[str, tuple] = {
    "drivable_area": ((0.22, 1.37, 3.86), (0.08, 0.19, 0.34), (0.11, 0.12, 0.26), (0.11, 0.17, 0.23),
                      (0.22, 0.30, 0.52)),
    "edge:drivable_area": ((0.08, 0.75, 2.34), (0.07, 0.30, 0.39), (0.11, 0.15, 0.27), (0.10, 0.20, 0.26),
                           (0.18, 0.29, 0.59)),
    "walkway": ((0.97, 0.60, 1.37), (0.43, 0.41, 1.60), (0.33, 0.15, 0.73), (0.37, 0.25, 0.60),
                (0.61, 0.36, 1.18)),
    "ped_crossing+stop_line": ((0.90, 0.77, 0.97), (1.00, 0.98, 1.36), None, None, None),
    "divider": ((0.75, 1.70, 3.52), (0.41, 0.43, 0.79), None, None, None),
    "carpark_area": ((0.03, 0.28, 1.29), (0.03, 0.05, 0.11), (0.06, 0.08, 0.11), (0.07, 0.08, 0.10),
                     (0.03, 0.03, 0.03)),
}


def _noise_lists(table) -> dict[str, list | None]:
    """A noise table as plain lists (a config value), channel and ring ``None`` kept."""
    return {k: None if v is None else [None if r is None else list(r) for r in v] for k, v in table.items()}


def default_place_noise() -> dict[str, list]:
    """A copy of :data:`PLACE_NOISE` as plain lists (a config option's default)."""
    return _noise_lists(PLACE_NOISE)


def channel_key(name: str) -> tuple[bool, tuple[str, ...]]:
    """A channel by what it describes (edge or area, its set of classes), however its name is
    written: ``"stop_line + ped_crossing"`` is ``"ped_crossing+stop_line"``."""
    edge = name.startswith("edge:")
    return edge, tuple(sorted(c.strip() for c in (name[5:] if edge else name).split("+")))


def resolve_noise(noise, channels) -> dict[str, list]:
    """The noise table of the retriever's ``channels`` (names with a positive weight), by their
    names: ``{}`` turns the noise weighting off; otherwise a channel takes the row ``noise`` gives
    it (``None``: no fitted noise, weight 1) or else :data:`PLACE_NOISE`'s, so a table naming one
    channel changes that channel only. A name in ``noise`` that is none of ``channels`` raises
    (unless ``noise`` is :data:`PLACE_NOISE`, which names the default channels)."""
    if not isinstance(noise, dict):
        raise ValueError(f"place_noise must be a mapping of channel -> rings, got {noise!r}")
    if not noise:
        return {}
    for k, v in noise.items():
        # the shape is checked by check_noise; here only what _noise_lists can read
        if v is not None and not (isinstance(v, (list, tuple))
                                  and all(r is None or isinstance(r, (list, tuple)) for r in v)):
            raise ValueError(f"place_noise[{k!r}] must be None or a list of rings (each None or a list of "
                             f"numbers), got {v!r}")
    given = {channel_key(k): v for k, v in _noise_lists(noise).items()}
    if len(given) < len(noise):
        raise ValueError(f"place_noise names one channel twice: {sorted(noise)}")
    default = {channel_key(k): v for k, v in default_place_noise().items()}
    names = {channel_key(c): c for c in channels}
    unknown = sorted(k for k in noise if channel_key(k) not in names)
    if unknown and given != default:
        raise ValueError(f"place_noise names no channel {unknown} (channels with a positive weight: "
                         f"{', '.join(channels)})")
    out = {}
    for key, name in names.items():
        row = given[key] if key in given else default.get(key)
        if row is not None:
            out[name] = row
    return out


def check_noise(noise, rings: int, harmonics: int) -> None:
    """Raise ValueError unless every entry of a :func:`resolve_noise` table (channel -> per ring
    None or ``harmonics + 1`` numbers >= 0) has ``rings`` rings."""
    for name, per_ring in noise.items():
        if per_ring is None:
            continue  # no fitted noise for this channel
        if not isinstance(per_ring, (list, tuple)) or len(per_ring) != rings:
            raise ValueError(f"place_noise[{name!r}] needs place_rings = {rings} rings (None or place_harmonics + 1 = "
                             f"{harmonics + 1} numbers each), got {per_ring!r}; give a table of that shape, or "
                             "place_noise={} to turn the noise weighting off")
        for r in per_ring:
            if r is None:
                continue
            v = np.asarray(r, float) if isinstance(r, (list, tuple)) else None
            if v is None or v.shape != (harmonics + 1,) or not (np.isfinite(v).all() and (v >= 0).all()):
                raise ValueError(f"place_noise[{name!r}]: each ring needs place_harmonics + 1 = {harmonics + 1} "
                                 f"numbers >= 0 or None, got {r!r}")


def noise_weights(specs, noise, floor: float, rings: int, harmonics: int, markings: bool) -> np.ndarray:
    """(described channels, rings, harmonics + 1) weights ``(1 + floor) / (noise + floor)`` of each
    dimension's squared distance (1: a channel or ring without a fitted noise); ``noise`` as
    :func:`resolve_noise` reads it."""
    noise = resolve_noise(noise, [s.name for s in specs])
    check_noise(noise, rings, harmonics)
    if not floor > 0:
        raise ValueError(f"place_noise_floor must be positive, got {floor}")
    chans = place_channels(specs, markings)
    w = np.ones((len(chans), rings, harmonics + 1))
    for a, c in enumerate(chans):
        for r, v in enumerate(noise.get(specs[c].name) or [None] * rings):
            if v is not None:
                w[a, r] = (1.0 + floor) / (np.asarray(v, float) + floor)
    return w


def place_channels(specs, markings: bool = False) -> np.ndarray:
    """Indices of the channels described: the area channels, and with ``markings`` the marking-only ones."""
    return np.array([i for i, s in enumerate(specs)
                     if markings or not all(c in MARKING_CLASSES for c in s.classes)])


def build_places(canvas: F.MapCanvas, specs, *, radius_m: float, rings: int, harmonics: int, stride_m: float,
                 map_bounds, marking_rings: int = 0, weights=None) -> PlaceIndex:
    """Ring descriptors of ``canvas`` (raw channels with their validity) at every ``stride_m``
    place of the map: per channel and ring, the magnitudes of the circular harmonics
    ``0..harmonics`` (:func:`~bevclassic.retrieval.descriptors.ring_kernels`; ``|a_0|`` is the
    ring mean), each ring normalised by its known share of the map.

    ``marking_rings > 0`` describes the marking-only channels too, over their first
    ``marking_rings`` rings only (perception sees paint only near the car). ``weights``
    (broadcastable to (described channels, rings, harmonics + 1)) multiply each dimension's
    squared distance, on top of its channel's weight."""
    import scipy.fft as sfft

    from .descriptors import ring_kernels

    if not 0 <= marking_rings <= rings:
        raise ValueError(f"marking_rings must be in [0, rings={rings}], got {marking_rings}")
    res = canvas.frame.resolution
    chans = place_channels(specs, marking_rings > 0)
    dims = (len(chans), rings, harmonics + 1)
    try:
        dw = np.ones(dims) if weights is None else np.broadcast_to(np.asarray(weights, float), dims)
    except ValueError:
        raise ValueError(f"weights must broadcast to {dims}, got shape {np.shape(weights)}") from None
    if not (np.isfinite(dw).all() and (dw >= 0).all()):
        raise ValueError("weights must be finite and >= 0")
    marking = np.array([all(c in MARKING_CLASSES for c in specs[i].classes) for i in chans], bool)
    size = F.template_size(res, radius_m)
    kern = ring_kernels(size, res, radius_m, rings, harmonics)  # (R, H+1, S, S), unit mass per ring
    step = max(1, int(round(stride_m / res)))
    bx0, _, _, by1 = canvas.frame.bounds
    x0, y0, x1, y1 = map_bounds
    # canvas pixel corners that are places; the kernel centred on corner (i, j) covers pixels
    # i - S/2 .. i + S/2 - 1, i.e. entry (i + S/2 - 1, j + S/2 - 1) of a full convolution
    j0, i0 = grid_steps(x0, bx0, res, "up"), grid_steps(by1, y1, res, "up")
    jj = np.arange(j0, grid_steps(x1, bx0, res, "down") + 1, step)
    ii = np.arange(i0, grid_steps(by1, y0, res, "down") + 1, step)
    half = size // 2
    sel = np.ix_(ii + half - 1, jj + half - 1)
    H, W = canvas.valid.shape
    shape = (sfft.next_fast_len(H + size - 1), sfft.next_fast_len(W + size - 1))
    kspec = sfft.fft2(kern[..., ::-1, ::-1], s=shape, workers=1)  # convolution with the flipped kernel
    valid = canvas.valid.astype(np.float32)
    vspec = sfft.fft2(valid, s=shape, workers=1)
    known = np.stack([np.real(sfft.ifft2(vspec * kspec[r, 0], workers=1))[sel] for r in range(rings)])
    known = np.maximum(known, 1e-3)  # (R, ni, nj)
    coef = np.zeros((len(ii), len(jj), len(chans), rings, harmonics + 1), np.complex64)
    for a, ci in enumerate(chans):
        cspec = sfft.fft2(canvas.channels[ci] * valid, s=shape, workers=1)
        for r in range(marking_rings if marking[a] else rings):
            for k in range(harmonics + 1):
                coef[:, :, a, r, k] = sfft.ifft2(cspec * kspec[r, k], workers=1)[sel] / known[r]
    coef = coef.reshape(len(ii) * len(jj), len(chans), rings, harmonics + 1)
    desc = np.abs(coef)
    xy = np.stack(np.meshgrid(bx0 + jj * res, by1 - ii * res, indexing="xy"), -1).reshape(-1, 2)
    mean = desc.mean(0)
    std = np.maximum(desc.std(0), 1e-3)
    scale = np.sqrt(np.array([specs[c].weight for c in chans], np.float32))[:, None, None] * np.sqrt(dw).astype(np.float32)
    scale = scale * ~(marking[:, None, None] & (np.arange(rings) >= marking_rings)[None, :, None])
    z = ((desc - mean) / std * scale).astype(np.float32)
    c = (coef[..., 1:] / std[..., 1:] * scale[..., 1:]).astype(np.complex64)
    return PlaceIndex(xy.astype(np.float32), z, mean.astype(np.float32), std.astype(np.float32),
                      chans.astype(np.int64), c, scale)


@dataclass(frozen=True)
class QueryDescriptor:
    """A query's descriptor, z-scored and scaled like the places' (:class:`PlaceIndex`).

    Attributes
    ----------
    mag : (C, R, H+1) float32 z-scored harmonic magnitudes
    coef : (C, R, H) complex64 harmonics 1..H, zero beyond ``rings``
    rings : int, how many rings (from the centre) the query observed enough of
    """

    mag: np.ndarray
    coef: np.ndarray
    rings: int


def query_descriptor(q: F.QueryPyramid, places: PlaceIndex, specs, *, radius_m: float,
                     min_coverage: float) -> QueryDescriptor:
    """A query's ring descriptor over its observed pixels only, and how many rings (from the
    centre) it observed at least ``min_coverage`` of."""
    from .descriptors import _query_coefficients

    _, rings, nh = places.mean.shape
    coef, cover = _query_coefficients(q, radius_m, rings, nh - 1)
    ok = cover >= min_coverage
    n_ok = int(np.argmin(ok)) if not ok.all() else rings
    a = coef[places.channels]
    w = places.scale
    mag = ((np.abs(a) - places.mean) / places.std * w).astype(np.float32)
    c = (a[..., 1:] / places.std[..., 1:] * w[..., 1:]).astype(np.complex64)
    c[:, n_ok:] = 0
    return QueryDescriptor(mag, c, n_ok)


def heading_indices(profiles: np.ndarray, modes: int, spread: int) -> np.ndarray:
    """(P, modes * (2 spread + 1)) lattice heading indices to test per place: the ``modes`` best
    circular local maxima of each profile (:meth:`PlaceIndex.heading_profiles` on an even
    lattice of headings) and ``spread`` lattice steps either side of each. A profile with fewer
    maxima repeats its best; repeated indices are harmless (they score the same)."""
    p = np.asarray(profiles)
    n_y = p.shape[1]
    is_max = (p >= np.roll(p, 1, 1)) & (p >= np.roll(p, -1, 1))
    ranked = np.argsort(-np.where(is_max, p, -np.inf), axis=1, kind="stable")[:, :modes]
    n_max = is_max.sum(1, keepdims=True)
    ranked = np.where(np.arange(modes)[None] < n_max, ranked, ranked[:, :1])
    steps = np.arange(-spread, spread + 1)
    return ((ranked[:, :, None] + steps[None, None]) % n_y).reshape(len(p), -1)


def local_matched_filter(templates: np.ndarray, coarse: np.ndarray, corners, span: int,
                         headings: np.ndarray | None = None, run: int = 1) -> np.ndarray:
    """Matched-filter scores of ``templates`` (R, K, S, S) on ``span x span`` offsets of the whitened
    coarse canvas (K, H, W) from each top-left corner ``(r, c)`` in ``corners`` -> (P, R, span, span);
    with ``headings`` (P, m) only those templates per corner -> (P, m, span, span). Each corner's
    headings come in runs of ``run`` consecutive template indices (circularly, as
    :func:`heading_indices` gives them, ``run = 2 spread + 1``), and each run is one product."""
    from numpy.lib.stride_tricks import as_strided, sliding_window_view

    from ..ncc import live_channels, support_box

    # channels the query did not observe have all-zero templates: leaving them out is exact
    live = live_channels(templates)
    live = live if len(live) else np.array([0])
    t = templates[:, live]
    r_n, k_n, s, _ = t.shape
    o = span * span
    heads = np.broadcast_to(np.arange(r_n), (len(corners), r_n)) if headings is None else np.asarray(headings)
    if run < 1 or heads.shape[1] % run:
        raise ValueError(f"run must be >= 1 and divide the {heads.shape[1]} headings per corner, got {run}")
    out = np.empty((len(corners), heads.shape[1], o), np.float32)
    if not len(corners):
        return out.reshape(0, heads.shape[1], span, span)
    r0, c0 = np.asarray(corners, np.intp).reshape(-1, 2).T
    # runs: each place's patch is gathered once per run, not once per heading, and a run's
    # headings are the columns of one product (P_run, L) x (L, run span^2). Each channel takes
    # only the box its templates cover (plus the offsets): the marking channels' disc is often a
    # quarter of the template, and every template has a zero rim. The shifted templates sit in a
    # bank extended by run - 1 headings past the last (circularly), so that every run is a slice
    runs = heads.reshape(len(heads), -1, run)
    start = runs[:, :, 0]
    if not (runs == (start[..., None] + np.arange(run)) % r_n).all():
        raise ValueError("headings must come in runs of consecutive template indices (mod the templates)")
    boxes = [support_box(np.any(t[:, c] != 0, axis=0)) or (slice(0, s), slice(0, s)) for c in range(k_n)]
    sizes = [(b[0].stop - b[0].start + span - 1, b[1].stop - b[1].start + span - 1) for b in boxes]
    ends = np.cumsum([h * w_ for h, w_ in sizes])
    length = int(ends[-1])
    rows = np.empty((len(corners), length), np.float32)  # each place's cropped channels, side by side
    # the places' windows cut in canvas order (windows of nearby rows share memory pages: ~20 %
    # less time from a cold canvas); ``at``: each place's row of ``rows``
    by_pos = np.lexsort((c0, r0))
    at = np.empty_like(by_pos)
    at[by_pos] = np.arange(len(by_pos))
    need = np.unique((start[..., None] + np.arange(run)).ravel())
    bank = np.zeros((r_n + run - 1, o, length), np.float32)
    for c, (box, (ph, pw), end) in enumerate(zip(boxes, sizes, ends)):
        br, bc = box[0].start, box[1].start
        win = sliding_window_view(coarse[live[c]], (ph, pw))
        cut = win[r0[by_pos] + br, c0[by_pos] + bc]
        rows[:, end - ph * pw:end] = np.asarray(cut, np.float32).reshape(len(corners), -1)
        part = bank[:, :, end - ph * pw:end]
        st = part.strides
        # element (h, a, b, i, j) is pixel (a + i, b + j) of offset a span + b's block: every
        # offset in one write
        view = as_strided(part, shape=(len(bank), span, span, ph - span + 1, pw - span + 1),
                          strides=(st[0], span * st[1] + pw * st[2], st[1] + st[2], pw * st[2], st[2]),
                          writeable=True)
        view[need] = t[need % r_n, c, box[0], box[1]][:, None, None]  # every heading in one write
    # the runs grouped by first heading in one sort (places ascending within a group)
    by_run = out.reshape(len(corners), -1, run, o)
    order = np.argsort(start.ravel(), kind="stable")
    firsts, counts = np.unique(start.ravel()[order], return_counts=True)
    for h0, lo, n in zip(firsts.tolist(), (np.cumsum(counts) - counts).tolist(), counts.tolist()):
        p, g = np.divmod(order[lo:lo + n], start.shape[1])
        new = np.r_[True, p[1:] != p[:-1]]  # both modes of a place may be one
        once, again = p[new], np.cumsum(new) - 1
        scores = (rows[at[once]] @ bank[h0:h0 + run].reshape(run * o, -1).T).reshape(len(once), run, o)
        by_run[p, g] = scores[again] if len(once) < n else scores
    return out.reshape(len(corners), heads.shape[1], span, span)
