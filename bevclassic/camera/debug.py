"""Pictures of the camera stage, and the hooks ``bevclassic bev`` calls for camera panels.

:func:`camera_panels` returns named RGB pictures (each camera's IPM, the blended
mosaic, the top-hat response, the camera / lidar / fused BEVs, the camera quality, and one
side-by-side strip); :func:`bev_arguments` and :func:`bev_panels` are the hooks
the lidar engineer's ``bevclassic bev`` command looks up on :mod:`bevclassic.camera`.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from ..raster import BEVRaster
    from ..segmentation.camera import CameraOutput
    from .quality import CameraQuality

__all__ = ["camera_panels", "bev_arguments", "bev_panels"]

UNSEEN = (40, 40, 60)


def _fit(rgb: np.ndarray, size: int) -> np.ndarray:
    import cv2

    h, w = rgb.shape[:2]
    s = size / max(h, w)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_NEAREST
    return cv2.resize(rgb, (max(1, int(round(w * s))), max(1, int(round(h * s)))), interpolation=interp)


def _rgb(img: np.ndarray, valid: np.ndarray) -> np.ndarray:
    out = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    out[~valid] = UNSEEN
    return out


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    img = np.ascontiguousarray(img)
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 0), 1, cv2.LINE_AA)
    return img


def camera_panels(camera: "CameraOutput", *, lidar: "BEVRaster | None" = None,
                  fused: "BEVRaster | None" = None, quality: "CameraQuality | None" = None,
                  size: int = 400) -> dict[str, np.ndarray]:
    """Named RGB pictures of one sample's camera stage.

    Parameters
    ----------
    camera : CameraOutput (from ``CameraSegmenter.run`` or ``FusionSegmenter.run().camera``)
    lidar, fused : BEVRaster, optional; added as panels when given.
    quality : CameraQuality, optional; the fusion's per-pixel camera quality (grey = trust
        0 to 1, ``UNSEEN`` slate = unobserved) as the ``camera_quality`` panel.
    size : longest side of each panel in pixels.

    Returns
    -------
    dict name -> (h, w, 3) uint8 RGB: ``ipm_<CAMERA>`` per camera, ``ipm_blend``,
    ``tophat``, ``camera_bev``, ``lidar_bev``, ``fused_bev``, ``camera_quality`` (when given) and
    ``side_by_side`` (blend | camera | lidar | fused).
    """
    from ..viz import colorize

    ipm = camera.ipm
    out: dict[str, np.ndarray] = {}
    for v in ipm.views:
        out[f"ipm_{v.camera.name}"] = _label(_fit(_rgb(v.rgb, v.valid), size), v.camera.name)
    out["ipm_blend"] = _label(_fit(_rgb(ipm.rgb, ipm.valid), size), "blend")
    th = camera.segmentation.tophat
    scale = max(1e-6, 3.0 * camera.segmentation.threshold)
    th_img = np.repeat((np.clip(th / scale, 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)
    th_img[camera.segmentation.marking] = (255, 60, 60)
    th_img[~camera.segmentation.valid] = UNSEEN
    out["tophat"] = _label(_fit(th_img, size), "top-hat / paint")
    strip = [out["ipm_blend"]]
    for name, b in (("camera_bev", camera.bev), ("lidar_bev", lidar), ("fused_bev", fused)):
        if b is None:
            continue
        out[name] = _label(_fit(colorize(b.layers, b.classes, b.valid), size), name.replace("_bev", ""))
        strip.append(out[name])
    if quality is not None:
        g = (np.clip(quality.quality, 0, 1) * 255).astype(np.uint8)
        q_img = np.repeat(g[..., None], 3, -1)
        q_img[quality.distance <= 0] = UNSEEN
        out["camera_quality"] = _label(_fit(q_img, size), "camera quality")
    h = max(p.shape[0] for p in strip)
    strip = [np.pad(p, ((0, h - p.shape[0]), (2, 2), (0, 0))) for p in strip]
    out["side_by_side"] = np.concatenate(strip, 1)
    return out


def bev_arguments(parser) -> None:
    """Options of the camera section of ``bevclassic bev``."""
    parser.add_argument("--camera-set", action="append", default=[], metavar="KEY=VALUE",
                        help="fusion/camera segmenter option, e.g. --camera-set camera.ipm.max_range_m=30 "
                             "or --camera-set night.camera.divider=3.5,-0.1 (LLR+, LLR-; repeatable)")
    parser.add_argument("--camera-size", type=int, default=400, help="camera panel size in pixels")


def bev_panels(inputs, out, *, lidar=None, args=None) -> list[Path]:
    """Write the camera panels of a sample with cameras; return the files written.

    Runs the ``fusion`` segmenter on ``inputs`` (so the panels show exactly what
    the segmenter would produce: lidar-masked IPM, camera, lidar and fused BEVs).
    ``lidar`` (the command's own LidarBEV) is not needed and only accepted for the
    hook's signature.
    """
    from ..config import parse_overrides
    from ..registry import create
    from ..viz import save_rgb

    overrides = parse_overrides(getattr(args, "camera_set", []) if args is not None else [])
    seg = create("segmenter", "fusion", overrides)
    res = seg.run(inputs)
    pics = camera_panels(res.camera, lidar=res.lidar, fused=res.bev, quality=res.camera_quality,
                         size=getattr(args, "camera_size", 400) if args is not None else 400)
    out = Path(out)
    files = []
    for name, img in pics.items():
        files.append(save_rgb(out / f"camera_{name}.png", img))
    return files
