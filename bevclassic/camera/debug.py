"""Pictures of the camera stage, and the hooks ``bevclassic bev`` calls for camera panels
(drawn with :mod:`bevclassic.viz`'s primitives).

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

__all__ = ["camera_panels", "bev_arguments", "bev_panels", "panel_key"]


def panel_key(name: str, taken) -> str:
    """``ipm_<name>`` as a file-name part: a camera's name comes from the dataset, and ``../../x`` in it wrote
    ``camera_ipm_../../x.png`` outside the output folder (over a file there), two cameras of one name shared a
    picture (the second drawn over the first). Characters other than letters, digits, ``-`` and ``.`` become ``_``;
    a name already ``taken`` gets ``_2``, ``_3`` ..."""
    import re

    stem = "ipm_" + (re.sub(r"[^A-Za-z0-9.-]", "_", str(name)).strip(".") or "camera")
    key, k = stem, 2
    while key in taken:
        key, k = f"{stem}_{k}", k + 1
    return key

def camera_panels(camera: "CameraOutput", *, lidar: "BEVRaster | None" = None,
                  fused: "BEVRaster | None" = None, quality: "CameraQuality | None" = None,
                  size: int = 400) -> dict[str, np.ndarray]:
    """Named RGB pictures of one sample's camera stage.

    Parameters
    ----------
    camera : CameraOutput (from ``CameraSegmenter.run`` or ``FusionSegmenter.run().camera``)
    lidar, fused : BEVRaster, optional; added as panels when given.
    quality : CameraQuality, optional; the fusion's per-pixel camera quality (grey = trust
        0 to 1, :data:`~bevclassic.viz.UNKNOWN_COLOR` slate = unobserved) as the
        ``camera_quality`` panel.
    size : longest side of each panel in pixels.

    Returns
    -------
    dict name -> (h, w, 3) uint8 RGB: ``ipm_<CAMERA>`` per camera (:func:`panel_key`), ``ipm_blend``,
    ``tophat``, ``camera_bev``, ``lidar_bev``, ``fused_bev``, ``camera_quality`` (when given) and
    ``side_by_side`` (blend | camera | lidar | fused).
    """
    from ..viz import UNKNOWN_COLOR, colorize, fit, label, to_rgb8

    def panel(rgb, text):
        return label(fit(rgb, size), text, above=False)

    ipm = camera.ipm
    out: dict[str, np.ndarray] = {}
    for v in ipm.views:
        out[panel_key(v.camera.name, set(out) | {"ipm_blend"})] = panel(to_rgb8(v.rgb, v.valid), v.camera.name)
    out["ipm_blend"] = panel(to_rgb8(ipm.rgb, ipm.valid), "blend")
    th = camera.segmentation.tophat
    scale = max(1e-6, 3.0 * camera.segmentation.threshold)
    th_img = to_rgb8(th / scale)
    th_img[camera.segmentation.marking] = (255, 60, 60)
    th_img[~camera.segmentation.valid] = UNKNOWN_COLOR
    out["tophat"] = panel(th_img, "top-hat / paint")
    strip = [out["ipm_blend"]]
    for name, b in (("camera_bev", camera.bev), ("lidar_bev", lidar), ("fused_bev", fused)):
        if b is None:
            continue
        out[name] = panel(colorize(b.layers, b.classes, b.valid), name.replace("_bev", ""))
        strip.append(out[name])
    if quality is not None:
        q_img = to_rgb8(quality.quality)
        q_img[quality.distance <= 0] = UNKNOWN_COLOR
        out["camera_quality"] = panel(q_img, "camera quality")
    h = max(p.shape[0] for p in strip)
    strip = [np.pad(p, ((0, h - p.shape[0]), (2, 2), (0, 0))) for p in strip]
    out["side_by_side"] = np.concatenate(strip, 1)
    return out


#: camera panel sizes ``--camera-size`` accepts: below this the labels do not fit (0 or a negative size
#: drew 1-pixel panels without a word); above it a panel of 100000 px asked OpenCV for 30 GB
PANEL_SIZE_RANGE = (32, 2048)


def _panel_size(text: str) -> int:
    from ..cli import whole_number

    lo, hi = PANEL_SIZE_RANGE
    return whole_number(text, f"a whole number of pixels in [{lo}, {hi}]", lo=lo, hi=hi)


def bev_arguments(parser) -> None:
    """Options of the camera section of ``bevclassic bev``."""
    parser.add_argument("--camera-set", action="append", default=[], metavar="KEY=VALUE",
                        help="fusion/camera segmenter option, e.g. --camera-set camera.ipm.max_range_m=30 "
                             "or --camera-set night.camera.divider=3.5,-0.1 (LLR+, LLR-; repeatable)")
    parser.add_argument("--camera-size", type=_panel_size, default=400,
                        help=f"camera panel size in pixels (default 400, {PANEL_SIZE_RANGE[0]} to "
                             f"{PANEL_SIZE_RANGE[1]})")


def bev_panels(inputs, out, *, lidar=None, args=None, segmenter=None) -> list[Path]:
    """Write the camera panels of a sample with cameras; return the files written.

    Runs the ``fusion`` segmenter on ``inputs`` (so the panels show exactly what
    the segmenter would produce: lidar-masked IPM, camera, lidar and fused BEVs):
    ``segmenter`` when given (``bevclassic bev`` builds it from ``--camera-set``
    before any work), else one built from ``args.camera_set``. ``lidar`` (the
    command's own LidarBEV) is not needed and only accepted for the hook's signature.
    """
    from ..viz import save_rgb

    seg = segmenter
    if seg is None:
        from ..config import parse_overrides
        from ..registry import create

        given = getattr(args, "camera_set", []) if args is not None else []
        seg = create("segmenter", "fusion", parse_overrides(given))
    res = seg.run(inputs)
    pics = camera_panels(res.camera, lidar=res.lidar, fused=res.bev, quality=res.camera_quality,
                         size=getattr(args, "camera_size", 400) if args is not None else 400)
    out = Path(out)
    files = []
    for name, img in pics.items():
        files.append(save_rgb(out / f"camera_{name}.png", img))
    return files
