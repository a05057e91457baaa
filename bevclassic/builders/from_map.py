"""``from-map``: the paper's ground-truth-segmentation protocol on any vector map.

For every sample (seeded, reproducible per sample via :func:`bevclassic.synth.search_window.sample_rng`):

1. a pose on the drivable area heading along the road (:func:`~.common.sample_road_pose`);
2. the search window by the paper's rule (:func:`bevclassic.synth.search_window.perturbed_window`:
   centre = truth + uniform(-200, 200) m per axis, 500 m x 500 m, snapped to pixels,
   shifted inside the map);
3. the ground-truth BEV query (100 m x 100 m at 0.5 m/px) rendered from the map at the
   pose, then corrupted with :func:`bevclassic.synth.corrupt` at ``level``
   (``clean`` | ``noisy`` | ``hard``); unobserved pixels go to ``query_valid``;
4. optional history frames behind the pose along the road, with odometry drift
   (:func:`bevclassic.synth.odometry_rel_poses`).

Real maps carry no weather: every sample's context is day and dry.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from .._io import atomic_write_text
from ..dataset import DatasetWriter, HistoryFrame, Sample
from ..errors import InputError
from ..geometry import QUERY_M, EgoFrame
from ..raster import CLASSES, check_raster_size, positive_finite
from ..synth.search_window import perturbed_window, sample_rng
from ..vector.model import VectorMap
from .common import BuildSummary, MapStore, RoadSampler, poses_back_along, sample_road_pose, store_frame

__all__ = ["build_from_map", "check_cell_m", "MAX_FRAMES"]

_POSE, _CORRUPT, _HISTORY = 0, 1, 2
#: the most frames a sample has: history frames ``step_m`` apart (5 m: 100 reach 500 m, a search window's edge);
#: without a bound ``frames=1000000`` wrote PNGs until the disk or the memory ran out
MAX_FRAMES = 100


def check_cell_m(cell_m, resolution: float, map_mode: str = "auto", *, key: str = "cell_m") -> None:
    """Refuse a whole-map cell edge that cannot tile a shared map on its pixels (an
    :class:`~bevclassic.errors.InputError` naming ``key``); None (windows) passes."""
    if cell_m is None:
        return
    edge = positive_finite(cell_m, what="the cell edge (metres)", key=key)
    n_px = edge / positive_finite(resolution, what="resolution")
    if abs(n_px - round(n_px)) > 1e-9:
        raise InputError(f"{cell_m:g} m is not a whole number of {resolution:g} m pixels", key=key)
    if map_mode == "per-sample":
        raise InputError("cells over the whole map need one shared map, not map mode per-sample", key=key)


def build_from_map(vmap: VectorMap, out, *, samples: int, level: str = "clean", seed: int = 0,
                   resolution: float = 0.5, window_m: float = 500.0, max_offset_m: float = 200.0,
                   query_m: float = QUERY_M, frames: int = 1, step_m: float = 5.0, map_mode: str = "auto",
                   name: str | None = None, cell_m: float | None = None, overwrite: bool = False,
                   progress: Callable[[int], None] | None = None) -> BuildSummary:
    """Write a format-v1 dataset of ground-truth queries on a real vector map.

    Parameters
    ----------
    vmap : the map (any reader's output).
    out : dataset folder.
    samples : number of samples (>= 1).
    level : corruption level of the queries, {"clean", "noisy", "hard"}.
    seed : dataset seed.
    resolution, window_m, max_offset_m, query_m : the paper's protocol (0.5 m/px, 500 m
        window, +-200 m offset, 100 m query).
    frames : 1 = no history; K > 1 = K - 1 history frames ``step_m`` apart (at most :data:`MAX_FRAMES`).
    map_mode : "auto" | "shared" | "per-sample" (see :class:`~.common.MapStore`).
    name : base name of the map files (default: the map file's stem).
    cell_m : None for the paper's 500 m windows of 10 x 10 cells; metres for whole-map samples
        (no window, the format's ``cell_m``): one shared map, grown to whole cells. The poses, queries and
        history are those of the windowed dataset of the same seed.
    """
    from ..synth import OdometryNoise, corrupt, for_context, odometry_rel_poses

    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples!r}")
    if isinstance(frames, bool) or not isinstance(frames, int) or not 1 <= frames <= MAX_FRAMES:
        raise ValueError(f"frames must be a whole number from 1 to {MAX_FRAMES}, got {frames!r}")
    lv = for_context(level)  # validates the name
    check_cell_m(cell_m, resolution, map_mode)
    # refuse an impossible raster before anything is written (a re-run must not find a torn dataset)
    for size_m, what, layers, peak in ((window_m, "search window", len(CLASSES), 3.0),
                                       (query_m, "BEV query", len(CLASSES) + 1, 8.0)):
        n = int(round(positive_finite(size_m, what=what) / positive_finite(resolution, what="resolution")))
        check_raster_size((n, n), layers, peak, what=f"{size_m:g} m {what} at {resolution:g} m/px",
                          file=vmap.source or None)
    # refuses a map without a drivable area to put a vehicle on, before anything is written
    sampler = RoadSampler(vmap, bounds=store_frame(vmap, resolution, window_m=window_m, cell_m=cell_m).bounds,
                          resolution=resolution)
    out = Path(out)
    name = name or (Path(vmap.source).stem if vmap.source else "map")
    qframe = EgoFrame.square(query_m, resolution)
    cells = dict(grid_cells=10) if cell_m is None else dict(cell_m=cell_m)
    with DatasetWriter(out, classes=CLASSES, overwrite=overwrite, **cells) as w:
        store = MapStore(w, vmap, name=name, resolution=resolution, window_m=window_m, mode=map_mode,
                         cell_m=cell_m)
        record = {
            "generator": "bevclassic.builders.build_from_map", "map": vmap.source, "map_frame": vmap.frame,
            "map_bounds": list(store.bounds), "map_mode": store.mode, "seed": seed, "samples": samples,
            "level": lv.name, "resolution": resolution, "window_m": window_m, "max_offset_m": max_offset_m,
            "query_m": query_m, "frames": frames, "step_m": step_m, "repairs": list(vmap.repairs)}
        if cell_m is not None:
            record["cell_m"] = cell_m
        atomic_write_text(out / "from_map.json", json.dumps(record, indent=2) + "\n")
        for i in range(samples):
            sid = f"{name}_{i:05d}"
            rng = sample_rng(seed, i, stream=_POSE)
            pose = sample_road_pose(sampler, rng)
            if cell_m is None:  # drawn after the pose: a whole-map dataset has the same poses
                window = perturbed_window(pose.xy, rng, map_bounds=store.bounds, window_m=window_m,
                                          max_offset_m=max_offset_m, resolution=resolution)
                map_rel, _ = store.map_for(sid, window)
            else:
                window = None
                map_rel, _ = store.map_for(sid, store.bounds)
            crng = sample_rng(seed, i, stream=_CORRUPT)
            q = corrupt(store.query(pose, qframe), lv, crng)
            qrel, qvrel = w.write_query(sid, q, write_valid=True)
            history = []
            if frames > 1:
                earlier = poses_back_along(pose, frames - 1, step_m, sampler)
                rel = odometry_rel_poses(pose, earlier, sample_rng(seed, i, stream=_HISTORY), OdometryNoise())
                for j, (p, rp) in enumerate(zip(earlier, rel)):
                    hq = corrupt(store.query(p, qframe), lv, crng)
                    hrel, hvrel = w.write_query(f"{sid}_h{j}", hq, write_valid=True)
                    history.append(HistoryFrame(hrel, rp, hvrel))
            w.add_sample(Sample(id=sid, map=map_rel, window=window, pose=pose, query=qrel,
                                query_resolution_m=resolution, history=tuple(history),
                                context={"night": False, "rain": False}, query_valid=qvrel))
            if progress is not None:
                progress(1)
    return BuildSummary(out, samples, store.n_maps, store.mode)

