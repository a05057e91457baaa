"""Perception corruption of ground-truth BEV queries: ``clean``, ``noisy``, ``hard``.

A ground-truth query rendered from the map (:func:`bevclassic.raster.render_query`)
is what a perfect perception stack would output. :func:`corrupt` turns it into what a
real camera + lidar BEV segmenter outputs, in this order:

1. **Boundary jitter**: every class is warped by one smooth random displacement field
   (Gaussian-smoothed white noise, standard deviation ``jitter_px`` pixels at 25 m,
   growing linearly from 0.4x at the vehicle to 1.6x at 50 m and beyond; smoothness
   ``jitter_scale_px``), so boundaries wobble coherently and worse far away.
2. **Erosion / dilation** of the area classes (drivable_area, walkway, carpark_area):
   each by a random radius in ``[-morph_px, +morph_px]`` pixels (negative = erode).
3. **Dropped markings**: the marking classes (ped_crossing, stop_line, divider) are
   cut into connected pieces no longer than ``marking_piece_m`` and each piece is
   dropped with probability ``marking_drop``. Area components smaller than
   ``small_area_px`` pixels are dropped with probability ``small_area_drop``.
4. **Markings seen only near the vehicle**: marking pixels farther than
   ``marking_range_m`` from the ego origin are cleared (the ground there is still
   observed: the segmenter reports "no marking", as real ones do).
5. **Spurious content**: ``spurious_blobs`` (Poisson mean) false blobs of a random
   area class (ellipses of ``spurious_radius_m``), short false divider dashes, and
   ``erase_blobs`` (Poisson mean) ellipses where everything observed is missed.
6. **Lateral smearing** (``hard``): beyond 15 m, area classes are dilated along the
   ego lateral axis by ``smear_px`` pixels (the far-field spread of camera IPM).
7. **Validity** (unknown, NOT "no road"): outside a disc of ``range_m`` (its radius
   modulated smoothly by +-``range_wobble`` over the bearing); ``occlusion_sectors``
   (count drawn uniformly from the range) angular sectors of
   ``occlusion_sector_deg`` width starting ``occlusion_start_m`` from the ego (a
   vehicle or wall blocking the view); ``occlusion_blobs`` (Poisson mean) ellipses
   of ``occlusion_blob_m`` radius; the ego footprint (4.8 m x 2.0 m). Input pixels
   that were already unknown stay unknown.

The three built-in levels (``LEVELS``):

========================= ========= ================= ==================
parameter                 clean     noisy             hard
========================= ========= ================= ==================
jitter_px (25 m) / scale  0         1.2 / 6           2.5 / 6
morph_px                  0         1                 2
marking_drop              0         0.25              0.45
marking_piece_m           -         8                 8
small_area_px / drop      -         150 / 0.5         300 / 0.7
marking_range_m           inf       28                20
spurious_blobs (mean)     0         3, r 1-3 m        8, r 1.5-5 m
false dashes (mean)       0         2                 6
erase_blobs (mean)        0         1, r 1-3 m        3, r 1.5-5 m
smear_px                  0         0                 4
range_m (wobble)          inf       48 (+-8 %)        38 (+-12 %)
occlusion_sectors         0         0-2, 8-25 deg     1-4, 10-40 deg
occlusion_start_m         -         6-25              4-20
occlusion_blobs (mean)    0         2, r 2-5 m        4, r 3-8 m
ego footprint invalid     no        yes               yes
========================= ========= ================= ==================

Pixel parameters (``jitter_px``, ``jitter_scale_px``, ``morph_px``,
``small_area_px``, ``smear_px``) are defined at 0.5 m/px and scaled to the query's
resolution. Levels are frozen :class:`CorruptionLevel` dataclasses; make your own with
``dataclasses.replace(LEVELS["noisy"], marking_drop=0.5)``, or read one from a JSON file of
fields over a built-in level with :meth:`CorruptionLevel.from_file`. :func:`for_context`
derives the level used at night (markings seen 25 % less far, 10 % more dropped) and
in rain (50 % more spurious blobs, 20 % more jitter, 10 % less range); ``clean`` is
never changed.
"""
from __future__ import annotations

import math
import numbers
import typing
from dataclasses import dataclass, fields, replace

import numpy as np

from ..config import Range, check_options, from_mapping, load_config_json, option, to_mapping
from ..errors import ConfigError
from ..raster import MARKING_CLASSES, BEVRaster

__all__ = ["CorruptionLevel", "LEVELS", "corrupt", "for_context", "AREA_CLASSES", "MARKING_CLASSES"]

AREA_CLASSES = ("drivable_area", "walkway", "carpark_area")

#: the largest morphology / smear radius of a level, pixels at 0.5 m/px (the query is 200 px across)
MAX_KERNEL_PX = 100
#: the largest mean count of shapes (blobs, dashes, occluding sectors) drawn into one query
MAX_SHAPES = 1000.0


class _PositiveOrUnlimited(Range):
    """``> 0``, infinity included (``inf``: unlimited, as the clean level's ranges)."""

    def __contains__(self, v) -> bool:
        return v == math.inf or super().__contains__(v)

    def __str__(self) -> str:
        return "in (0, inf], inf: unlimited"


_UNLIMITED = _PositiveOrUnlimited(0.0, lo_open=True)


def _number_of(v, kind) -> bool:
    """Whether ``v`` is a number of ``kind`` for a [low, high] pair (check_options types plain fields only):
    an int (numpy's too, as a Python int after :meth:`CorruptionLevel.__post_init__`) for ``int``, any real for
    ``float``; a bool is neither."""
    return isinstance(v, numbers.Integral if kind is int else numbers.Real) and not isinstance(v, (bool, np.bool_))


@dataclass(frozen=True)
class CorruptionLevel:
    """Parameters of one corruption level (see the module docstring for their meaning).

    Every number is range-checked on construction (``config.check_options``); a level file is read by
    :meth:`from_file`."""

    name: str
    jitter_px: float = option(0.0, ge=0)
    jitter_scale_px: float = option(6.0, metadata={"range": _UNLIMITED})
    morph_px: int = option(0, ge=0, le=MAX_KERNEL_PX)
    marking_drop: float = option(0.0, ge=0, le=1)
    marking_piece_m: float = option(8.0, metadata={"range": _UNLIMITED})
    small_area_px: int = option(0, ge=0)
    small_area_drop: float = option(0.0, ge=0, le=1)
    marking_range_m: float = option(math.inf, metadata={"range": _UNLIMITED})
    spurious_blobs: float = option(0.0, ge=0, le=MAX_SHAPES)
    spurious_radius_m: tuple[float, float] = option((1.0, 3.0), ge=0)
    false_dashes: float = option(0.0, ge=0, le=MAX_SHAPES)
    erase_blobs: float = option(0.0, ge=0, le=MAX_SHAPES)
    smear_px: int = option(0, ge=0, le=MAX_KERNEL_PX)
    range_m: float = option(math.inf, metadata={"range": _UNLIMITED})
    range_wobble: float = option(0.0, ge=0)
    occlusion_sectors: tuple[int, int] = option((0, 0), ge=0, le=MAX_SHAPES)
    occlusion_sector_deg: tuple[float, float] = option((8.0, 25.0), ge=0)
    occlusion_start_m: tuple[float, float] = option((6.0, 25.0), ge=0)
    occlusion_blobs: float = option(0.0, ge=0, le=MAX_SHAPES)
    occlusion_blob_m: tuple[float, float] = option((2.0, 5.0), ge=0)
    ego_footprint: bool = False

    def __post_init__(self):
        # a numpy number (a level computed with numpy) is stored as the Python number it is (synth.json wrote
        # np.int64(2) as the string "2"): first the [low, high] pairs, which check_options does not type; then
        # check_options: every plain field's type (a "0.5" or "no" is no number or bool, True no number: a level
        # built in Python skips from_mapping's conversion), held as the Python number, and every range (kernels
        # and shape counts bounded: morph_px=100000 was a cv2.error asking 34 GB, a mean of 1e9 blobs ran past any
        # patience)
        where = f"level {self.name!r}" if isinstance(self.name, str) else "level"
        hints = typing.get_type_hints(CorruptionLevel)
        for f in fields(self):
            v, tp = getattr(self, f.name), hints[f.name]
            if typing.get_origin(tp) is tuple:  # a [low, high] pair
                kind = typing.get_args(tp)[0]
                if not (isinstance(v, (tuple, list)) and len(v) == 2 and all(_number_of(x, kind) for x in v)):
                    raise ConfigError(f"{where}.{f.name}: expected a [low, high] pair of "
                                      f"{'whole numbers' if kind is int else 'numbers'}, got {v!r}")
                v = tuple(x.item() if isinstance(x, np.generic) else x for x in v)
                if not v[0] <= v[1]:
                    raise ConfigError(f"{where}.{f.name}: [low, high] needs low <= high, got {list(v)}")
                object.__setattr__(self, f.name, v)  # a list from Python code: hashable as the rest
        check_options(self, where)  # (which holds a plain field's numpy number as the Python one)

    @classmethod
    def from_file(cls, path) -> "CorruptionLevel":
        """A level from a JSON file of its fields over a built-in level, ``"base"`` (default ``noisy``);
        ``name`` defaults to the file's stem. ConfigError naming the file (and the line, or the field)."""
        from pathlib import Path

        path = Path(path)
        d = load_config_json(path)
        if not isinstance(d, dict):
            raise ConfigError(f"{path}: expected a JSON object of CorruptionLevel fields")
        d = dict(d)
        base = d.pop("base", "noisy")
        if not isinstance(base, str) or base not in LEVELS:
            raise ConfigError(f"{path}: key 'base' must be one of {', '.join(LEVELS)}, got {base!r}")
        d.setdefault("name", path.stem)
        return from_mapping(cls, {**to_mapping(LEVELS[base]), **d}, where=str(path))

    @property
    def is_clean(self) -> bool:
        return self == replace(CLEAN, name=self.name)


CLEAN = CorruptionLevel("clean")
NOISY = CorruptionLevel(
    "noisy", jitter_px=1.2, jitter_scale_px=6.0, morph_px=1, marking_drop=0.25, marking_piece_m=8.0,
    small_area_px=150, small_area_drop=0.5, marking_range_m=28.0, spurious_blobs=3.0,
    spurious_radius_m=(1.0, 3.0), false_dashes=2.0, erase_blobs=1.0, smear_px=0, range_m=48.0,
    range_wobble=0.08, occlusion_sectors=(0, 2), occlusion_sector_deg=(8.0, 25.0),
    occlusion_start_m=(6.0, 25.0), occlusion_blobs=2.0, occlusion_blob_m=(2.0, 5.0), ego_footprint=True)
HARD = CorruptionLevel(
    "hard", jitter_px=2.5, jitter_scale_px=6.0, morph_px=2, marking_drop=0.45, marking_piece_m=8.0,
    small_area_px=300, small_area_drop=0.7, marking_range_m=20.0, spurious_blobs=8.0,
    spurious_radius_m=(1.5, 5.0), false_dashes=6.0, erase_blobs=3.0, smear_px=4, range_m=38.0,
    range_wobble=0.12, occlusion_sectors=(1, 4), occlusion_sector_deg=(10.0, 40.0),
    occlusion_start_m=(4.0, 20.0), occlusion_blobs=4.0, occlusion_blob_m=(3.0, 8.0), ego_footprint=True)

#: The built-in levels by name.
LEVELS: dict[str, CorruptionLevel] = {"clean": CLEAN, "noisy": NOISY, "hard": HARD}


def _level(level) -> CorruptionLevel:
    if isinstance(level, CorruptionLevel):
        return level
    try:
        return LEVELS[level]
    except (KeyError, TypeError):
        raise ValueError(f"unknown corruption level {level!r}; choose one of {sorted(LEVELS)} "
                         "or pass a CorruptionLevel") from None


def for_context(level, *, night: bool = False, rain: bool = False) -> CorruptionLevel:
    """The level as perceived at night and/or in rain (``clean`` stays clean)."""
    lv = _level(level)
    if lv.is_clean:
        return lv
    if night:
        lv = replace(lv, name=lv.name + "+night", marking_range_m=lv.marking_range_m * 0.75,
                     marking_drop=min(1.0, lv.marking_drop + 0.10))
    if rain:
        lv = replace(lv, name=lv.name + "+rain", spurious_blobs=min(lv.spurious_blobs * 1.5, MAX_SHAPES),
                     jitter_px=lv.jitter_px * 1.2, range_m=lv.range_m * 0.9)
    return lv


def _ellipse(img, centre_uv, axes_px, angle_deg, value):
    import cv2

    s = 16
    cv2.ellipse(img, (int(round(centre_uv[0] * s - 8)), int(round(centre_uv[1] * s - 8))),
                (max(1, int(round(axes_px[0] * s))), max(1, int(round(axes_px[1] * s)))), float(angle_deg),
                0, 360, value, thickness=-1, lineType=cv2.LINE_8, shift=4)


def corrupt(query: BEVRaster, level, rng: np.random.Generator) -> BEVRaster:
    """Corrupt a ground-truth BEV query as a perception stack would.

    Parameters
    ----------
    query : BEVRaster
        Ground truth, layers (C, H, W) in [0, 1]; class names as in
        :data:`~bevclassic.raster.CLASSES` (other classes are only jittered).
    level : {"clean", "noisy", "hard"} or CorruptionLevel
    rng : numpy.random.Generator

    Returns
    -------
    BEVRaster
        Same frame and classes; layers 0/1 float32, zero where ``valid`` is False.
        ``clean`` returns the input unchanged (binarized at 0.5).
    """
    import cv2

    lv = _level(level)
    C, H, W = query.layers.shape
    res = query.resolution
    layers = (query.layers >= 0.5)
    valid0 = query.valid.copy()
    if lv.is_clean:
        return BEVRaster(layers.astype(np.float32) * valid0[None], query.classes, query.frame, valid0)
    k_px = 0.5 / res  # pixel parameters are defined at 0.5 m/px
    lv = replace(lv, jitter_px=lv.jitter_px * k_px, jitter_scale_px=lv.jitter_scale_px * k_px,
                 morph_px=int(round(lv.morph_px * k_px)), small_area_px=int(round(lv.small_area_px * k_px ** 2)),
                 smear_px=int(round(lv.smear_px * k_px)))
    idx = {c: i for i, c in enumerate(query.classes)}
    ego = query.frame.pixel_centers_ego()  # (H, W, 2) x forward, y left
    dist = np.hypot(ego[..., 0], ego[..., 1])
    bearing = np.arctan2(ego[..., 1], ego[..., 0])
    out = layers.astype(np.uint8)

    # 1. coherent boundary jitter
    if lv.jitter_px > 0:
        k = int(2 * math.ceil(3 * lv.jitter_scale_px) + 1)
        # perception gets worse with range: 0.4x at the vehicle, 1x at 25 m, 1.6x at 50 m
        grow = (0.4 + 1.2 * np.minimum(dist / 50.0, 1.0)).astype(np.float32)
        field = []
        for _ in range(2):
            f = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (k, k), lv.jitter_scale_px)
            f *= lv.jitter_px / max(float(f.std()), 1e-6)
            field.append(f * grow)
        gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        mx, my = gx + field[0], gy + field[1]
        out = np.stack([cv2.remap(out[i], mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                  borderValue=0) for i in range(C)])
        v = cv2.remap(valid0.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=0) > 0
        valid0 = valid0 & v

    # 2. erosion / dilation of the area classes
    if lv.morph_px > 0:
        for name in AREA_CLASSES:
            if name in idx:
                r = int(rng.integers(-lv.morph_px, lv.morph_px + 1))
                if r:
                    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(r) + 1, 2 * abs(r) + 1))
                    op = cv2.dilate if r > 0 else cv2.erode
                    out[idx[name]] = op(out[idx[name]], ker)

    # 3. dropped marking pieces and small area components
    piece = max(1, int(round(lv.marking_piece_m / res)))
    tiles = (np.arange(H)[:, None] // piece) * (W // piece + 1) + (np.arange(W)[None, :] // piece)
    for name in MARKING_CLASSES:
        if name in idx and lv.marking_drop > 0 and out[idx[name]].any():
            n, lab = cv2.connectedComponents(out[idx[name]], connectivity=8)
            key = lab.astype(np.int64) * (tiles.max() + 1) + tiles
            on = lab > 0
            keys, inv = np.unique(key[on], return_inverse=True)
            drop = rng.random(len(keys)) < lv.marking_drop
            m = out[idx[name]]
            m[on] = np.where(drop[inv], 0, 1)
    if lv.small_area_px > 0 and lv.small_area_drop > 0:
        for name in AREA_CLASSES:
            if name in idx and out[idx[name]].any():
                n, lab, stats, _ = cv2.connectedComponentsWithStats(out[idx[name]], connectivity=8)
                small = (stats[:, cv2.CC_STAT_AREA] < lv.small_area_px) & (rng.random(n) < lv.small_area_drop)
                small[0] = False
                out[idx[name]][small[lab]] = 0

    # 5. spurious blobs, false dashes, missed blobs (within the sensor range)
    reach = min(lv.range_m, 0.5 * min(H, W) * res)

    def random_uv(max_r):
        r = max_r * math.sqrt(rng.random())
        a = rng.uniform(-math.pi, math.pi)
        return query.frame.to_pixel(np.array([r * math.cos(a), r * math.sin(a)]))

    areas = [idx[n] for n in AREA_CLASSES if n in idx]
    area_p = np.array([0.5, 0.35, 0.15])[:len(areas)]
    for _ in range(int(rng.poisson(lv.spurious_blobs)) if areas else 0):
        ci = areas[int(rng.choice(len(areas), p=area_p / area_p.sum()))]
        ax = rng.uniform(*lv.spurious_radius_m, size=2) / res
        _ellipse(out[ci], random_uv(reach), ax, rng.uniform(0, 180), 1)
    if "divider" in idx:
        di = idx["divider"]
        for _ in range(int(rng.poisson(lv.false_dashes))):
            c = random_uv(min(reach, lv.marking_range_m))
            a = rng.uniform(0, math.pi)
            half = rng.uniform(1.0, 2.5) / res
            p0 = (c - half * np.array([math.cos(a), math.sin(a)]) - 0.5) * 16
            p1 = (c + half * np.array([math.cos(a), math.sin(a)]) - 0.5) * 16
            cv2.line(out[di], tuple(int(round(v)) for v in p0), tuple(int(round(v)) for v in p1), 1, 1,
                     cv2.LINE_8, 4)
    for _ in range(int(rng.poisson(lv.erase_blobs))):
        m = np.zeros((H, W), np.uint8)
        _ellipse(m, random_uv(reach), rng.uniform(*lv.spurious_radius_m, size=2) / res, rng.uniform(0, 180), 1)
        out[:, m > 0] = 0

    # 6. lateral smearing of the far field
    if lv.smear_px > 0:
        ker = np.ones((1, 2 * lv.smear_px + 1), np.uint8)
        far15 = dist > 15.0
        for ci in areas:
            sm = cv2.dilate(out[ci], ker)
            out[ci][far15] = sm[far15]

    # 4. markings only near the vehicle (after 5: false dashes obey it too)
    far = dist > lv.marking_range_m
    for name in MARKING_CLASSES:
        if name in idx:
            out[idx[name]][far] = 0

    # 7. what was observed at all
    valid = valid0.copy()
    if math.isfinite(lv.range_m):
        phase = rng.uniform(0, 2 * math.pi, 3)
        wob = (np.sin(2 * bearing + phase[0]) + 0.6 * np.sin(3 * bearing + phase[1])
               + 0.4 * np.sin(5 * bearing + phase[2])) / 2.0
        valid &= dist <= lv.range_m * (1.0 + lv.range_wobble * wob)
    lo, hi = lv.occlusion_sectors
    for _ in range(int(rng.integers(lo, hi + 1)) if hi > 0 else 0):
        a0 = rng.uniform(-math.pi, math.pi)
        width = math.radians(rng.uniform(*lv.occlusion_sector_deg))
        start = rng.uniform(*lv.occlusion_start_m)
        d = np.abs((bearing - a0 + math.pi) % (2 * math.pi) - math.pi)
        valid &= ~((d < width / 2) & (dist > start))
    for _ in range(int(rng.poisson(lv.occlusion_blobs))):
        m = np.zeros((H, W), np.uint8)
        _ellipse(m, random_uv(reach), rng.uniform(*lv.occlusion_blob_m, size=2) / res, rng.uniform(0, 180), 1)
        valid &= m == 0
    if lv.ego_footprint:
        valid &= ~((np.abs(ego[..., 0]) < 2.4) & (np.abs(ego[..., 1]) < 1.0))
    out = out.astype(np.float32) * valid[None]
    return BEVRaster(out, query.classes, query.frame, valid)
