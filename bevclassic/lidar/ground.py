"""Ground estimation robust to slopes and cambered roads.

Two steps:

1. A coarse RANSAC plane through the points near the vehicle (the road the vehicle
   stands on dominates them), which removes the global tilt of the sweep.
2. A smooth ground height *surface* on a coarse grid (2 m cells by default): in each
   cell a low percentile of the points near the plane, then an iterative robust fit
   (cells far above their smoothed neighbourhood, i.e. lowest points that lie on cars or
   walls, are rejected and refilled by normalized Gaussian convolution), then a
   final pass with the median of the ground returns of each cell. The surface follows
   slopes, crests and road camber a single plane cannot.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import option
from ..geometry import MapFrame, grid_steps

__all__ = ["GroundConfig", "GroundModel", "fit_plane_ransac", "estimate_ground", "smoothed", "fit_surface",
           "cell_percentile"]


@dataclass
class GroundConfig:
    """Options of :func:`estimate_ground`."""

    #: radius around the sensor of the points the coarse plane is fitted to, metres
    plane_radius_m: float = 25.0
    #: RANSAC inlier distance, metres
    plane_distance_m: float = 0.15
    plane_iterations: int = option(150, ge=1)
    #: cell size of the ground height surface, metres
    cell_m: float = 2.0
    #: half-size of the square the surface covers, metres
    extent_m: float = option(75.0, gt=0)
    #: points farther than this from the coarse plane never seed the surface, metres
    band_m: float = 2.5
    #: percentile of the near-plane points that estimates the ground in each cell
    low_percentile: float = 15.0
    #: a cell more than this above its smoothed neighbourhood is not ground, metres
    reject_m: float = 0.25
    #: Gaussian smoothing of the surface, in cells (bounded: 1e9 asked for a 119 GiB kernel)
    smooth_cells: float = option(1.0, ge=0, le=64)
    #: points within this of the surface are ground returns, metres
    ground_tol_m: float = 0.2
    #: ground rises at most this much per metre away from the vehicle (a cell's candidate may
    #: lie up to ``reject_m`` above that bound without raising it): cells whose lowest points
    #: lie higher than any ground path from the vehicle could climb are walls or car roofs seen
    #: over an occluder (a block of such cells lifts its own smoothed neighbourhood, so the
    #: ``reject_m`` test alone keeps it); 0 disables
    max_slope: float = 0.15
    #: surface refits (bounded: 10^8 ran on for minutes, each a full smoothing)
    iterations: int = option(3, ge=0, le=50)
    seed: int = 0


def _grid_frame(origin_m: float, cell_m: float, n: int) -> MapFrame:
    """The ground grid as a :class:`~bevclassic.geometry.MapFrame`.

    The frame is laid on the ego plane a quarter turn round: its world x is ego y and
    its world y is minus ego x (:func:`_grid_xy`), so that its rows run along ego x
    (row 0 behind the vehicle) and its columns along ego y, the layout of
    ``GroundModel.height``. Every pixel <-> metre conversion of the ground model goes
    through this frame.
    """
    far = origin_m + n * cell_m
    return MapFrame((origin_m, -far, far, -origin_m), cell_m)


def _grid_xy(xy: np.ndarray) -> np.ndarray:
    """Ego (..., 2) -> the grid frame's world coordinates (ego y, -ego x)."""
    xy = np.asarray(xy, float)
    return np.stack([xy[..., 1], -xy[..., 0]], -1)


def _cell_centres_ego(frame: MapFrame) -> tuple[np.ndarray, np.ndarray]:
    """Ego x and y (each (n, n)) of the centres of the grid cells, ``[row, col]``."""
    n = frame.shape[0]
    rows, cols = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    g = frame.pixel_center(rows, cols)
    return 0.0 - g[..., 1], g[..., 0]  # 0.0 - : no -0.0 at the centre row


def _cells(frame: MapFrame, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(flat index, on the grid) of the grid cell holding each ego point (N, 2)."""
    return frame.flat_index(_grid_xy(xy))


@dataclass(frozen=True, eq=False)
class GroundModel:
    """A ground height surface on a square ego-frame grid.

    Attributes
    ----------
    height : ndarray, (n, n) float32
        Ground z (ego frame) at cell centres; row ``i`` is ego x = ``origin + (i + 0.5) * cell``
        (x increasing with the row), column ``j`` likewise ego y (:attr:`frame`).
    support : ndarray, (n, n) bool
        Cells with own ground returns (the rest is interpolated).
    cell_m : float
    origin_m : float
        Ego x (and y) of the grid's lower edge (``-extent``).
    plane : ndarray, (4,)
        The coarse plane ``a x + b y + c z + d = 0`` with ``c > 0`` and unit normal.
    """

    height: np.ndarray
    support: np.ndarray
    cell_m: float
    origin_m: float
    plane: np.ndarray

    @property
    def frame(self) -> MapFrame:
        """The grid as a MapFrame (see :func:`_grid_frame`)."""
        return _grid_frame(self.origin_m, self.cell_m, self.height.shape[0])

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Ground z at ego points (..., 2), bilinear between cell centres (clamped at the edge)."""
        n = self.height.shape[0]
        uv = self.frame.to_cv(_grid_xy(xy))  # cell centres on whole numbers
        fx = np.clip(uv[..., 1], 0, n - 1.000001)
        fy = np.clip(uv[..., 0], 0, n - 1.000001)
        i0 = np.floor(fx).astype(int)
        j0 = np.floor(fy).astype(int)
        ax = fx - i0
        ay = fy - j0
        h = self.height
        return ((1 - ax) * (1 - ay) * h[i0, j0] + ax * (1 - ay) * h[i0 + 1, j0]
                + (1 - ax) * ay * h[i0, j0 + 1] + ax * ay * h[i0 + 1, j0 + 1])

    def height_above(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) height of each point (N, 3) above the ground surface, metres."""
        return xyz[:, 2] - self.height_at(xyz[:, :2])


def fit_plane_ransac(xyz: np.ndarray, *, distance: float, iterations: int, rng: np.random.Generator,
                     max_tilt_deg: float = 20.0) -> np.ndarray:
    """RANSAC plane ``(a, b, c, d)`` (unit normal, ``c > 0``) among near-horizontal planes.

    Only planes tilted less than ``max_tilt_deg`` are hypotheses, so a building wall
    can never win. The winner is refined by least squares on its inliers.
    """
    n = len(xyz)
    if n < 3:
        raise ValueError("at least 3 points are needed to fit a plane")
    idx = rng.integers(0, n, size=(iterations, 3))
    p0, p1, p2 = xyz[idx[:, 0]], xyz[idx[:, 1]], xyz[idx[:, 2]]
    normal = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-9
    normal[ok] /= norm[ok, None]
    normal[normal[:, 2] < 0] *= -1
    ok &= normal[:, 2] > np.cos(np.radians(max_tilt_deg))
    if not np.any(ok):
        return np.array([0.0, 0.0, 1.0, -float(np.median(xyz[:, 2]))])
    normal, p0 = normal[ok], p0[ok]
    d = -np.sum(normal * p0, axis=1)
    sample = xyz[rng.choice(n, size=min(n, 4000), replace=False)]
    dist = np.abs(sample @ normal.T + d)  # (M, K)
    best = int(np.argmax((dist < distance).sum(0)))
    plane = np.append(normal[best], d[best])
    inl = np.abs(xyz @ plane[:3] + plane[3]) < distance
    if inl.sum() >= 3:
        # z = a x + b y + c by least squares on the inliers
        A = np.c_[xyz[inl, 0], xyz[inl, 1], np.ones(inl.sum())]
        coef, *_ = np.linalg.lstsq(A, xyz[inl, 2], rcond=None)
        nrm = np.array([-coef[0], -coef[1], 1.0])
        s = np.linalg.norm(nrm)
        plane = np.append(nrm / s, -coef[2] / s)
    return plane


def cell_percentile(cell: np.ndarray, values: np.ndarray, n_cells: int, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell ``q``-th percentile of ``values`` grouped by flat ``cell`` index: the value of 0-based rank
    ``floor(q / 100 * count)`` (at most ``count - 1``), one rank above the nearest rank (``ceil(q / 100 * count) - 1``,
    numpy's ``inverted_cdf``) where ``q * count / 100`` is whole (the median of 1, 2, 3, 4 is 3). Every lidar
    threshold (the ground's 15th, curbs' 10th / 50th / 90th, markings' and materials' medians) is set on it.

    Returns
    -------
    pct : (n_cells,) float64, NaN where a cell is empty
    count : (n_cells,) int64
    """
    out = np.full(n_cells, np.nan)
    count = np.bincount(cell, minlength=n_cells)
    if len(cell) == 0:
        return out, count
    order = np.lexsort((values, cell))
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    have = count > 0
    k = start[have] + np.minimum(count[have] - 1, np.floor(q / 100.0 * count[have]).astype(int))
    out[have] = values[order][k]
    return out, count


def _smooth_fill(values: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """Normalized convolution: weighted Gaussian average, defined wherever any weight reaches."""
    from scipy.ndimage import gaussian_filter

    v = np.where(weight > 0, values, 0.0)
    num = gaussian_filter(v * weight, sigma, mode="nearest")
    den = gaussian_filter(weight.astype(float), sigma, mode="nearest")
    return num / np.maximum(den, 1e-12), den


def _fill_everywhere(values: np.ndarray, have: np.ndarray, sigma: float) -> np.ndarray:
    """Smooth ``values`` where ``have``; fill the rest from ever wider neighbourhoods."""
    out, den = _smooth_fill(values, have.astype(float), sigma)
    s = sigma
    holes = den < 1e-3
    while np.any(holes) and s < values.shape[0]:
        s *= 2
        wide, dwide = _smooth_fill(values, have.astype(float), s)
        out = np.where(holes, wide, out)
        holes = holes & (dwide < 1e-3)
    return out


def _reachable(low_res: np.ndarray, have: np.ndarray, n: int, origin: float, cfg: "GroundConfig",
               origin_xy) -> np.ndarray:
    """Cells whose ground candidate a path of bounded slope from the vehicle can reach.

    ``bound`` is how high the ground may be at each cell: it starts at the candidates of the
    cells near the sensor that lie on the coarse plane and grows outwards, each cell's bound
    being the lowest bound among its 3 x 3 neighbourhood plus ``max_slope * cell_m`` (a
    diagonal step counts as one cell); an accepted cell lower than that pins the bound to its
    own height, so a path follows the real ground, and the bound never climbs faster than the
    slope (a ramp of car bodies cannot lift it onto a wall). A cell is accepted when its
    candidate lies at most ``reject_m`` above the bound. Returns (n, n) bool, True also where
    there is no candidate (and everywhere when no cell near the sensor is on the plane).
    """
    from scipy.ndimage import minimum_filter

    cx, cy = _cell_centres_ego(_grid_frame(origin, cfg.cell_m, n))
    start = np.hypot(cx - origin_xy[0], cy - origin_xy[1]) <= max(4.0, 1.5 * cfg.cell_m)
    # the vehicle stands on the coarse plane: the paths start at cells near it on that plane
    # (not on the roof of a car parked beside it)
    seed = have & start & (np.abs(low_res) <= cfg.reject_m)
    bound = np.full((n, n), np.inf)
    if not np.any(seed):
        return np.ones((n, n), bool)
    bound[seed] = low_res[seed]
    rise = cfg.max_slope * cfg.cell_m
    vals = np.where(have, low_res, np.inf)
    for _ in range(4 * n):
        reach = minimum_filter(bound, size=3, mode="constant", cval=np.inf) + rise
        accept = np.isfinite(reach) & (vals <= reach + cfg.reject_m)
        nb = np.minimum(np.where(accept, np.minimum(vals, reach), reach), bound)
        if np.array_equal(nb, bound):
            break
        bound = nb
    reach = minimum_filter(bound, size=3, mode="constant", cval=np.inf) + rise
    return seed | ~have | (np.isfinite(reach) & (vals <= reach + cfg.reject_m))


def estimate_ground(xyz: np.ndarray, *, config: GroundConfig | None = None,
                    origin_xy: tuple[float, float] = (0.0, 0.0)) -> GroundModel:
    """Fit the ground surface of a sweep (ego frame, z up).

    Parameters
    ----------
    xyz : ndarray, (N, 3)
        Points in the ego frame.
    config : GroundConfig
    origin_xy : (2,)
        Where the sensor is (the centre of the plane-fitting disc).

    Returns
    -------
    GroundModel
    """
    cfg = config or GroundConfig()
    xyz = np.asarray(xyz, np.float64)
    rng = np.random.default_rng(cfg.seed)
    r = np.hypot(xyz[:, 0] - origin_xy[0], xyz[:, 1] - origin_xy[1])
    near = xyz[r < cfg.plane_radius_m]
    if len(near) < 50:
        near = xyz
    # the plane through the lowest half of the near points: ground is below everything else
    low = near[near[:, 2] <= np.percentile(near[:, 2], 60)]
    plane = fit_plane_ransac(low if len(low) >= 3 else near, distance=cfg.plane_distance_m,
                             iterations=cfg.plane_iterations, rng=rng)
    a, b, c, d = plane
    z_plane = -(a * xyz[:, 0] + b * xyz[:, 1] + d) / c
    resid = xyz[:, 2] - z_plane

    origin = -cfg.extent_m
    n = grid_steps(cfg.extent_m, origin, cfg.cell_m, "nearest")
    frame = _grid_frame(origin, cfg.cell_m, n)
    flat, inside = _cells(frame, xyz[:, :2])
    band = inside & (np.abs(resid) < cfg.band_m)
    low_res, count = cell_percentile(flat[band], resid[band], n * n, cfg.low_percentile)
    low_res = low_res.reshape(n, n)
    have = (count.reshape(n, n) >= 2) & np.isfinite(low_res)
    reachable = np.ones((n, n), bool)
    if cfg.max_slope > 0 and np.any(have):
        reachable = _reachable(low_res, have, n, origin, cfg, origin_xy)
        have &= reachable
    if not np.any(have):  # no cell with ground returns (every point beyond extent_m): a flat plane, no support
        height, keep = np.zeros((n, n)), np.zeros((n, n), bool)
    else:
        vals = np.where(have, low_res, 0.0)
        keep = have.copy()
        for _ in range(cfg.iterations):
            surf = _fill_everywhere(vals, keep, cfg.smooth_cells * 2)
            # lowest points far above the neighbourhood lie on cars, walls or vegetation
            keep = have & (low_res - surf < cfg.reject_m)
        surf = _fill_everywhere(vals, keep, cfg.smooth_cells * 2)
        # final pass: median of the ground returns of each cell (less biased than a low percentile)
        gx = flat[inside]
        gres = resid[inside]
        is_ground = np.abs(gres - surf.reshape(-1)[gx]) < cfg.ground_tol_m
        med, gcount = cell_percentile(gx[is_ground], gres[is_ground], n * n, 50.0)
        med = med.reshape(n, n)
        # (cells out of reach stay out: their wall points lie near the surface filled over them)
        support = (gcount.reshape(n, n) >= 3) & np.isfinite(med) & reachable
        height = _fill_everywhere(np.where(support, med, 0.0), support, cfg.smooth_cells) \
            if np.any(support) else surf
        keep = support
    # back from plane residuals to absolute ego z at the cell centres
    cx, cy = _cell_centres_ego(frame)
    z0 = -(a * cx + b * cy + d) / c
    return GroundModel((height + z0).astype(np.float32), keep, float(cfg.cell_m), float(origin), plane)



def smoothed(ground: GroundModel, sigma_m: float) -> GroundModel:
    """The same surface low-passed with a Gaussian of ``sigma_m`` metres.

    Heights above a strongly smoothed surface keep curb steps (a few metres wide) while
    slopes and crests (tens of metres) are removed: the road-level reference of the
    polar march.
    """
    from scipy.ndimage import gaussian_filter

    h = gaussian_filter(ground.height.astype(np.float64), sigma_m / ground.cell_m, mode="nearest")
    return GroundModel(h.astype(np.float32), ground.support, ground.cell_m, ground.origin_m, ground.plane)


def fit_surface(xyz: np.ndarray, *, like: GroundModel, sigma_m: float = 3.0,
                percentile: float = 50.0) -> GroundModel:
    """A smooth surface through ``xyz`` (e.g. the road returns) on the grid of ``like``.

    Per cell the ``percentile`` of z, then normalized Gaussian convolution; cells far
    from any return take ever wider neighbourhoods, so the surface extends smoothly
    (and flat-ish) beyond the points.
    """
    xyz = np.asarray(xyz, np.float64)
    n = like.height.shape[0]
    flat, ok = _cells(like.frame, xyz[:, :2])
    # residuals to ``like`` (a smooth surface): what is extrapolated is the difference, so
    # far from the points the result falls back to ``like``; it must not follow curbs
    res = xyz[ok, 2] - like.height_at(xyz[ok, :2])
    val, cnt = cell_percentile(flat[ok], res, n * n, percentile)
    val = val.reshape(n, n)
    have = (cnt.reshape(n, n) >= 2) & np.isfinite(val)
    if not np.any(have):
        return like
    surf = _fill_everywhere(np.where(have, val, 0.0), have, sigma_m / like.cell_m)
    return GroundModel((like.height + surf).astype(np.float32), have, like.cell_m, like.origin_m, like.plane)
