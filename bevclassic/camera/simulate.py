"""Simulated surround cameras over a synthetic town (:func:`bevclassic.synth.make_town`).

Each pixel's ray is cast from the camera into the town: first through the
obstacle heightfield (buildings, parked cars, poles: ``town.obstacle_height``),
then onto the ground heightfield (``town.ground_height``, relative to the ground
under the vehicle, so the ego frame's z = 0 is the local ground, as for the
simulated lidar). The ground is coloured from the town's classes (asphalt, car
parks, sidewalks, verges) with a fine world-fixed texture, and ``town.paint`` in
white or yellow. Context:

* night: ambient light ~10 %, headlight cone in front, street-light pools, sensor
  noise (and JPEG later amplifies it);
* rain: lower contrast (haze towards grey), darker wet asphalt, blurred optics and
  bright glare blobs (reflections of lights on the wet road).

:func:`nuscenes_rig` places six pinhole cameras where nuScenes has them (real
mounting positions, yaw and focal lengths of the keyframe in ``../shared/data``),
scaled to a smaller image by default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..geometry import Pose2D
from .rig import Camera

__all__ = ["SimCameraConfig", "CameraShot", "nuscenes_rig", "render_camera", "simulate_cameras",
           "write_camera_files"]

# name, (x, y, z) metres, yaw deg, focal length px at 1600 x 900 (nuScenes keyframe)
_NUSCENES_MOUNTS = (
    ("CAM_FRONT", (1.70, 0.02, 1.51), 0.3, 1266.4),
    ("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -56.4, 1260.8),
    ("CAM_BACK_RIGHT", (1.02, -0.48, 1.56), -110.8, 1259.5),
    ("CAM_BACK", (0.03, 0.00, 1.58), 179.9, 809.2),
    ("CAM_BACK_LEFT", (1.04, 0.49, 1.59), 108.6, 1256.7),
    ("CAM_FRONT_LEFT", (1.52, 0.50, 1.51), 55.2, 1272.6),
)


@dataclass(frozen=True)
class SimCameraConfig:
    """Options of the camera simulator.

    Attributes
    ----------
    image_scale : image size as a fraction of nuScenes' 1600 x 900.
    max_range_m : ground beyond this horizontal distance is drawn as haze.
    march_step_m : step of the obstacle ray march.
    obstacle_range_m : obstacles are ray-marched up to this distance.
    texture_m : size of one texel of the world-fixed asphalt/concrete texture.
    yellow_fraction : share of the town's divider paint drawn yellow (by 40 m block).
    night_ambient, night_noise : night light level and sensor noise (std, 0-1 scale).
    rain_haze, rain_wet_darken, rain_blur_px, rain_glare : rain model.
    day_noise : sensor noise by day.
    jpeg_quality : used by :func:`write_camera_files`.
    """

    image_scale: float = 0.4
    max_range_m: float = 80.0
    march_step_m: float = 0.5
    obstacle_range_m: float = 45.0
    texture_m: float = 0.05
    yellow_fraction: float = 0.35
    night_ambient: float = 0.10
    night_noise: float = 0.035
    rain_haze: float = 0.45
    rain_wet_darken: float = 0.8
    rain_blur_px: float = 1.2
    rain_glare: int = 6
    day_noise: float = 0.01
    jpeg_quality: int = 90


@dataclass(frozen=True, eq=False)
class CameraShot:
    """One simulated image with its calibration (what ``write_dataset`` stores).

    Attributes
    ----------
    name : str
    image : (H, W, 3) uint8 RGB
    K : (3, 3) float
    T_ego_cam : (4, 4) float
    """

    name: str
    image: np.ndarray
    K: np.ndarray
    T_ego_cam: np.ndarray


def _T_ego_cam(position, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """Camera (x right, y down, z forward) -> ego, optical axis at ``yaw`` (+ = left)."""
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    fwd = np.array([math.cos(y) * math.cos(p), math.sin(y) * math.cos(p), -math.sin(p)])
    left = np.array([-math.sin(y), math.cos(y), 0.0])
    right = -left
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, fwd, position
    return T


def nuscenes_rig(*, scale: float = 0.4) -> list[Camera]:
    """Six cameras mounted like nuScenes', images ``scale`` x 1600 x 900."""
    w, h = int(round(1600 * scale)), int(round(900 * scale))
    cams = []
    for name, pos, yaw, f in _NUSCENES_MOUNTS:
        fs = f * scale
        K = np.array([[fs, 0.0, (w - 1) / 2], [0.0, fs, (h - 1) / 2], [0.0, 0.0, 1.0]])
        cams.append(Camera(name, K, _T_ego_cam(np.array(pos, float), yaw), (w, h)))
    return cams


# --- town appearance (cached per town) -------------------------------------------------
_CACHE: dict = {}


def _appearance(town, config: SimCameraConfig):
    # the town itself, not its id(): a town freed after its cameras were rendered gives its id to the next,
    # whose cameras would then be drawn from the old town's appearance (another size: an IndexError at best)
    hit = _CACHE.get("town")
    if hit is not None and hit[0] is town and hit[1] == config.yellow_fraction:
        return hit[2]
    import cv2

    rng = np.random.default_rng(int(getattr(town, "seed", 0)) + 7)
    cls = town.map.classes
    H, W = town.frame.shape
    res = town.frame.resolution

    def layer(name):
        return town.map.layers[cls.index(name)] if name in cls else np.zeros((H, W), bool)

    # low-frequency variation so no two stretches of road look identical
    lo = cv2.resize(rng.normal(0, 1, (H // 40 + 2, W // 40 + 2)).astype(np.float32), (W, H),
                    interpolation=cv2.INTER_CUBIC)
    albedo = np.empty((H, W, 3), np.float32)
    albedo[:] = (0.30, 0.40, 0.20)  # verge: grass
    albedo += lo[..., None] * np.float32(0.03)
    walk = layer("walkway")
    albedo[walk] = (0.62, 0.60, 0.56)
    park = layer("carpark_area")
    albedo[park] = (0.40, 0.40, 0.41)
    road = layer("drivable_area")
    asphalt = 0.33 + 0.025 * lo
    albedo[road] = np.stack([asphalt, asphalt, asphalt * 1.03], -1)[road]
    paint = np.asarray(town.paint, bool)
    # yellow centre lines in some blocks of the town
    blocks = rng.random((H // 80 + 1, W // 80 + 1)) < config.yellow_fraction
    yellow = paint & layer("divider") & np.kron(blocks, np.ones((80, 80), bool))[:H, :W]
    albedo[paint] = (0.86, 0.86, 0.84)
    albedo[yellow] = (0.85, 0.68, 0.12)
    tex = rng.normal(0, 1, (256, 256)).astype(np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 0.8)
    tex /= tex.std() + 1e-6
    veh = rng.uniform(0.15, 0.9, (H // 8 + 1, W // 8 + 1, 3)).astype(np.float32)
    app = {"albedo": albedo, "tex": tex, "veh": veh,
           "ground": np.asarray(town.ground_height, np.float32),
           "obst": np.asarray(town.obstacle_height, np.float32)}
    # absolute obstacle tops for the camera's ray march (-inf = no obstacle)
    app["top_abs"] = np.where(app["obst"] > 0, app["ground"] + app["obst"], -np.inf).reshape(-1)
    # metres from each pixel centre to the nearest obstacle pixel centre (lets the march skip)
    free = cv2.distanceTransform((app["obst"] <= 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    app["free_m"] = (free.astype(np.float64) * res).reshape(-1)
    _CACHE["town"] = (town, config.yellow_fraction, app)
    return app


def _remap_points(img: np.ndarray, mx: np.ndarray, my: np.ndarray, *, interpolation: int,
                  border: int, fill: float = 0.0) -> np.ndarray:
    """cv2.remap at N scattered points (maps laid out in rows: remap limits each side to 32767)."""
    import cv2

    n = len(mx)
    cols = 1024
    rows = max(1, -(-n // cols))
    pad = rows * cols - n
    mx2 = np.concatenate([mx.astype(np.float32), np.full(pad, -10, np.float32)]).reshape(rows, cols)
    my2 = np.concatenate([my.astype(np.float32), np.full(pad, -10, np.float32)]).reshape(rows, cols)
    out = cv2.remap(img, mx2, my2, interpolation, borderMode=border, borderValue=fill)
    return out.reshape(rows * cols, *img.shape[2:])[:n]


def _ray_table(camera: Camera):
    """Pose-independent rays of every pixel of ``camera`` in the ego frame (cached).

    Returns (d_ego (n, 3) unit, slope (n,) height change per horizontal metre,
    ux, uy (n,) unit horizontal direction), n = width * height, row-major.
    """
    key = (camera.K.tobytes(), camera.T_ego_cam.tobytes(), camera.size)
    hit = _RAYS.get(key)
    if hit is not None:
        return hit
    w, h = camera.size
    vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    rays_cam = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3) @ np.linalg.inv(camera.K).T
    d_ego = rays_cam @ camera.T_ego_cam[:3, :3].T
    d_ego /= np.linalg.norm(d_ego, axis=1, keepdims=True)
    dh = np.maximum(np.hypot(d_ego[:, 0], d_ego[:, 1]), 1e-9)
    table = (d_ego, d_ego[:, 2] / dh, d_ego[:, 0] / dh, d_ego[:, 1] / dh)
    if len(_RAYS) >= 12:
        _RAYS.pop(next(iter(_RAYS)))
    _RAYS[key] = table
    return table


_RAYS: dict = {}


class _TownLookup:
    """Point lookups in the town canvases (the camera simulator's inner loop), the points given as
    separate x and y arrays."""

    def __init__(self, frame):
        self.frame = frame

    def uv(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV pixel coordinates (float32 u, v) of world points, for ``cv2.remap``."""
        cv = self.frame.to_cv(np.stack([x, y], -1))
        return cv[..., 0].astype(np.float32), cv[..., 1].astype(np.float32)

    def linear(self, img: np.ndarray, x: np.ndarray, y: np.ndarray, fill: float = 0.0) -> np.ndarray:
        import cv2

        u, v = self.uv(x, y)
        return _remap_points(img, u, v, interpolation=cv2.INTER_LINEAR, border=cv2.BORDER_CONSTANT, fill=fill)

    def flat_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flat index, inside) of the pixel holding each world point (nearest lookup; 0 off the canvas)."""
        flat, inside = self.frame.flat_index(np.stack([x, y], -1))
        return np.where(inside, flat, 0), inside


def render_camera(town, pose: Pose2D, camera: Camera, *, night: bool = False, rain: bool = False,
                  rng: np.random.Generator | None = None,
                  config: SimCameraConfig = SimCameraConfig()) -> np.ndarray:
    """Render one camera of a vehicle at ``pose`` in ``town``.

    Returns
    -------
    (H, W, 3) uint8 RGB, ``H, W = camera.size[::-1]``
    """
    import cv2

    rng = rng if rng is not None else np.random.default_rng(0)
    app = _appearance(town, config)
    frame = town.frame
    look = _TownLookup(frame)
    w, h = camera.size
    g0 = float(look.linear(app["ground"], np.array([pose.x]), np.array([pose.y]))[0])
    d_ego, slope, ux_e, uy_e = _ray_table(camera)
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    dwz = d_ego[:, 2]
    ux, uy = c * ux_e - s * uy_e, s * ux_e + c * uy_e
    o = camera.position
    ow = np.array([pose.x + c * o[0] - s * o[1], pose.y + s * o[0] + c * o[1], o[2]])
    n = len(d_ego)
    # ground hit: plane through the local ground, refined twice on the heightfield
    down = slope < -1e-4
    dist = np.full(n, np.inf)
    dist[down] = o[2] / -slope[down]
    for _ in range(2):
        ok = np.flatnonzero(down & (dist < config.max_range_m))
        if len(ok) == 0:
            break
        gz = look.linear(app["ground"], ow[0] + ux[ok] * dist[ok], ow[1] + uy[ok] * dist[ok], fill=g0) - g0
        dist[ok] = np.maximum((o[2] - gz) / -slope[ok], 0.1)
    ground_hit = down & (dist < config.max_range_m)
    # obstacles: march along the ray in steps of march_step_m until it passes under an
    # obstacle top (stored as absolute heights, ground + obstacle, -inf where there is none).
    # Steps that cannot be near an obstacle are skipped: ``free_m`` is each town pixel's
    # distance to the nearest obstacle pixel, so from a sample at free distance D the next
    # floor((D - diag) / step) samples land on obstacle-free pixels (diag covers both
    # samples' offsets from their pixel centres). The samples visited are those of the
    # plain fixed-step march, so the image is the same, only faster.
    top_abs = app["top_abs"]
    obst_flat = app["obst"].reshape(-1)
    free_m = app["free_m"]
    step = config.march_step_m
    n_steps = len(np.arange(step, config.obstacle_range_m, step))
    diag = 1.001 * math.sqrt(2.0) * frame.resolution
    obst_dist = np.full(n, np.inf)
    obst_top = np.zeros(n)
    todo = np.flatnonzero(slope < 0.3)
    k = np.ones(len(todo), np.int64)  # sample number along each ray: distance k * step
    while len(todo):
        sdist = k * step
        live = (k <= n_steps) & (sdist < dist[todo])
        todo, k, sdist = todo[live], k[live], sdist[live]
        if len(todo) == 0:
            break
        idx, inside = look.flat_index(ow[0] + ux[todo] * sdist, ow[1] + uy[todo] * sdist)
        top = np.where(inside, top_abs[idx], -np.inf)
        hit = o[2] + slope[todo] * sdist + g0 <= top
        if np.any(hit):
            obst_dist[todo[hit]] = sdist[hit]
            obst_top[todo[hit]] = obst_flat[idx[hit]]
        # a ray that left the town meets nothing more
        skip = np.where(inside, np.floor((free_m[idx] - diag) / step), n_steps + 1)
        keep = ~hit
        todo, k = todo[keep], k[keep] + np.maximum(skip[keep], 1).astype(np.int64)
    is_obst = np.isfinite(obst_dist)
    rgb = np.empty((n, 3), np.float32)
    # sky / far haze: brighter towards the zenith
    rgb[:] = np.clip(0.75 + 0.2 * dwz[:, None], 0, 1) * np.array([0.80, 0.87, 1.0], np.float32)
    g = ground_hit & ~is_obst
    if np.any(g):
        hx = ow[0] + ux[g] * dist[g]
        hy = ow[1] + uy[g] * dist[g]
        col = look.linear(app["albedo"], hx, hy)
        t = app["tex"]
        noise = _remap_points(t, (hx / config.texture_m) % t.shape[1], (hy / config.texture_m) % t.shape[0],
                              interpolation=cv2.INTER_LINEAR, border=cv2.BORDER_WRAP)
        col = col * (1.0 + 0.06 * noise[:, None])
        # distance haze
        fog = np.clip(dist[g] / config.max_range_m, 0, 1)[:, None] ** 2 * 0.5
        rgb[g] = col * (1 - fog) + fog * np.array([0.75, 0.8, 0.9], np.float32)
    if np.any(is_obst):
        hx = ow[0] + ux[is_obst] * obst_dist[is_obst]
        hy = ow[1] + uy[is_obst] * obst_dist[is_obst]
        tall = obst_top[is_obst] > 3.0
        rc = frame.rowcol(np.column_stack([hx, hy])) // 8
        veh = app["veh"]
        rc[:, 0] = rc[:, 0].clip(0, veh.shape[0] - 1)
        rc[:, 1] = rc[:, 1].clip(0, veh.shape[1] - 1)
        col = np.where(tall[:, None], np.array([0.72, 0.66, 0.58], np.float32), veh[rc[:, 0], rc[:, 1]])
        shade = 0.75 + 0.25 * np.abs(np.sin(np.arctan2(uy[is_obst], ux[is_obst]) * 2.0))
        rgb[is_obst] = col * shade[:, None]
    img = rgb.reshape(h, w, 3)
    if night:
        light = np.full((h, w), config.night_ambient, np.float32)
        d = np.where(g, dist, np.where(is_obst, obst_dist, np.inf)).reshape(h, w)
        fwd = abs(math.degrees(camera.yaw)) < 40
        if fwd:
            light += 1.4 * np.exp(-np.nan_to_num(d, posinf=1e3) / 12.0)
        # street-light pools every ~30 m (world-fixed, so they are consistent between cameras)
        hxw = (ow[0] + ux * np.where(np.isfinite(dist), dist, 0)).reshape(h, w)
        hyw = (ow[1] + uy * np.where(np.isfinite(dist), dist, 0)).reshape(h, w)
        pool = np.exp(-(((hxw % 30.0) - 15.0) ** 2 + ((hyw % 30.0) - 15.0) ** 2) / 30.0)
        light += 0.5 * pool * np.isfinite(d)
        sky = ~(g | is_obst).reshape(h, w)
        img = img * light[..., None]
        img[sky] = 0.03
        img = img + rng.normal(0, config.night_noise, img.shape).astype(np.float32)
    if rain:
        wet = g.reshape(h, w) & (img.mean(-1) < 0.5)
        img = np.where(wet[..., None], img * config.rain_wet_darken, img)
        img = img * (1 - config.rain_haze) + config.rain_haze * 0.55
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), config.rain_blur_px)
        for _ in range(config.rain_glare):
            cx, cy = rng.uniform(0, w), rng.uniform(0.45 * h, h)
            rr = rng.uniform(0.03, 0.12) * w
            yy, xx = np.ogrid[:h, :w]
            img = img + 0.35 * np.exp(-((xx - cx) ** 2 / (0.3 * rr) ** 2 + (yy - cy) ** 2 / rr ** 2))[..., None]
    img = img + rng.normal(0, config.day_noise, img.shape).astype(np.float32)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def simulate_cameras(town, pose: Pose2D, *, night: bool = False, rain: bool = False,
                     rng: np.random.Generator | None = None, rig: Sequence[Camera] | None = None,
                     config: SimCameraConfig = SimCameraConfig()) -> list[CameraShot]:
    """Render every camera of ``rig`` (default :func:`nuscenes_rig`) at ``pose``.

    This is the hook :func:`bevclassic.synth.write_dataset` calls for
    ``sensors=("camera", ...)``; it stores each shot's image, ``K`` and ``T_ego_cam``.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    cams = list(rig) if rig is not None else nuscenes_rig(scale=config.image_scale)
    return [CameraShot(c.name, render_camera(town, pose, c, night=night, rain=rain, rng=rng, config=config),
                       c.K, c.T_ego_cam) for c in cams]


def write_camera_files(root: str | Path, sample_id: str, shots: Sequence[CameraShot], *,
                       quality: int = 90, ext: str = "jpg") -> list[dict]:
    """Store shots under ``root/sensors/`` and return the sample's ``cameras`` entries.

    Parameters
    ----------
    root : dataset folder
    sample_id : used in the file names ``sensors/<id>_<CAMERA>.<ext>``
    shots : from :func:`simulate_cameras`
    quality : JPEG quality
    ext : "jpg" or "png"

    Returns
    -------
    list of {"name", "image" (relative path), "K" (3x3 list), "T_ego_cam" (4x4 list)},
    exactly the dataset format's ``sensors.cameras``.
    """
    import cv2

    from ..raster import write_image

    root = Path(root)
    (root / "sensors").mkdir(parents=True, exist_ok=True)
    out = []
    for shot in shots:
        rel = f"sensors/{sample_id}_{shot.name}.{ext}"
        bgr = np.ascontiguousarray(np.asarray(shot.image)[..., ::-1])
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == "jpg" else []
        write_image(root / rel, bgr, params)
        out.append({"name": shot.name, "image": rel, "K": np.asarray(shot.K, float).tolist(),
                    "T_ego_cam": np.asarray(shot.T_ego_cam, float).tolist()})
    return out
