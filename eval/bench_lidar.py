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

from bevclassic.geometry import EgoFrame, MapFrame, Pose2D, angle_diff
from bevclassic.grid import SearchGrid
from bevclassic.raster import BEVRaster, render_query
from bevclassic.viz import colorize, save_rgb

import _common
from _common import REPO, Column, iou_counts

DATA = Path(os.environ.get("BEVCLASSIC_DATA", REPO.parent / "shared" / "data"))
AV2 = DATA / "av2-pit-7fab2350"
NUS = DATA / "nuscenes-onenorth-0061"
PIC = REPO / "eval" / "lidar"
FRAME = EgoFrame.square(100.0, 0.5)
EVAL_CLASSES = ("drivable_area", "walkway", "ped_crossing", "stop_line", "divider")
#: front-end variants of the simulated localization rows (label -> LidarBEVConfig options)
SIM_VARIANTS = {"default": {}, "low reference": {"march": {"level_reference": "low"}},
                "session 2 default": {"markings": {"evidence": "lines"}, "material": {"enabled": False},
                                      "ground": {"max_slope": 0.0}}}
#: front-end variants of the Argoverse 2 rows (label suffix -> LidarBEVConfig options)
AV2_VARIANTS = {"": None, ", wide mask": {"walls_valid": True, "march": {"raised_known_m": 20.0}},
                ", low reference": {"march": {"level_reference": "low"}}}
#: the Argoverse 2 map has no walkway, stop-line or carpark layer: the query's are not compared
AV2_MAP_CLASSES = ("drivable_area", "ped_crossing", "divider")


#: the simulated localization tables
LOC_COLUMNS = [Column("sensor", "sensor"), Column("condition", "condition"), Column("front end", "variant"),
               Column("sweeps", "frames"), Column("samples", "n"), Column("observed", "valid", ".2f"),
               Column("R@1m", "R@1m", ".2f"), Column("R@2m", "R@2m", ".2f"), Column("R@5m", "R@5m", ".2f"),
               Column("R@2m and 2 deg", "R@2m&2deg", ".2f"), Column("BEV ms", "ms", ".0f")]
#: the real-sweep road surface tables (after the input column; markings go before ms)
SURFACE_COLUMNS = [Column("points", "points"), Column("drivable IoU valid", "iou_valid", ".2f"),
                   Column("IoU full", "iou_full", ".2f"), Column("precision", "precision", ".2f"),
                   Column("recall (valid)", "recall_valid", ".2f"), Column("drivable m2", "area", ".0f"),
                   Column("observed m2", "valid_area", ".0f"), Column("ms", "ms", ".0f")]


# --------------------------------------------------------------------------------------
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
        # poses and the windows of the first n_loc: one stream in draw order, the same for every
        # sensor; the sweeps' noise from another
        rng = np.random.default_rng(rng_seed)
        noise = np.random.default_rng(rng_seed + 1000)
        k = 0
        for seed in seeds:
            town = _common.town(seed, size_m=1000.0)
            for _ in range(n_samples // len(seeds)):
                pose = _common.draw_pose(town, rng)
                cloud = simulate_sweep(town, pose, rain=rain, rng=noise, config=sim_config)
                t0 = time.process_time()
                bev = lidar_bev(cloud, frame=FRAME).raster
                times.append(time.process_time() - t0)
                gt = render_query(town.map, pose, FRAME)
                v = bev.valid & gt.valid
                for c in EVAL_CLASSES:
                    p, g = bev.layer(c) >= 0.5, gt.layer(c) >= 0.5
                    a, b = iou_counts(p, g, v)
                    inter[c][0] += a
                    union[c][0] += b
                    a, b = iou_counts(p, g, gt.valid)
                    inter[c][1] += a
                    union[c][1] += b
                a, b = iou_counts(bev.layer("drivable_area") >= 0.5, gt.layer("drivable_area") >= 0.5, v)
                per_sample.append(a / max(b, 1))
                if k < 2:
                    pics[f"sim{tag}_{'rain' if rain else 'dry'}_{k}"] = side_by_side(
                        colorize(bev.layers, bev.classes, bev.valid), colorize(gt.layers, gt.classes, gt.valid),
                        overlay(bev.layer("drivable_area") >= 0.5, gt.layer("drivable_area") >= 0.5, bev.valid))
                if k < n_loc:
                    w = _common.draw_window(town, pose, rng)
                    crop, grid = w.crop, w.grid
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
    """R@1m/2m/5m of raw simulated sweeps, ``frames`` of them accumulated, for each front-end variant.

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
    from bevclassic.synth.poses import trajectory_back

    variants = variants or {"default": {}}
    cfgs = {k: from_mapping(LidarBEVConfig, v) for k, v in variants.items()}
    first = next(iter(variants))
    loc = Localizer({})
    rng = np.random.default_rng(rng_seed)  # pose, window, history of each draw in turn
    draws = []
    per_town = int(math.ceil(n / len(seeds)))
    for seed in seeds:
        town = _common.town(seed, size_m=1000.0)
        for _ in range(per_town):
            if len(draws) >= n:
                break
            pose = _common.draw_pose(town, rng)
            window = _common.draw_window(town, pose, rng)
            hist = trajectory_back(town, pose, max(frames) - 1, step_m, rng) if max(frames) > 1 else []
            draws.append((seed, pose, window, hist[::-1]))  # newest first
    errs = {}  # (condition, label, frames) -> list of (m, deg)
    times = {}
    for rain in conditions:
        cond = "rain" if rain else "dry"
        noise = np.random.default_rng(rng_seed + (2000 if rain else 1000))
        for seed, pose, window, hist in draws:
            town = _common.town(seed, size_m=1000.0)
            clouds = [(simulate_sweep(town, pose, rain=rain, rng=noise, config=sim_config), Pose2D.identity())]
            clouds += [(simulate_sweep(town, h, rain=rain, rng=noise, config=sim_config), pose.inverse() @ h)
                       for h in hist]
            crop, grid = window.crop, window.grid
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
    from bevclassic.synth.search_window import perturbed_window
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
        iv, uv = iou_counts(p, g, v)
        ia, ua = iou_counts(p, g, gt.valid)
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
    iv, uv = iou_counts(p, g, v)
    ia, ua = iou_counts(p, g, gt.valid)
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
    "**Which set-up meets R@2m >= 0.80 (simulated, 40 held-out poses, towns 11-14):** only the 64-beam "
    "sensor (`SimLidarConfig.hdl64()`, Argoverse 2 like) with 4 or 8 accumulated sweeps: 0.82 / 0.82 "
    "dry (1 / 2 sweeps 0.65 / 0.75), and in rain only with 8 sweeps: 0.65 / 0.70 / 0.78 / 0.80 for "
    "1 / 2 / 4 / 8 (`lidar_64rain.md`, `python eval/bench_lidar.py --extra-64-rain --out "
    "eval/results/lidar_64rain.md`; 8 sweeps is 32 of 40 poses, exactly at the goal; 4 sweeps one pose "
    "short). The 32-beam car misses at every "
    "sweep count: the default front end gives 0.42 / 0.45 / 0.57 / 0.65 for 1 / 2 / 4 / 8 sweeps dry and "
    "0.42 / 0.42 / 0.47 / 0.60 in rain; the *low reference* option 0.42 / 0.53 / 0.60 / 0.72 dry and "
    "0.38 / 0.50 / 0.53 / 0.62 in rain. With n = 40 one pose is 0.025 and the 95 % interval at 0.6 is "
    "about +-0.15.",
    "**Ceiling (diagnostic rows):** the ground truth inside the default front end's validity mask "
    "localizes 0.72 / 0.80 / 0.85 / 0.90 with 32 beams and 0.85 / 0.85 / 0.90 / 0.90 with 64 beams. So "
    "with 32 beams the observed area (0.14-0.28 of the square) allows 0.80 from 2 sweeps on, and the "
    "remaining loss is the front end's classes: 0.25-0.35 below the ceiling with 32 beams and only "
    "0.08-0.20 with 64 (denser rings: fewer gaps to guess across). On the tuning draw (towns 31-34, 24 "
    "poses) the same diagnostic was 0.58 / 0.62 / 0.79 / 0.83 and 0.75 / 0.75 / 0.88 / 0.92: the pose "
    "draw moves it by ~0.1.",
    "**Before / after (same poses, same windows):** *session 2 default* is the front end as it was "
    "committed at the start of this session: 0.38 / 0.40 / 0.40 / 0.62 dry and 0.38 / 0.40 / 0.40 / 0.55 "
    "in rain, against 0.42 / 0.45 / 0.57 / 0.65 and 0.42 / 0.42 / 0.47 / 0.60 now (the session-2 table, a "
    "different draw with 1 / 2 / 4 sweeps only, had 0.28 / 0.33 / 0.42). The default changed in three "
    "ways, each measured on the tuning towns 31-34 (24 poses, R@2m with 1 / 4 sweeps unless stated):",
    "(1) *Material labels* (`material_labels`, new, on): the march's own road returns and its walkway "
    "returns within 2 m of the road calibrate, per sweep, the log of the per-laser normalized intensity "
    "of asphalt and of walkway (median, each return averaged with its 5 ring neighbours); raised returns "
    "more than 6 m from the road calibrate 'other ground'. Where walkway is at least x1.5 brighter than "
    "asphalt (the gate), ground cells the march left unknown are labelled road (asphalt at road level), "
    "walkway or other ground (observed, no class), and the march's walkway that looks like other ground "
    "is dropped. In the synthetic towns (asphalt 9, walkway concrete 22, verge 15) on one sweep: road "
    "labels 758 of 780 on the true road, walkway 484 of 579, other 791 of 887. Tuning (both pairs with "
    "re-entry 1.0): 0.42 / 0.46 -> 0.50 / 0.54 (smooth reference), 0.46 / 0.62 -> 0.62 / 0.62 (low "
    "reference). This is the honest "
    "answer to 'known-negative evidence': a cell is observed non-road when its own returns say what it "
    "is. Walls as observed non-road (`walls_valid`) gave nothing on top (0.58 / 0.62 vs 0.62 / 0.62), and "
    "free space (rays passing low over a cell before hitting something) carries no class: every map "
    "class is a ground surface, so 'no obstacle here' does not tell road from walkway from verge.",
    "(2) *Expected marking evidence* (`markings.evidence=expected`, new default): a divider segment's "
    "cells hold 1 on paint returns, 0 on asphalt returns and, where no return fell, the fraction of its "
    "observed cells that are paint (a 3 m / 6 m dash ~0.35-0.4); a crossing likewise (its stripes ~0.5). "
    "The old `lines` drew every accepted segment as solid paint and every crossing as a solid patch, "
    "claiming paint in the gaps of dashes and stripes nobody saw (the map has 0.5 m lines and 0.5 m "
    "stripes every 1.1 m). Tuning: 0.38 / 0.50 -> 0.38 / 0.54. Divider IoU valid 0.24 -> 0.27, "
    "ped_crossing 0.15 -> 0.17.",
    "(3) *Ground slope bound* (`ground.max_slope=0.15`, new): a ground cell must be reachable from the "
    "vehicle by a path rising at most 15 % (plus the 0.25 m rejection). A parked van beside the car hid "
    "all ground to its right and the wall behind it (1.9-4 m) became the ground surface, so the lane level "
    "read -0.45 m and the whole street was called raised (now -0.04 m). Tuning: 4 sweeps 0.54 -> 0.62 "
    "(with re-entry 1.0), 8 sweeps 0.62 -> 0.58 (one pose); AV2 sweep 360032000 drivable IoU 0.91 -> 0.93.",
    "**Why simulated markings are weak although the paint is bright:** not the intensity normalisation. "
    "On 12 tuning sweeps, of the true divider cells inside the mask only 27 % (366 of 1352) have a ground "
    "return at all, and 91 % of those (332) are found as paint; stop lines 22 of 26 seen cells. The limit "
    "is the ring spacing (a 32-beam ring crosses a lengthwise line once; rings are 1.5-16 m apart between "
    "10 and 45 m) and the 0.5 m raster of 1-pixel lines: of the divider cells the detector calls >= 0.5, "
    "43 % lie on a true divider cell and 77 % within +-1 cell, so one cell of offset halves the IoU. "
    "Stop lines stay ~0: the transverse-bar rule needs a ring to run along the 0.5 m bar, which it rarely "
    "does.",
    "**Walkway** (IoU valid 0.46, unchanged): the synthetic sidewalk is 0.15 m up, the verge behind it "
    "0.12 m: geometry cannot separate them, so the march's walkway runs 6 m behind the curb; material "
    "takes part of the verge off (on the test street 444 -> 307 cells) but single returns of verge and "
    "concrete overlap (log intensity 10-90 %: 0.31-0.63 vs 0.55-0.90 after ring smoothing).",
    "**Drivable:** IoU valid 0.82 dry / 0.77 rain (was 0.84 / 0.78; goal >= 0.8 dry still met), 64 beams "
    "0.89 / 0.86. Material road labels add observed road far from the car at ~5-15 % false cells "
    "(one junction sweep: 195-290 of ~1700), which costs ~0.01-0.02 of IoU and gains coverage. The "
    "accumulated BEVs are less clean than single sweeps (tuning, same poses: drivable IoU 0.70 at 1 sweep, "
    "0.58 at 8) because "
    "each earlier sweep adds its own far-range errors; fusing by the nearest observer "
    "(`fusion=nearest`, new option) instead of the range-weighted mean was +1 pose at 4 sweeps and -2 "
    "at 8, so the mean stays.",
    "**Options measured and left off:** *low reference* (`march.level_reference=low`) is the best 32-beam row "
    "here (8 sweeps 0.72 dry) but costs the real nuScenes keyframe 0.88 -> 0.73 drivable IoU (precision "
    "0.80; the lowest ground within 8 m there is a verge or drain beside a cambered road); a percentile "
    "instead of the minimum (20th / 35th: nuScenes 0.78 / 0.79) and a clip of the reference to 4-10 cm "
    "below the smooth surface (nuScenes 0.85, but the simulated gain gone) did not fix that, so they were "
    "not kept. `march.reentry_factor=1.0` (a road return seen across a sidewalk after a long gap re-enters the "
    "road at one curb step instead of 1.5) was +1 of 24 tuning poses at R@2m but drivable IoU 0.79 -> "
    "0.74, so it stays 1.5.",
    "**Accumulation** (`accumulation=per_sweep`): every sweep is moved back into its own ego frame and "
    "gets its own ground surface, curbs, lane level, ring order and material calibration; the BEVs are "
    "warped into the current frame and their class evidence averaged with weights 1/(1 + range/15 m). "
    "Warping is exact: a single earlier sweep warped into the current frame scores the same drivable IoU "
    "as in its own frame (tuning, 8 poses: 0.75 / 0.70 / 0.70 warped vs 0.74 / 0.70 / 0.70 own).",
    "**Time:** BEV 149 / 298 / 598 / 1199 ms per query for 1 / 2 / 4 / 8 sweeps (32 beams, one core, "
    "~150 ms per sweep; 64 beams 281 ms for one sweep, ~330 ms per sweep accumulated); the localizer "
    "(retrieval + alignment) took 280-360 ms CPU per query on 4 simulated single-sweep queries (after a "
    "first 650 ms one), so a single-sweep query is ~0.45-0.5 s, 8 sweeps ~1.5 s (the BEV dominates).",
    "**Argoverse 2:** the material gate passes on sweep 259836000 (its walkway returns are x1.9 "
    "brighter than its asphalt), which adds ~100 m2 of observed area at a cost in drivable IoU valid "
    "(0.94 -> 0.91, precision 0.98 -> 0.95: road-level, asphalt-like cells beyond the mapped drivable "
    "area); on sweep 360032000 it passed only without the slope bound (IoU 0.91); with the bound the "
    "march's labels change, the gate fails and the IoU is 0.93 as in session 2; 2 sweeps 0.90. "
    "Localization stays 0/5 for every input. The diagnostic *map drivable_area only inside this sweep's "
    "validity mask* now lands with the right heading 38 m off (was 155 m, 178 deg) because the mask is "
    "wider, still 0/5, while the map *with* its markings inside the same mask is 5/5 within 0.1 m: "
    "drivable evidence alone cannot localize on this street grid from what these sweeps see, and they "
    "carry no paint signal (profile below), so the real-data goal (<= 2 m, <= 2 deg) cannot be met from "
    "this data with 1 or 2 sweeps (two sweeps 0.1 s and 7 cm apart add no view).",
    "Argoverse 2 paint: lane paint is not brighter than asphalt in these sweeps. The profile table "
    "(ground returns by distance to the mapped painted boundaries, full 6-DoF pose, 3D polylines) shows no "
    "bright band on SOLID_YELLOW lines (mean 5.3 on the line vs 5.0-5.9 beside it, < 1 % of returns >= 3x "
    "their laser's median) and only a weak one on SOLID_WHITE lines, which lie at the curb (6.5 vs 3.8; the "
    "gutter/curb face is as bright); the pictures `av2_intensity_*.png` show bright returns only at the "
    "road edges. Without markings the drivable corridor of a straight street in a regular grid matches "
    "the next block (~170-180 m along the street) as well as the true one.",
    "nuScenes: the material gate does not pass on this keyframe (drivable IoU valid 0.88, was 0.87; the "
    "slope bound changed it by 0.01).",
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
    ap.add_argument("--out", default=None,
                    help="results file (default eval/results/lidar.md, or lidar_64rain.md with --extra-64-rain)")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--skip-loc", action="store_true", help="no localization runs")
    ap.add_argument("--loc-samples", type=int, default=40, help="simulated localization poses per condition")
    ap.add_argument("--frames", default="1,2,4,8", help="accumulated sweeps of the simulated localization rows")
    ap.add_argument("--sensors", default="32,64",
                    help="simulated sensors of the localization rows: the 32-beam rows (dry and rain, every "
                         "front-end variant) always run; listing 64 adds the HDL-64E like rows (dry, default "
                         "front end), e.g. --sensors 32 leaves them out")
    ap.add_argument("--extra-64-rain", action="store_true",
                    help="only the 64-beam rain localization rows (a supplement table, written to "
                         "lidar_64rain.md unless --out says otherwise)")
    ap.add_argument("--notes-only", action="store_true",
                    help="only rewrite the 'Reading the numbers' section of --out (no measurements)")
    args = ap.parse_args(argv)
    _common.setup_process()
    if args.out is None:
        # the supplement must not replace the main table by default
        name = "lidar_64rain.md" if args.extra_64_rain else "lidar.md"
        args.out = str(REPO / "eval" / "results" / name)
    if args.notes_only:
        rewrite_notes(Path(args.out))
        return 0
    n_sim = 10 if args.quick else 30
    n_loc = 0 if args.skip_loc else (4 if args.quick else args.loc_samples)
    frames = tuple(int(f) for f in args.frames.split(","))
    n_win = 0 if args.skip_loc else (2 if args.quick else 5)
    lines = _common.header("Lidar front end benchmark", __file__, argv)
    lines += ["Real data from `$BEVCLASSIC_DATA` (default `../shared/data`). Timings are `time.process_time()` "
              "(one core) per sweep, BEV only.", ""]
    pics = {}
    if args.extra_64_rain:
        # supplementary rows: the 64-beam sensor in rain (same poses and windows as the main table)
        from bevclassic.lidar.simulate import SimLidarConfig

        rows = bench_sim_localization(args.loc_samples, frames=frames, variants={"default": {}},
                                      conditions=(True,), sim_config=SimLidarConfig.hdl64())
        lines += ["## Simulated localization, 64 beams in rain (supplement to `lidar.md`)", "",
                  f"{args.loc_samples} poses (towns 11-14, the same poses and windows as "
                  "the 32-beam rain rows of `lidar.md`; rain noise drawn in the same way), `SimLidarConfig.hdl64()`, default front end, "
                  "localizer defaults. Goal: R@2m >= 0.80.", ""]
        lines += _common.markdown_table(LOC_COLUMNS, [dict(r, sensor="64 beams")
                                                      for r in sorted(rows, key=lambda r: r["frames"])])
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        return 0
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
            loc64 = bench_sim_localization(n_loc, frames=frames, variants={"default": {}}, conditions=(False,),
                                           sim_config=SimLidarConfig.hdl64())
            loc_rows += [dict(r, sensor="64 beams") for r in loc64]
        lines += ["## Simulated lidar in synthetic towns", "",
                  "Sensors: default 32 beams (HDL-32E like nuScenes': -30..+10 deg, 0.3 deg azimuth, ~35k "
                  "returns); *64 beams*: `SimLidarConfig.hdl64()` (HDL-64E / Argoverse 2 like: -24.9..+2 deg, "
                  "0.2 deg azimuth, ~110k returns). Same towns and poses for both.", "",
                  "IoU of the lidar BEV against the ground-truth render at the true pose, pooled over "
                  "samples. *valid*: inside the lidar's validity mask (observed cells, what the matcher "
                  "compares); *full*: the whole 100 m x 100 m square (unobserved cells count as misses).", "",
                  ]
        lines += _common.markdown_table(
            [Column("condition", 0), Column("samples", lambda r: r[1]["_n"]),
             *(Column(f"{c} valid / full", lambda r, c=c: r[1][c], lambda v: f"{v[0]:.2f} / {v[1]:.2f}")
               for c in EVAL_CLASSES),
             Column("drivable per-sample median / p10", lambda r: f"{r[1]['_median']:.2f} / {r[1]['_p10']:.2f}"),
             Column("ms/sweep", lambda r: r[1]["_ms"], ".0f")], rows.items())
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
                      ]
            lines += _common.markdown_table(LOC_COLUMNS, sorted(
                loc_rows, key=lambda r: (r["sensor"], r["condition"] != "dry", r["variant"].startswith("diag"),
                                         list(SIM_VARIANTS).index(r["variant"]) if r["variant"] in SIM_VARIANTS else 0,
                                         r["frames"])))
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
                  ]
        lines += _common.markdown_table(
            [Column("input", "config"), *SURFACE_COLUMNS[:-1],
             Column("marking px (on mapped divider/crossing +-0.5 m)",
                    lambda r: f"{r['mark_px']} ({r['mark_on_map']}, {r['mark_on_map'] / max(r['mark_px'], 1):.2f})"),
             Column("paint px (on map)",
                    lambda r: f"{r['paint_px']} ({r['paint_on_map']}, {r['paint_on_map'] / max(r['paint_px'], 1):.2f})"),
             SURFACE_COLUMNS[-1]], rows)
        if n_win:
            lines += ["", f"Localization of each input in {n_win} windows of 500 m around perturbed positions "
                          "(paper rule, no prior; AV2 map rasterized over each window, empty outside the "
                          "mapped area; localizer defaults; the query's walkway layer is emptied since the map has "
                          "none). Goal: <= 2 m and <= 2 deg.", "",
                      ]
            lines += _common.markdown_table(
                [Column("input", "config"), Column("windows", "n"), Column("median error m", "median_m", ".1f"),
                 Column("median heading error deg", "median_deg", ".1f"),
                 Column("within 2 m & 2 deg", lambda r: f"{r['ok_2m_2deg']}/{r['n']}"), Column("R@5m", "R@5m", ".2f")],
                loc_rows)
        lines.append("")
        prow, p = bench_av2_paint()
        pics.update(p)
        lines += ["Is the paint brighter than the asphalt? Ground returns (lowest 8 cm of each 1 m cell, "
                  "3-40 m) by distance to the mapped lane boundaries of each mark type (3D polylines "
                  "moved into the ego frame with the full 6-DoF pose): returns / mean raw intensity / "
                  "fraction >= 3x their laser's ground median (the detector's `paint_ratio`). Paint that "
                  "a lidar sees shows as a much higher mean and fraction in the first column.", "",
                  ]
        lines += _common.markdown_table(
            [Column("sweep", "sweep"), Column("mark type", "mark"),
             *(Column(t, lambda r, k=k: r["cells"][k], lambda c: f"{c[0]} / {c[1]:.1f} / {c[2]:.3f}")
               for k, t in enumerate(("0-0.15 m", "0.15-0.3 m", "0.3-1 m", "1-3 m")))], prow)
        lines.append("")
    else:
        lines += [f"Argoverse 2 data not found at {AV2}: skipped.", ""]
    if NUS.exists():
        lines += ["## nuScenes keyframe (singapore-onenorth, 32-beam lidar) against the drivable-area map", "",
                  ]
        nus_rows = []
        for k, (tag, opts) in enumerate(AV2_VARIANTS.items()):
            r, p = bench_nuscenes(opts)
            if k == 0:
                pics.update(p)
            nus_rows.append(dict(r, config=tag.strip(", ") or "default"))
        lines += _common.markdown_table([Column("front end", "config"), *SURFACE_COLUMNS], nus_rows)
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
