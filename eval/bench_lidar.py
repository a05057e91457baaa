"""Benchmark of the lidar front end: simulated sweeps, real Argoverse 2 and nuScenes sweeps.

Writes ``eval/results/lidar.md`` and pictures under ``eval/lidar/``::

    .venv/bin/python eval/bench_lidar.py                 # everything (~15-25 min on one core)
    .venv/bin/python eval/bench_lidar.py --quick         # fewer samples / windows

Measured:

1. Simulated lidar (``bevclassic.lidar.simulate_sweep`` in synthetic towns): per-class
   IoU of the lidar BEV against the ground-truth render at the true pose, inside the
   lidar's validity mask (what the matcher uses) and over the whole 100 m square; dry
   and rain; and localization from the raw simulated sweeps, 1/2/4 accumulated (500 m
   windows by the paper's rule, default retriever/aligner) -> R@1m/2m/5m, heading, for
   each front-end variant of ``SIM_VARIANTS``.
2. Argoverse 2 (2 real sweeps + HD map): drivable IoU of the lidar BEV against the map
   at the ground-truth pose, precision/recall, marking pixels on mapped
   dividers/crossings; localization in several perturbed 500 m windows with 1 and 2
   accumulated sweeps.
3. nuScenes keyframe: drivable IoU against the drivable-area GeoJSON at the GT pose.

Real data are read from ``$BEVCLASSIC_DATA`` (default ``../shared/data``); never copied.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bevclassic.geometry import EgoFrame, MapFrame, Pose2D, angle_diff  # noqa: E402
from bevclassic.grid import SearchGrid  # noqa: E402
from bevclassic.raster import BEVRaster, render_query  # noqa: E402
from bevclassic.viz import colorize, save_rgb  # noqa: E402

DATA = Path(os.environ.get("BEVCLASSIC_DATA", REPO.parent / "shared" / "data"))
AV2 = DATA / "av2-pit-7fab2350"
NUS = DATA / "nuscenes-onenorth-0061"
PIC = REPO / "eval" / "lidar"
FRAME = EgoFrame.square(100.0, 0.5)
EVAL_CLASSES = ("drivable_area", "walkway", "ped_crossing", "stop_line", "divider")
#: front-end variants of the simulated localization rows (label -> LidarBEVConfig options)
SIM_VARIANTS = {"default": {}, "low reference": {"level_reference": "low"},
                "session 2 default": {"markings": {"evidence": "lines"}, "material_labels": False,
                                      "ground": {"max_slope": 0.0}}}
#: front-end variants of the Argoverse 2 rows (label suffix -> LidarBEVConfig options)
AV2_VARIANTS = {"": None, ", wide mask": {"walls_valid": True, "raised_known_m": 20.0},
                ", low reference": {"level_reference": "low"}}
#: the Argoverse 2 map has no walkway, stop-line or carpark layer: the query's are not compared
AV2_MAP_CLASSES = ("drivable_area", "ped_crossing", "divider")


# --------------------------------------------------------------------------------------
def iou(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> tuple[int, int]:
    """(intersection, union) pixel counts, optionally inside ``mask``."""
    if mask is not None:
        pred, gt = pred & mask, gt & mask
    return int((pred & gt).sum()), int((pred | gt).sum())


def overlay(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Yellow = both, red = lidar only, green = map only; unknown cells dimmed."""
    img = np.zeros(pred.shape + (3,), np.uint8)
    img[..., 0] = pred * 220
    img[..., 1] = gt * 200
    img[~valid] = img[~valid] // 3 + 25
    return img


def side_by_side(*imgs: np.ndarray) -> np.ndarray:
    return np.concatenate([np.pad(i, ((2, 2), (2, 2), (0, 0)), constant_values=255) for i in imgs], 1)


def only_classes(bev: BEVRaster, keep) -> BEVRaster:
    """The raster with the layers of classes the map source does not have emptied."""
    layers = bev.layers.copy()
    for i, c in enumerate(bev.classes):
        if c not in keep:
            layers[i] = 0.0
    return BEVRaster(layers, bev.classes, bev.frame, bev.valid)


def localize_query(query: BEVRaster, vmap_window, grid, localizer):
    """Retrieve + align one ready BEV query in one window (no segmenter)."""
    from bevclassic.stages import SensorInput

    class _Given:  # the query is already built: hand it to the localizer as its segmenter
        def segment(self, inputs):
            return query

    localizer.segmenter = _Given()
    return localizer.localize(SensorInput({}, {}), vmap_window, grid)


def _replace_layers(bev: BEVRaster, gt: BEVRaster, classes) -> BEVRaster:
    """``bev`` with the layers of ``classes`` taken from ``gt`` inside ``bev.valid``."""
    layers = bev.layers.copy()
    for i, c in enumerate(bev.classes):
        if c in classes:
            layers[i] = gt.layer(c) * bev.valid
    return BEVRaster(layers, bev.classes, bev.frame, bev.valid)


# --------------------------------------------------------------------------------------
def bench_simulated(n_samples: int, n_loc: int, seeds=(11, 12), rng_seed: int = 0, *, sim_config=None,
                    tag: str = "", conditions=(False, True), diagnostics: bool = False):
    """IoU and localization rows per condition; ``diagnostics`` adds dry localization rows with
    ground-truth layers inside the lidar's validity mask (all classes / markings only)."""
    from bevclassic.lidar import lidar_bev, simulate_sweep
    from bevclassic.localizer import Localizer
    from bevclassic.protocol import perturbed_window
    from bevclassic.synth import make_town
    from bevclassic.synth.poses import sample_drive_pose

    rows = {}
    loc_rows = {}
    pics = {}
    loc = Localizer({})
    for rain in conditions:
        inter = {c: [0, 0] for c in EVAL_CLASSES}
        union = {c: [0, 0] for c in EVAL_CLASSES}
        per_sample = []
        times = []
        errs = []
        diag_errs = {"truth layers in the lidar validity mask": [], "lidar drivable/walkway + true markings": []}
        rng = np.random.default_rng(rng_seed)  # poses and windows: the same for every sensor
        noise = np.random.default_rng(rng_seed + 1000)
        k = 0
        for seed in seeds:
            town = make_town(seed, size_m=1000.0)
            for _ in range(n_samples // len(seeds)):
                pose = sample_drive_pose(town, rng)
                cloud = simulate_sweep(town, pose, rain=rain, rng=noise, config=sim_config)
                t0 = time.process_time()
                bev = lidar_bev(cloud, frame=FRAME).raster
                times.append(time.process_time() - t0)
                gt = render_query(town.map, pose, FRAME)
                v = bev.valid & gt.valid
                for c in EVAL_CLASSES:
                    p, g = bev.layer(c) >= 0.5, gt.layer(c) >= 0.5
                    a, b = iou(p, g, v)
                    inter[c][0] += a
                    union[c][0] += b
                    a, b = iou(p, g, gt.valid)
                    inter[c][1] += a
                    union[c][1] += b
                a, b = iou(bev.layer("drivable_area") >= 0.5, gt.layer("drivable_area") >= 0.5, v)
                per_sample.append(a / max(b, 1))
                if k < 2:
                    pics[f"sim{tag}_{'rain' if rain else 'dry'}_{k}"] = side_by_side(
                        colorize(bev.layers, bev.classes, bev.valid), colorize(gt.layers, gt.classes, gt.valid),
                        overlay(bev.layer("drivable_area") >= 0.5, gt.layer("drivable_area") >= 0.5, bev.valid))
                if k < n_loc:
                    window = perturbed_window(pose.xy, rng, map_bounds=town.map.frame.bounds)
                    crop = town.map.crop(window)
                    grid = SearchGrid(crop.frame.bounds, 10)
                    queries = [(errs, bev)]
                    if diagnostics and not rain:
                        marks = [c for c in bev.classes if c in ("divider", "ped_crossing", "stop_line")]
                        queries += [(diag_errs["truth layers in the lidar validity mask"],
                                     _replace_layers(bev, gt, bev.classes)),
                                    (diag_errs["lidar drivable/walkway + true markings"], _replace_layers(bev, gt, marks))]
                    for out, q in queries:
                        res = localize_query(q.with_classes(crop.classes), crop, grid, loc)
                        if res.ok and res.pose is not None:
                            out.append((res.pose.distance(pose), abs(math.degrees(angle_diff(res.pose.yaw, pose.yaw)))))
                        else:
                            out.append((math.inf, math.inf))
                k += 1
        cond = "rain" if rain else "dry"
        rows[cond] = {c: (inter[c][0] / max(union[c][0], 1), inter[c][1] / max(union[c][1], 1)) for c in EVAL_CLASSES}
        rows[cond]["_n"] = k
        rows[cond]["_ms"] = 1000 * float(np.mean(times))
        rows[cond]["_p10"] = float(np.percentile(per_sample, 10))
        rows[cond]["_median"] = float(np.median(per_sample))
        for label, ee in [(cond, errs)] + [(f"{cond}, diagnostic: {d}", v) for d, v in diag_errs.items() if v]:
            e = np.array(ee) if ee else np.zeros((0, 2))
            loc_rows[label] = {
                "n": len(e),
                **{f"R@{d}m": float(np.mean(e[:, 0] <= d)) if len(e) else float("nan") for d in (1, 2, 5)},
                "R@2m&2deg": float(np.mean((e[:, 0] <= 2) & (e[:, 1] <= 2))) if len(e) else float("nan"),
            }
    return rows, loc_rows, pics


# --------------------------------------------------------------------------------------
def bench_sim_localization(n: int, *, seeds=(11, 12, 13, 14), rng_seed: int = 0, frames=(1, 2, 4),
                           step_m: float = 5.0, conditions=(False, True), variants=None,
                           sim_config=None, diagnostics: bool = True):
    """R@1m/2m/5m of raw simulated sweeps, 1/2/4 accumulated, for each front-end variant.

    Every sample draws a pose, its 500 m window (paper rule) and the ``max(frames) - 1``
    earlier poses along the road (``trajectory_back``, ``step_m`` apart) once; each
    condition simulates its sweeps once, and every (variant, frame count) localizes the
    same poses in the same windows (paired comparison). ``variants``: label -> options of
    :class:`~bevclassic.lidar.LidarBEVConfig`. ``diagnostics`` adds, for the first variant
    in dry conditions, the ground-truth layers inside that BEV's validity mask.
    """
    from bevclassic.config import from_mapping
    from bevclassic.lidar import LidarBEVConfig, accumulate, lidar_bev, simulate_sweep
    from bevclassic.localizer import Localizer
    from bevclassic.protocol import perturbed_window
    from bevclassic.synth import make_town
    from bevclassic.synth.poses import sample_drive_pose, trajectory_back

    variants = variants or {"default": {}}
    cfgs = {k: from_mapping(LidarBEVConfig, v) for k, v in variants.items()}
    first = next(iter(variants))
    loc = Localizer({})
    rng = np.random.default_rng(rng_seed)
    draws = []
    per_town = int(math.ceil(n / len(seeds)))
    for seed in seeds:
        town = make_town(seed, size_m=1000.0)
        for _ in range(per_town):
            if len(draws) >= n:
                break
            pose = sample_drive_pose(town, rng)
            window = perturbed_window(pose.xy, rng, map_bounds=town.map.frame.bounds)
            hist = trajectory_back(town, pose, max(frames) - 1, step_m, rng) if max(frames) > 1 else []
            draws.append((seed, pose, window, hist[::-1]))  # newest first
    towns = {}
    errs = {}  # (condition, label, frames) -> list of (m, deg)
    times = {}
    for rain in conditions:
        cond = "rain" if rain else "dry"
        noise = np.random.default_rng(rng_seed + (2000 if rain else 1000))
        for seed, pose, window, hist in draws:
            town = towns.setdefault(seed, make_town(seed, size_m=1000.0))
            clouds = [(simulate_sweep(town, pose, rain=rain, rng=noise, config=sim_config), Pose2D.identity())]
            clouds += [(simulate_sweep(town, h, rain=rain, rng=noise, config=sim_config), pose.inverse() @ h)
                       for h in hist]
            crop = town.map.crop(window)
            grid = SearchGrid(crop.frame.bounds, 10)
            gt = render_query(town.map, pose, FRAME)
            for label, cfg in cfgs.items():
                for f in frames:
                    cloud = accumulate(clouds[:f]) if f > 1 else clouds[0][0]
                    t0 = time.process_time()
                    bev = lidar_bev(cloud, frame=FRAME, config=cfg).raster
                    times.setdefault((cond, label, f), []).append(time.process_time() - t0)
                    queries = [(label, bev)]
                    if diagnostics and not rain and label == first:
                        queries.append(("diagnostic: truth layers in this validity mask",
                                        _replace_layers(bev, gt, bev.classes)))
                    for name, q in queries:
                        res = localize_query(q.with_classes(crop.classes), crop, grid, loc)
                        e = ((res.pose.distance(pose), abs(math.degrees(angle_diff(res.pose.yaw, pose.yaw))))
                             if res.ok and res.pose is not None else (math.inf, math.inf))
                        errs.setdefault((cond, name, f), []).append(e)
                        if name == label:
                            errs.setdefault((cond, name, f, "valid"), []).append(float(bev.valid.mean()))
    rows = []
    for key, ee in errs.items():
        if len(key) == 4:
            continue
        cond, name, f = key
        e = np.array(ee)
        cov = errs.get((cond, name, f, "valid"))
        rows.append({"condition": cond, "variant": name, "frames": f, "n": len(e),
                     **{f"R@{d}m": float(np.mean(e[:, 0] <= d)) for d in (1, 2, 5)},
                     "R@2m&2deg": float(np.mean((e[:, 0] <= 2) & (e[:, 1] <= 2))),
                     "valid": float(np.mean(cov)) if cov else float("nan"),
                     "ms": 1000 * float(np.mean(times[(cond, name, f)])) if (cond, name, f) in times else float("nan")})
    return rows


# --------------------------------------------------------------------------------------
def _av2_inputs():
    from bevclassic.stages import SensorInput

    poses = json.loads((AV2 / "derived" / "sweep_poses.json").read_text())["sweeps"]
    ts = sorted(poses)
    world = {t: Pose2D(poses[t]["x"], poses[t]["y"], math.radians(poses[t]["yaw_deg"])) for t in ts}

    def inputs(current: str, history: list[str]):
        sensors = {"lidar": f"derived/{current}.npz", "lidar_format": "npz"}
        if history:
            sensors["lidar_history"] = [
                {"lidar": f"derived/{h}.npz", "lidar_format": "npz",
                 "rel_pose": (world[current].inverse() @ world[h]).to_dict()} for h in history]
        return SensorInput(sensors, {}, AV2)

    return ts, world, inputs


def bench_av2(n_windows: int, rng_seed: int = 1, *, bev_options: dict | None = None, tag: str = "",
              pictures: bool = True):
    from bevclassic.localizer import Localizer
    from bevclassic.protocol import perturbed_window
    from bevclassic.registry import create
    from bevclassic.vector.io import read_vector_map
    from bevclassic.vector.rasterize import rasterize, render_vector_query

    import cv2

    vmap = read_vector_map(next((AV2 / "map").glob("log_map_archive_*.json")))
    ts, world, inputs = _av2_inputs()
    seg = create("segmenter", "lidar", {"bev": bev_options} if bev_options else {})
    configs = [(f"sweep {ts[0][-9:]}", ts[0], []), (f"sweep {ts[1][-9:]}", ts[1], []),
               (f"2 sweeps (now {ts[1][-9:]})", ts[1], [ts[0]]), (f"2 sweeps (now {ts[0][-9:]})", ts[0], [ts[1]])]
    rows, loc_rows, pics = [], [], {}
    loc = Localizer({})
    rng = np.random.default_rng(rng_seed)
    for label, cur, hist in configs:
        t0 = time.process_time()
        out = seg.build(inputs(cur, hist))
        ms = 1000 * (time.process_time() - t0)
        bev = out.raster
        pose = world[cur]
        gt = render_vector_query(vmap, pose, FRAME)
        p, g = bev.layer("drivable_area") >= 0.5, gt.layer("drivable_area") >= 0.5
        v = bev.valid & gt.valid
        iv, uv = iou(p, g, v)
        ia, ua = iou(p, g, gt.valid)
        marks = gt.layer("divider") >= 0.5
        cross = gt.layer("ped_crossing") >= 0.5
        near = cv2.dilate((marks | cross).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        found = {c: (bev.layer(c) >= 0.5) for c in ("divider", "ped_crossing", "stop_line")}
        n_mark = int(sum(f.sum() for f in found.values()))
        on_map = int(sum((f & near).sum() for f in found.values()))
        paint = out.markings.paint
        rows.append({
            "config": label + tag, "points": out.n_points, "ms": ms,
            "iou_valid": iv / max(uv, 1), "iou_full": ia / max(ua, 1),
            "precision": int((p & g).sum()) / max(int(p.sum()), 1),
            "recall_valid": int((p & g & v).sum()) / max(int((g & v).sum()), 1),
            "area": float(p.sum() * 0.25), "valid_area": float(bev.valid.sum() * 0.25),
            "mark_px": n_mark, "mark_on_map": on_map,
            "paint_px": int(paint.sum()), "paint_on_map": int((paint & near).sum()),
        })
        if pictures and (not hist or label.endswith(ts[1][-9:] + ")")):
            pics[f"av2_{label.split()[0]}_{cur[-9:]}"] = side_by_side(
                colorize(bev.layers, bev.classes, bev.valid), colorize(gt.layers, gt.classes, gt.valid),
                overlay(p, g, bev.valid))
        # localization: several 500 m windows around perturbed positions, no prior
        errs = []
        for _ in range(n_windows):
            b = (pose.x - 300.0, pose.y - 300.0, pose.x + 300.0, pose.y + 300.0)
            window = perturbed_window(pose.xy, rng, map_bounds=b)
            mr = rasterize(vmap, MapFrame(window, 0.5))
            grid = SearchGrid(mr.frame.bounds, 10)
            res = localize_query(only_classes(bev, AV2_MAP_CLASSES).with_classes(mr.classes), mr, grid, loc)
            if res.ok and res.pose is not None:
                errs.append((res.pose.distance(pose), abs(math.degrees(angle_diff(res.pose.yaw, pose.yaw)))))
            else:
                errs.append((math.inf, math.inf))
        e = np.array(errs).reshape(-1, 2)
        if label == configs[0][0] and n_windows:
            # diagnostics: the map itself, seen through the lidar's validity mask (all its
            # classes; drivable area only, i.e. what the lidar can see without paint)
            for what, keep in (("map at the true pose", AV2_MAP_CLASSES),
                               ("map drivable_area only (no markings) at the true pose", ("drivable_area",))):
                gq = only_classes(BEVRaster(gt.layers, gt.classes, gt.frame, gt.valid & bev.valid), keep)
                rng_d = np.random.default_rng(rng_seed)
                d_err = []
                for _ in range(n_windows):
                    b = (pose.x - 300.0, pose.y - 300.0, pose.x + 300.0, pose.y + 300.0)
                    mr = rasterize(vmap, MapFrame(perturbed_window(pose.xy, rng_d, map_bounds=b), 0.5))
                    res = localize_query(gq.with_classes(mr.classes), mr, SearchGrid(mr.frame.bounds, 10), loc)
                    d_err.append((res.pose.distance(pose), abs(math.degrees(angle_diff(res.pose.yaw, pose.yaw))))
                                 if res.ok and res.pose is not None else (math.inf, math.inf))
                d = np.array(d_err)
                loc_rows.append({"config": f"diagnostic: {what} inside this sweep's validity mask{tag}",
                                 "n": len(d), "median_m": float(np.median(d[:, 0])),
                                 "median_deg": float(np.median(d[:, 1])),
                                 "ok_2m_2deg": int(np.sum((d[:, 0] <= 2) & (d[:, 1] <= 2))),
                                 "R@5m": float(np.mean(d[:, 0] <= 5)),
                                 "valid_m2": float(bev.valid.sum() * 0.25)})
        if not n_windows:
            continue
        loc_rows.append({"config": label + tag, "n": len(e), "median_m": float(np.median(e[:, 0])),
                         "median_deg": float(np.median(e[:, 1])),
                         "ok_2m_2deg": int(np.sum((e[:, 0] <= 2) & (e[:, 1] <= 2))),
                         "R@5m": float(np.mean(e[:, 0] <= 5))})
    return rows, loc_rows, pics


# --------------------------------------------------------------------------------------
def bench_av2_paint():
    """Is lane paint brighter than asphalt in the AV2 intensities?

    For ground returns (lowest 8 cm of each 1 m cell, 3-40 m range) of each sweep, the mean
    raw intensity and the fraction of returns >= 3x their laser's ground median (the
    detector's ``paint_ratio``) by distance to the mapped boundaries of each mark type (3D
    polylines moved into the ego frame with the sweep's full 6-DoF pose). Returns rows and
    a picture: max per-laser normalized ground intensity at 0.2 m/px, bare and with the
    mapped painted boundaries (red), unpainted boundaries (teal) and crossings (green).
    """
    import cv2
    import shapely

    mp = json.loads(next((AV2 / "map").glob("log_map_archive_*.json")).read_text())
    poses = json.loads((AV2 / "derived" / "sweep_poses.json").read_text())["sweeps"]
    bins = (0.0, 0.15, 0.3, 1.0, 3.0)
    rows, pics = [], {}
    for ts, rec in poses.items():
        z = np.load(AV2 / "derived" / f"{ts}.npz")
        T = np.array(rec["city_SE3_egovehicle"], float)
        Tinv = np.linalg.inv(T)
        xyz = z["xyz"].astype(np.float64)
        inten = z["intensity"].astype(np.float64)
        laser = z["laser_number"].astype(int)
        r = np.hypot(xyz[:, 0], xyz[:, 1])
        key = np.floor(xyz[:, 0]).astype(int) * 4096 + np.floor(xyz[:, 1]).astype(int)
        _, inv = np.unique(key, return_inverse=True)
        low = np.full(inv.max() + 1, np.inf)
        np.minimum.at(low, inv, xyz[:, 2])
        g = (xyz[:, 2] - low[inv] < 0.08) & (r > 3) & (r < 40)
        med = np.array([np.median(inten[g & (laser == k)]) if (g & (laser == k)).sum() > 10 else np.nan
                        for k in range(laser.max() + 1)])
        nrm = inten / np.maximum(np.nan_to_num(med[laser], nan=np.inf), 1.0)
        world = shapely.points((xyz[g] @ T[:3, :3].T + T[:3, 3])[:, :2])
        lines: dict[str, list] = {}
        for ls in mp["lane_segments"].values():
            for side in ("left", "right"):
                pts = [(p["x"], p["y"]) for p in ls[f"{side}_lane_boundary"]]
                lines.setdefault(ls[f"{side}_lane_mark_type"], []).append(shapely.LineString(pts))
        for mt in sorted(lines):
            d = shapely.distance(world, shapely.union_all(lines[mt]))
            cells = []
            for a, b in zip(bins[:-1], bins[1:]):
                m = (d >= a) & (d < b)
                cells.append((int(m.sum()), float(inten[g][m].mean()) if m.any() else float("nan"),
                              float((nrm[g][m] >= 3.0).mean()) if m.any() else float("nan")))
            rows.append({"sweep": ts[-9:], "mark": mt, "cells": cells})
        # picture: ego frame, forward up, 0.2 m/px, 40 m square around the vehicle
        res, half = 0.2, 20.0
        n = int(2 * half / res)
        row = ((half - xyz[:, 0]) / res).astype(int)
        col = ((half - xyz[:, 1]) / res).astype(int)
        ok = g & (row >= 0) & (row < n) & (col >= 0) & (col < n)
        img = np.zeros((n, n))
        np.maximum.at(img, (row[ok], col[ok]), nrm[ok])
        bare = cv2.cvtColor(np.clip(img * 60, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2RGB)
        over = bare.copy()

        def draw(pts3, colour):
            e = np.asarray(pts3, float) @ Tinv[:3, :3].T + Tinv[:3, 3]
            rc = np.stack([(half - e[:, 1]) / res, (half - e[:, 0]) / res], 1).round().astype(np.int32)
            cv2.polylines(over, [rc.reshape(-1, 1, 2)], False, colour, 1)

        for ls in mp["lane_segments"].values():
            for side in ("left", "right"):
                painted = ls[f"{side}_lane_mark_type"] != "NONE"
                draw([(p["x"], p["y"], p["z"]) for p in ls[f"{side}_lane_boundary"]],
                     (255, 40, 40) if painted else (0, 90, 90))
        for pc in mp["pedestrian_crossings"].values():
            for edge in ("edge1", "edge2"):
                draw([(p["x"], p["y"], p["z"]) for p in pc[edge]], (40, 255, 40))
        big = lambda im: cv2.resize(im, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)  # noqa: E731
        pics[f"av2_intensity_{ts[-9:]}"] = side_by_side(big(bare), big(over))
    return rows, pics


def bench_nuscenes(bev_options: dict | None = None):
    from bevclassic.registry import create
    from bevclassic.stages import SensorInput
    from bevclassic.vector.io import read_vector_map
    from bevclassic.vector.rasterize import render_vector_query

    calib = json.loads((NUS / "sample" / "calib_pose.json").read_text())
    e2g = np.asarray(calib["ego2global"], float)
    pose = Pose2D.from_matrix(e2g)
    sensors = {"lidar": calib["lidar"]["file"], "lidar_format": "nuscenes_bin",
               "T_ego_lidar": calib["lidar"]["lidar2ego"]}
    seg = create("segmenter", "lidar", {"bev": bev_options} if bev_options else {})
    t0 = time.process_time()
    out = seg.build(SensorInput(sensors, {}, NUS / "sample"))
    ms = 1000 * (time.process_time() - t0)
    bev = out.raster
    vmap = read_vector_map(NUS / "maps" / "onenorth_drivable_area.json", "geojson",
                           default_class="drivable_area")
    gt = render_vector_query(vmap, pose, FRAME)
    p, g = bev.layer("drivable_area") >= 0.5, gt.layer("drivable_area") >= 0.5
    v = bev.valid & gt.valid
    iv, uv = iou(p, g, v)
    ia, ua = iou(p, g, gt.valid)
    row = {"points": out.n_points, "ms": ms, "iou_valid": iv / max(uv, 1), "iou_full": ia / max(ua, 1),
           "precision": int((p & g).sum()) / max(int(p.sum()), 1),
           "recall_valid": int((p & g & v).sum()) / max(int((g & v).sum()), 1),
           "area": float(p.sum() * 0.25), "valid_area": float(bev.valid.sum() * 0.25),
           "pose": (pose.x, pose.y, math.degrees(pose.yaw))}
    pic = side_by_side(colorize(bev.layers, bev.classes, bev.valid), colorize(gt.layers, gt.classes, gt.valid),
                       overlay(p, g, bev.valid))
    return row, {"nuscenes_keyframe": pic}


#: the "Reading the numbers" section (``--notes-only`` rewrites it into an existing table)
NOTES = [
    "The validity mask is deliberately conservative: only cells the polar march can vouch for (road "
    "between returns on the same level, raised ground near its curb, obstacle feet) are valid; long "
    "ambiguous gaps between sparse rings, shadows and ground after unexplained level jumps are unknown. "
    "IoU *valid* is therefore close to the precision of the drivable layer; IoU *full* shows how much of "
    "the 100 m square a single sweep can cover at all. The IoU table is a different pose draw from the "
    "previous table (that one shared its random stream with the localization windows): 0.84 dry here, "
    "0.81 there, same single-sweep code.",
    "Simulated localization misses the R@2m >= 0.8 goal. On 40 paired poses (towns 11-14; the options "
    "were tuned on towns 31-34) the default front end gives R@2m 0.28 / 0.33 / 0.42 with 1 / 2 / 4 "
    "sweeps dry and 0.28 / 0.30 / 0.42 in rain; *low reference + walls* 0.33 / 0.45 / 0.50 dry and "
    "0.30 / 0.35 / 0.47 in rain. With n = 40 one sample is 0.025 and the 95 % interval at 0.4 is about "
    "+-0.15, so only the 1 -> 4 sweep gain (+0.14..0.17 in all four rows) is clearly real; the variant "
    "is better in 5 of 6 rows but each by less than the interval. The diagnostic rows bound what better "
    "classes could give: the ground truth inside the same validity masks localizes 0.70 / 0.78 / 0.75, "
    "so even perfect classes on the observed 13-21 % of the square stay under 0.8 (coverage) and the "
    "lidar's class errors cost another 0.25-0.4, split between markings (divider IoU 0.24, stop lines ~0) "
    "and drivable/walkway errors: on the tuning draw (24 poses, 4 sweeps) true markings on top of the "
    "lidar's drivable/walkway localize 0.58-0.67, the lidar 0.33-0.42, all truth 0.79-0.83. Localizer "
    "class weights (retriever walkway 0.3 / divider 0.4, or aligner walkway 0.3 / divider 0.5) moved "
    "R@2m by <= 3 of 48 tuning poses: no preset change is recommended from this.",
    "Accumulation (`accumulation=per_sweep`, the default now): every sweep is moved back into its own "
    "ego frame and gets its own ground surface, curbs, lane level and ring order; the BEVs are warped "
    "into the current frame and their class evidence averaged with weights 1/(1 + range/15 m). The "
    "merged-cloud front end (`accumulation=merged`) measured its lane level in the current frame's axes "
    "and ordered rings around the current origin, which made drivable IoU fall with every earlier sweep "
    "(tuning draw, 4 sweeps: 0.66 merged, 0.80 per sweep, single sweeps 0.80-0.87) and R@2m 0.33 -> 0.42 "
    "(24 poses). On AV2 the two sweeps are only 7 cm apart (the vehicle is nearly stopped): 2-sweep "
    "drivable IoU 0.88 / 0.91 (merged, previous table) -> 0.93 / 0.93, but they add only 6 % of observed area.",
    "*low reference* (`level_reference=low`): the road level is measured against the smooth ground "
    "surface plus the lowest residual to it within 8 m, instead of the smooth surface alone. Next to a "
    "wide raised lot the smooth surface sits halfway up the step, so a 0.13 m curb into a lot read as "
    "0.06 m and the march filled the lot as road (the red fans off the road in the simulated overlays; "
    "on a tuning draw 76 m2 of false road per sweep on unlabelled ground). It helps the simulated rows "
    "and AV2 (IoU valid 0.94 -> 0.96) but costs nuScenes 0.87 -> 0.72 (precision 0.80): there the lowest "
    "surface within 8 m is not the road but ground beside it that lies lower (a verge or drain; traced "
    "along one ray: the lane at +0.09, the carriageway beside it read +0.19..0.26 and was called raised, "
    "ground 15-22 m out at +0.02..0.06 was called road), so it stays an option. A first version (the plain minimum of the ground, slope offset added "
    "back) lost the "
    "crossfall of the nuScenes road (the lane rose 0.13 m within 3 m of the car and was called raised).",
    "Argoverse 2: the new diagnostic row *map drivable_area only (no markings)* seen through this sweep's "
    "validity mask fails like the lidar itself (0/5, median 155 m; with the wide mask, +23 % observed area "
    "from walls and raised ground up to 20 m behind the curb, 0/5 at a median 39 m with the heading right), "
    "while the map *with* its markings inside the same masks localizes 5/5 within 0.1 m. Drivable evidence "
    "alone cannot localize on this street grid from what these sweeps observe, and they carry no paint "
    "signal (profile below), so the real-data goal (<= 2 m, <= 2 deg) cannot be met from this data "
    "with 1 or 2 sweeps (two sweeps 0.1 s and 7 cm apart add no view).",
    "Markings in simulation: edge lines (paint along the curb) are not called dividers (the map classes "
    "do not count them), a crossing needs paint >= 2.5 m wide, and a divider segment may bridge 12 m "
    "between rings if >= 25 % of the observed cells along it are paint. Stop lines (0.4 m bars) stay ~0: "
    "a 32-beam ring crosses a bar a few metres ahead in a handful of returns at most.",
    "Argoverse 2 paint: lane paint is not brighter than asphalt in these sweeps. The profile table "
    "(ground returns by distance to the mapped painted boundaries, full 6-DoF pose, 3D polylines) shows no "
    "bright band on SOLID_YELLOW lines (mean 5.3 on the line vs 5.0-5.9 beside it, < 1 % of returns >= 3x "
    "their laser's median) and only a weak one on SOLID_WHITE lines, which lie at the curb (6.5 vs 3.8; the "
    "gutter/curb face is as bright); the pictures `av2_intensity_*.png` show bright returns only at the "
    "road edges. Without markings the drivable corridor of a straight street in a regular grid matches "
    "the next block (~170-180 m along the street) as well as the true one.",
    "Simulated rain drops ~25-55 % of the returns (more at range): gaps between returns grow, so more curb "
    "transitions fall into ambiguous gaps; precision drops more than recall.",
]


def rewrite_notes(path: Path) -> None:
    """Replace the "Reading the numbers" section of an existing results file with ``NOTES``."""
    text = Path(path).read_text()
    head, sep, rest = text.partition("## Reading the numbers")
    if not sep:
        raise SystemExit(f"{path}: no 'Reading the numbers' section")
    tail = rest[rest.index("Pictures ("):]
    Path(path).write_text(head + "## Reading the numbers\n\n" + "\n".join(f"* {n}" for n in NOTES) + "\n\n" + tail)


# --------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples and windows")
    ap.add_argument("--out", default=str(REPO / "eval" / "results" / "lidar.md"))
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--skip-loc", action="store_true", help="no localization runs")
    ap.add_argument("--loc-samples", type=int, default=40, help="simulated localization poses per condition")
    ap.add_argument("--frames", default="1,2,4,8", help="accumulated sweeps of the simulated localization rows")
    ap.add_argument("--sensors", default="32,64",
                    help="simulated sensors of the localization rows: 32 (dry and rain, every front-end "
                         "variant) and/or 64 (HDL-64E like, dry, default front end)")
    ap.add_argument("--notes-only", action="store_true",
                    help="only rewrite the 'Reading the numbers' section of --out (no measurements)")
    args = ap.parse_args(argv)
    if args.notes_only:
        rewrite_notes(Path(args.out))
        return 0
    n_sim = 10 if args.quick else 30
    n_loc = 0 if args.skip_loc else (4 if args.quick else args.loc_samples)
    frames = tuple(int(f) for f in args.frames.split(","))
    n_win = 0 if args.skip_loc else (2 if args.quick else 5)
    cmd = "python eval/bench_lidar.py" + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    lines = ["# Lidar front end benchmark", "",
             f"Command: `{cmd}` (from the repository root, venv python; real data from "
             "`$BEVCLASSIC_DATA`, default `../shared/data`).", "",
             f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. Timings are `time.process_time()` "
             "(one core) per sweep, BEV only.", ""]
    pics = {}
    if not args.skip_sim:
        from bevclassic.lidar.simulate import SimLidarConfig

        rows, _, p = bench_simulated(n_sim, 0)
        pics.update(p)
        r64, _, p = bench_simulated(n_sim, 0, sim_config=SimLidarConfig.hdl64(), tag="64")
        pics.update(p)
        rows.update({f"{k}, 64 beams": v for k, v in r64.items()})
        loc_rows = bench_sim_localization(n_loc, frames=frames, variants=SIM_VARIANTS) if n_loc else []
        for r in loc_rows:
            r["sensor"] = "32 beams"
        if n_loc and "64" in args.sensors.split(","):
            # the 64-beam sensor: dry only, the default front end and its truth-in-mask diagnostic
            r64 = bench_sim_localization(n_loc, frames=frames, variants={"default": {}}, conditions=(False,),
                                         sim_config=SimLidarConfig.hdl64())
            loc_rows += [dict(r, sensor="64 beams") for r in r64]
        lines += ["## Simulated lidar in synthetic towns", "",
                  "Sensors: default 32 beams (HDL-32E like nuScenes': -30..+10 deg, 0.3 deg azimuth, ~35k "
                  "returns); *64 beams*: `SimLidarConfig.hdl64()` (HDL-64E / Argoverse 2 like: -24.9..+2 deg, "
                  "0.2 deg azimuth, ~110k returns). Same towns and poses for both.", "",
                  "IoU of the lidar BEV against the ground-truth render at the true pose, pooled over "
                  "samples. *valid*: inside the lidar's validity mask (observed cells, what the matcher "
                  "compares); *full*: the whole 100 m x 100 m square (unobserved cells count as misses).", "",
                  "| condition | samples | " + " | ".join(f"{c} valid / full" for c in EVAL_CLASSES)
                  + " | drivable per-sample median / p10 | ms/sweep |",
                  "|---|---|" + "---|" * len(EVAL_CLASSES) + "---|---|"]
        for cond, r in rows.items():
            lines.append(f"| {cond} | {r['_n']} | " + " | ".join(f"{r[c][0]:.2f} / {r[c][1]:.2f}" for c in EVAL_CLASSES)
                         + f" | {r['_median']:.2f} / {r['_p10']:.2f} | {r['_ms']:.0f} |")
        if n_loc:
            lines += ["", f"Localization from raw simulated sweeps, {n_loc} poses per condition (towns 11-14; "
                          "the options were tuned on towns 31-34); 500 m windows, truth "
                          "offset uniform +-200 m per axis, heading unknown; localizer defaults (pyramid "
                          "retriever + correlation aligner). *sweeps*: the current sweep and the earlier ones "
                          "5 m apart along the road behind it (`trajectory_back`), accumulated with their "
                          "relative poses. Front-end variants (`LidarBEVConfig` options): "
                          + "; ".join(f"*{k}*: `{json.dumps(v) if v else 'defaults'}`" for k, v in SIM_VARIANTS.items())
                          + ". *64 beams*: the same poses seen by `SimLidarConfig.hdl64()`, dry, default front end "
                            "only. *diagnostic: truth layers in this validity mask*: the ground-truth render at the "
                            "true pose inside the default front end's validity mask (what perfect classes on the "
                            "observed cells would give). *observed*: mean fraction of the 100 m square in the "
                            "validity mask. Goal: R@2m >= 0.80.", "",
                      "| sensor | condition | front end | sweeps | samples | observed | R@1m | R@2m | R@5m | R@2m and 2 deg | BEV ms |",
                      "|---|---|---|---|---|---|---|---|---|---|---|"]
            for r in sorted(loc_rows, key=lambda r: (r["sensor"], r["condition"] != "dry", r["variant"].startswith("diag"),
                                                     list(SIM_VARIANTS).index(r["variant"]) if r["variant"] in SIM_VARIANTS else 0,
                                                     r["frames"])):
                obs = f"{r['valid']:.2f}" if r["valid"] == r["valid"] else ""
                ms = f"{r['ms']:.0f}" if r["ms"] == r["ms"] else ""
                lines.append(f"| {r['sensor']} | {r['condition']} | {r['variant']} | {r['frames']} | {r['n']} | {obs} | {r['R@1m']:.2f} | "
                             f"{r['R@2m']:.2f} | {r['R@5m']:.2f} | {r['R@2m&2deg']:.2f} | {ms} |")
        lines.append("")
    if AV2.exists():
        rows, loc_rows = [], []
        for k, (tag, opts) in enumerate(AV2_VARIANTS.items()):
            r_, l_, p = bench_av2(n_win, bev_options=opts, tag=tag, pictures=k == 0)
            rows += r_
            loc_rows += l_
            pics.update(p)
        note = (["Front-end variants (`LidarBEVConfig` options): "
                 + "; ".join(f"*{t.strip(', ')}*: `{json.dumps(o)}`" for t, o in AV2_VARIANTS.items() if o) + ".", ""]
                if len(AV2_VARIANTS) > 1 else [])
        lines += ["## Argoverse 2 (Pittsburgh, 2 real sweeps, HD map at the ground-truth pose)", "",
                  "Prototype (one RANSAC plane, fixed intensity threshold): drivable IoU 0.17, ~600 m2, "
                  "1-2 marking pixels.", ""] + note + [
                  "| input | points | drivable IoU valid | IoU full | precision | recall (valid) | drivable m2 "
                  "| observed m2 | marking px (on mapped divider/crossing +-0.5 m) | paint px (on map) | ms |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            prec_m = r["mark_on_map"] / max(r["mark_px"], 1)
            prec_p = r["paint_on_map"] / max(r["paint_px"], 1)
            lines.append(f"| {r['config']} | {r['points']} | {r['iou_valid']:.2f} | {r['iou_full']:.2f} | "
                         f"{r['precision']:.2f} | {r['recall_valid']:.2f} | {r['area']:.0f} | {r['valid_area']:.0f} | "
                         f"{r['mark_px']} ({r['mark_on_map']}, {prec_m:.2f}) | {r['paint_px']} ({r['paint_on_map']}, "
                         f"{prec_p:.2f}) | {r['ms']:.0f} |")
        if n_win:
            lines += ["", f"Localization of each input in {n_win} windows of 500 m around perturbed positions "
                          "(paper rule, no prior; AV2 map rasterized over each window, empty outside the "
                          "mapped area; localizer defaults; the query's walkway layer is emptied since the map has "
                          "none). Goal: <= 2 m and <= 2 deg.", "",
                      "| input | windows | median error m | median heading error deg | within 2 m & 2 deg | R@5m |",
                      "|---|---|---|---|---|---|"]
            for r in loc_rows:
                lines.append(f"| {r['config']} | {r['n']} | {r['median_m']:.1f} | {r['median_deg']:.1f} | "
                             f"{r['ok_2m_2deg']}/{r['n']} | {r['R@5m']:.2f} |")
        lines.append("")
        prow, p = bench_av2_paint()
        pics.update(p)
        lines += ["Is the paint brighter than the asphalt? Ground returns (lowest 8 cm of each 1 m cell, "
                  "3-40 m) by distance to the mapped lane boundaries of each mark type (3D polylines "
                  "moved into the ego frame with the full 6-DoF pose): returns / mean raw intensity / "
                  "fraction >= 3x their laser's ground median (the detector's `paint_ratio`). Paint that "
                  "a lidar sees shows as a much higher mean and fraction in the first column.", "",
                  "| sweep | mark type | 0-0.15 m | 0.15-0.3 m | 0.3-1 m | 1-3 m |", "|---|---|---|---|---|---|"]
        for r in prow:
            lines.append(f"| {r['sweep']} | {r['mark']} | " + " | ".join(
                f"{n} / {m:.1f} / {f:.3f}" for n, m, f in r["cells"]) + " |")
        lines.append("")
    else:
        lines += [f"Argoverse 2 data not found at {AV2}: skipped.", ""]
    if NUS.exists():
        lines += ["## nuScenes keyframe (singapore-onenorth, 32-beam lidar) against the drivable-area map", "",
                  "| front end | points | drivable IoU valid | IoU full | precision | recall (valid) | drivable m2 | observed m2 | ms |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for k, (tag, opts) in enumerate(AV2_VARIANTS.items()):
            r, p = bench_nuscenes(opts)
            if k == 0:
                pics.update(p)
            lines.append(f"| {tag.strip(', ') or 'default'} | {r['points']} | {r['iou_valid']:.2f} | {r['iou_full']:.2f} | "
                         f"{r['precision']:.2f} | {r['recall_valid']:.2f} | {r['area']:.0f} | {r['valid_area']:.0f} | "
                         f"{r['ms']:.0f} |")
        lines.append("")
    else:
        lines += [f"nuScenes data not found at {NUS}: skipped.", ""]
    lines += ["## Reading the numbers", ""] + [f"* {n}" for n in NOTES] + [""]
    PIC.mkdir(parents=True, exist_ok=True)
    for name, img in pics.items():
        save_rgb(PIC / f"{name}.png", img)
    lines += ["Pictures (`eval/lidar/`): lidar BEV | ground truth | drivable overlay "
              "(yellow both, red lidar only, green map only, dimmed = unobserved): "
              + ", ".join(f"`{n}.png`" for n in pics), ""]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
