"""Camera IPM, camera segmentation and context-aware fusion: real keyframe + simulated towns.

Writes ``eval/results/camera.md`` and the pictures under ``eval/camera/``.

    .venv/bin/python eval/bench_camera.py [--poses 30] [--town-seed 3] [--workers 2]
    .venv/bin/python eval/bench_camera.py --calibrate 5,6,7 --poses 20   # the fusion's evidence tables

Real data (nuScenes keyframe in ``$BEVCLASSIC_DATA/nuscenes-onenorth-0061``):
lidar -> camera projection check, each camera's IPM and the blended mosaic, and the
road-surface IoU of camera / lidar / fused BEVs against the drivable-area map at the
ground-truth pose. Simulated: per-class IoU of lidar-only, camera-only and fused
BEVs per context (day, night, rain), the same poses rendered in every context.
``--calibrate`` instead measures, on tuning towns, what each fused input's "present" /
"absent" reading is worth (the ``FusionSegmenter.Config`` tables) and writes
``eval/results/camera_calibration.md``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from bevclassic.camera.ipm import ipm_mosaic
from bevclassic.camera.rig import nuscenes_rig, read_image
from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.metrics import iou
from bevclassic.raster import CLASSES, render_query
from bevclassic.stages import SensorInput
from bevclassic.viz import colorize, save_rgb

import _common
from _common import REPO, Column

DATA = Path(os.environ.get("BEVCLASSIC_DATA", REPO.parent / "shared" / "data"))
KEYFRAME = DATA / "nuscenes-onenorth-0061"
PICS = REPO / "eval" / "camera"
EVAL_CLASSES = ("drivable_area", "walkway", "ped_crossing", "stop_line", "divider")


def _small(rgb: np.ndarray, size: int) -> np.ndarray:
    import cv2

    h, w = rgb.shape[:2]
    s = size / max(h, w)
    return cv2.resize(rgb, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA)


def _mosaic_rgb(rgb, valid):
    o = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    o[~valid] = (40, 40, 60)
    return o


# --- real keyframe ------------------------------------------------------------------------
def projection_check(rig: dict) -> list[dict]:
    """lidar -> ego -> camera (cam2ego inverse) against the given lidar2cam, per camera."""
    pts = np.fromfile(rig["lidar_file"], np.float32).reshape(-1, 5)[:, :3].astype(float)
    ego = pts @ rig["lidar2ego"][:3, :3].T + rig["lidar2ego"][:3, 3]
    rows = []
    for name, cam in rig["cameras"].items():
        uv_a, d_a = cam.project(ego)
        L = rig["lidar2cam"][name]
        pc = pts @ L[:3, :3].T + L[:3, 3]
        z = np.where(pc[:, 2] > 1e-9, pc[:, 2], 1e-9)
        uv_b = (pc @ cam.K.T)[:, :2] / z[:, None]
        ins = cam.in_image(uv_a, d_a) & (d_a > 1.0)
        chain = cam.T_cam_ego @ rig["lidar2ego"]
        D = np.linalg.inv(chain) @ L  # identity when both agree
        rot = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
        dt = abs(rig["timestamps"][name] - rig["lidar_timestamp"])
        rows.append({"camera": name, "matrix_diff": float(np.abs(chain - L).max()), "rot_deg": rot,
                     "trans_m": float(np.linalg.norm(D[:3, 3])), "dt_ms": 1e3 * dt,
                     "speed": float(np.linalg.norm(D[:3, 3]) / dt) if dt > 1e-4 else float("nan"),
                     "px_diff": float(np.abs(uv_a[ins] - uv_b[ins]).max()) if ins.any() else float("nan"),
                     "in_image": int(ins.sum()), "bearing_deg": float(np.degrees(cam.yaw))})
    return rows


def lidar_overlay(rig: dict) -> np.ndarray:
    import cv2

    cam = rig["cameras"]["CAM_FRONT"]
    img = read_image(rig["files"]["CAM_FRONT"]).copy()
    pts = np.fromfile(rig["lidar_file"], np.float32).reshape(-1, 5)[:, :3].astype(float)
    ego = pts @ rig["lidar2ego"][:3, :3].T + rig["lidar2ego"][:3, 3]
    uv, d = cam.project(ego)
    ok = cam.in_image(uv, d) & (d > 1.0)
    col = cv2.applyColorMap(np.clip(255 - d[ok] * 6, 0, 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_JET)
    for (u, v), c in zip(uv[ok].astype(int), col[:, 0, ::-1]):
        cv2.circle(img, (int(u), int(v)), 3, tuple(int(x) for x in c), -1)
    return _small(img, 480)


def real_keyframe(lines: list[str], fusion_options: dict | None = None) -> None:
    import cv2

    from bevclassic.segmentation.camera import CameraSegmenter
    from bevclassic.vector.geojson import read_geojson
    from bevclassic.vector.rasterize import render_vector_query

    calib = KEYFRAME / "sample" / "calib_pose.json"
    if not calib.is_file():
        lines += ["## Real nuScenes keyframe", "", f"skipped: {calib} not found", ""]
        return
    rig = nuscenes_rig(calib)
    meta = json.loads(calib.read_text())
    rig["timestamps"] = {n: float(c["timestamp_s"]) for n, c in meta["cameras"].items()}
    rig["lidar_timestamp"] = float(meta["timestamp_s"])
    lines += ["## Real nuScenes keyframe (scene-0061, singapore-onenorth)", "",
              "### Lidar -> camera projection check", "",
              "lidar2ego then ego->cam (inverse of cam2ego) against the file's lidar2cam. The residual",
              "`inv(chain) @ lidar2cam` is a pure translation whose length grows with the time between",
              "the camera's and the lidar's timestamps: mmdetection3d's lidar2cam goes through the",
              "global frame with the ego pose at each sensor's own time, so the residual is the ego",
              "motion (the implied ego speed is the same for every camera). Points: depth > 1 m",
              "landing inside the 1600 x 900 image with our chain; pixel diff = largest disagreement",
              "with lidar2cam over those points (closest points move most).", ""]
    lines += _common.markdown_table(
        [Column("camera", "camera"), Column("bearing (deg)", "bearing_deg", ".1f", "right"),
         Column("rotation residual (deg)", "rot_deg", ".3f", "right"),
         Column("translation residual (m)", "trans_m", ".3f", "right"), Column("dt (ms)", "dt_ms", ".1f", "right"),
         Column("implied ego speed (m/s)", "speed", ".2f", "right"),
         Column("lidar points in image", "in_image", None, "right"),
         Column("max pixel diff", "px_diff", ".1f", "right")], projection_check(rig))
    save_rgb(PICS / "nuscenes_lidar_on_cam_front.png", lidar_overlay(rig))
    lines += ["", "Overlay: `eval/camera/nuscenes_lidar_on_cam_front.png` (colour = depth).", ""]

    # a dataset-format sensors entry pointing at the real files (nothing copied)
    sensors = {"lidar": str(rig["lidar_file"]), "lidar_format": "nuscenes_bin",
               "T_ego_lidar": rig["lidar2ego"].tolist(),
               "cameras": [{"name": n, "image": str(rig["files"][n]), "K": c.K.tolist(),
                            "T_ego_cam": c.T_ego_cam.tolist()} for n, c in rig["cameras"].items()]}
    inputs = SensorInput(sensors=sensors, context={"night": False, "rain": False}, root="/")
    frame = EgoFrame.square(100.0, 0.5)
    t0 = time.process_time()
    cam_only = CameraSegmenter(CameraSegmenter.Config()).run(inputs)
    t_cam = time.process_time() - t0
    t0 = time.process_time()
    from bevclassic.registry import create

    fused = create("segmenter", "fusion", fusion_options or {}).run(inputs)
    t_fus = time.process_time() - t0
    pose = Pose2D.from_matrix(rig["ego2global"])
    vmap = read_geojson(KEYFRAME / "maps" / "onenorth_drivable_area.json")
    gt = render_vector_query(vmap, pose, frame, classes=("drivable_area",))
    g = gt.layers[0] >= 0.5
    rows = [("camera only", cam_only.bev), ("lidar only", fused.lidar), ("fused", fused.bev)]
    lines += ["### Road surface vs the nuScenes drivable-area map at the ground-truth pose", "",
              "IoU of drivable_area (evidence >= 0.5) against the map layer; `own` = over the pixels",
              "that raster observed, `camera area` = over the pixels the camera observed (all three",
              "judged on the same ground).", ""]
    cam_area = cam_only.bev.valid & gt.valid
    surface = []
    for name, b in rows:
        if b is None:
            continue
        p = b.layer("drivable_area") >= 0.5
        surface.append((name, int(b.valid.sum()), iou(p, g, b.valid & gt.valid), iou(p & b.valid, g, cam_area)))
    lines += _common.markdown_table([Column("BEV"), Column("observed px", align="right"),
                                     Column("IoU (own)", fmt=".3f", align="right"),
                                     Column("IoU (camera area)", fmt=".3f", align="right")], surface)
    lines += ["", f"CPU time (one core, process_time): camera segmenter {t_cam:.2f} s, fusion (lidar + "
              f"camera) {t_fus:.2f} s.", ""]
    # pictures
    views = fused.camera.ipm.views
    plain = ipm_mosaic(cam_only.images, [v.camera for v in views], frame)
    tiles = []
    for v in plain.views:
        t = _small(_mosaic_rgb(v.rgb, v.valid)[160:640, 160:640], 200)
        cv2.putText(t, v.camera.name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1)
        tiles.append(t)
    save_rgb(PICS / "nuscenes_ipm_per_camera.png", np.vstack([np.hstack(tiles[:3]), np.hstack(tiles[3:])]))
    save_rgb(PICS / "nuscenes_ipm_blend_raw.png", _small(_mosaic_rgb(plain.rgb, plain.valid), 400))
    save_rgb(PICS / "nuscenes_ipm_blend_lidar_masked.png",
             _small(_mosaic_rgb(fused.camera.ipm.rgb, fused.camera.ipm.valid), 400))
    panel = [colorize(b.layers, b.classes, b.valid) for _, b in rows if b is not None]
    panel.append(colorize(gt.layers, gt.classes, gt.valid))
    save_rgb(PICS / "nuscenes_bev_camera_lidar_fused_map.png",
             np.hstack([np.kron(p, np.ones((2, 2, 1), np.uint8)) for p in panel]))
    lines += ["Pictures (`eval/camera/`): `nuscenes_ipm_per_camera.png` (each camera's IPM, central 60 m,",
              "no lidar masking),",
              "`nuscenes_ipm_blend_raw.png` (six cameras blended, no lidar), `nuscenes_ipm_blend_lidar_masked.png`",
              "(lidar-occupied cells and their shadows removed), `nuscenes_bev_camera_lidar_fused_map.png`",
              "(camera | lidar | fused | map).", ""]


# --- simulated towns ------------------------------------------------------------------------
CONTEXTS = {"day": (False, False), "night": (True, False), "rain": (False, True)}
SOURCES = ("lidar", "camera", "fused")
_W: dict = {}  # per worker process: the town, the segmenters and the localizer


def _init_worker(town_seed: int, fusion_options: dict, localizer_options: dict) -> None:
    import cv2

    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.registry import create

    _common.setup_process()  # timings are per core, and the pool owns the cores
    _, loc_cfg = resolve("fast", localizer_options)
    _W.update(town=_common.town(town_seed, size_m=500.0), seed=town_seed,
              fusion=create("segmenter", "fusion", fusion_options),
              camera=create("segmenter", "camera", fusion_options.get("camera", {})),
              localizer=Localizer(loc_cfg))


def _pose_task(job: tuple) -> dict:
    """Simulate one pose in every context, segment, score IoU and localize each BEV.

    The search window is drawn once per pose (same for the three contexts and sources),
    each context's sensors from their own seeded stream, so a rerun gives the same table.
    Streams: ``default_rng([town seed, 99, k])`` the window, ``[seed, 7, k]`` the history,
    ``[seed, k, len(context name)]`` each context's sensors.
    """
    from bevclassic.camera.simulate import simulate_cameras, write_camera_files
    from bevclassic.lidar import simulate_sweep
    from bevclassic.lidar.simulate import write_sensor_files
    from bevclassic.synth.poses import odometry_rel_poses, trajectory_back

    k, pose, frames, keep_pictures, localize = job
    town, seed, loc = _W["town"], _W["seed"], _W["localizer"]
    frame = EgoFrame.square(100.0, 0.5)
    t0 = time.process_time()
    gt = render_query(town.map, pose, frame)
    sw = _common.draw_window(town, pose, np.random.default_rng([seed, 99, k]))
    window, grid = sw.crop, sw.grid
    index = loc.prepare(window, grid) if localize else None
    out = {"k": k, "iou": {}, "err": {}, "yaw_err": {}, "cpu_loc": [], "pictures": None, "confusion": {}}
    earlier = []
    if frames > 1:
        hrng = np.random.default_rng([seed, 7, k])
        earlier = trajectory_back(town, pose, frames - 1, 5.0, hrng)
        rel = odometry_rel_poses(pose, earlier, hrng)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for ctx, (night, rain) in CONTEXTS.items():
            srng = np.random.default_rng([seed, k, len(ctx)])
            cloud = simulate_sweep(town, pose, rain=rain, rng=srng)
            history = [(simulate_sweep(town, p, rain=rain, rng=srng), rp) for p, rp in zip(earlier, rel)] \
                if earlier else ()
            sid = f"p{k}_{ctx}"
            sensors = write_sensor_files(root, sid, cloud, history=history)
            shots = simulate_cameras(town, pose, night=night, rain=rain, rng=srng)
            sensors["cameras"] = write_camera_files(root, sid, shots)
            inputs = SensorInput(sensors=sensors, context={"night": night, "rain": rain}, root=root)
            fused = _W["fusion"].run(inputs)
            cam = _W["camera"].run(inputs)
            bevs = {"lidar": fused.lidar.with_classes(CLASSES), "camera": cam.bev, "fused": fused.bev}
            # confusion counts of each fused input on its own observed ground (--calibrate)
            inputs_seen = {"lidar": bevs["lidar"], "camera": fused.camera.bev, "camera_shadow": fused.camera_shadow}
            for name, b in inputs_seen.items():
                if b is None:
                    continue
                seen = b.valid & gt.valid
                for c in CLASSES:
                    p, g = b.layer(c) >= 0.5, gt.layer(c) >= 0.5
                    out["confusion"][(ctx, name, c)] = np.array(
                        [np.sum(p & g & seen), np.sum(~p & g & seen), np.sum(p & ~g & seen), np.sum(~p & ~g & seen)])
            # IoU counts on the pixels the fused BEV observed (one region for all three)
            region = fused.bev.valid & gt.valid
            for name, b in bevs.items():
                for c in EVAL_CLASSES:
                    p = (b.layer(c) >= 0.5) & b.valid
                    g = gt.layer(c) >= 0.5
                    out["iou"][(ctx, name, c)] = (int(np.sum(p & g & region)), int(np.sum((p | g) & region)))
                out["iou"][(ctx, name, "observed")] = (int(b.valid.sum()), 1)
            for name, b in (bevs.items() if localize else ()):
                t1 = time.process_time()
                res = loc.localize(SensorInput(sensors={}, context={}, query=b), window, grid, index=index)
                out["cpu_loc"].append(time.process_time() - t1)
                ok = res.ok and res.pose is not None
                out["err"][(ctx, name)] = pose.distance(res.pose) if ok else float("inf")
                out["yaw_err"][(ctx, name)] = (abs(math.degrees(math.remainder(res.pose.yaw - pose.yaw, 2 * math.pi)))
                                               if ok else float("inf"))
            if keep_pictures:
                pics = out["pictures"] or {}
                pics[ctx] = ([_small(s.image, 160) for s in shots],
                             _small(_mosaic_rgb(fused.camera.ipm.rgb, fused.camera.ipm.valid), 200),
                             [colorize(b.layers, b.classes, b.valid) for b in (cam.bev, fused.lidar, fused.bev, gt)])
                out["pictures"] = pics
    out["cpu_total"] = time.process_time() - t0
    return out


def _binom_p(wins: int, losses: int) -> float:
    """Two-sided sign test on the discordant pairs (exact binomial, p = 0.5)."""
    n = wins + losses
    if n == 0:
        return 1.0
    from scipy.stats import binomtest

    return float(binomtest(wins, n, 0.5).pvalue)


def run_poses(*, poses: int, town_seed: int, localize: bool, workers: int = 1, frames: int = 1,
              fusion_options: dict | None = None, localizer_options: dict | None = None) -> tuple[list, float]:
    """Every pose of one town in every context (see :func:`_pose_task`); results by pose, wall s.

    The poses come from one stream, ``default_rng(town seed)``, in turn.
    """
    town = _common.town(town_seed, size_m=500.0)
    rng = np.random.default_rng(town_seed)
    pose_list = [_common.draw_pose(town, rng) for _ in range(poses)]
    jobs = [(k, p, frames, k == 0, localize) for k, p in enumerate(pose_list)]
    t_wall = time.time()
    results = list(_common.pool_map(_pose_task, jobs, workers, initializer=_init_worker,
                                    initargs=(town_seed, fusion_options or {}, localizer_options or {})))
    return results, time.time() - t_wall


FUSED_INPUTS = ("lidar", "camera", "camera_shadow")
TABLE_CLASSES = ("drivable_area", "walkway", "ped_crossing", "stop_line", "divider")
#: the fusion's evidence tables: (LLR+ / LLR-) per context, input and class
EVIDENCE_COLUMNS = [Column("context"), Column("input"), *(Column(c, align="right") for c in TABLE_CLASSES)]


def calibrate(lines: list[str], *, poses: int, town_seeds: list[int], workers: int, frames: int,
              fusion_options: dict) -> None:
    """Measure each fused input's (LLR+, LLR-) per context and class on tuning towns."""
    from bevclassic.segmentation.fusion import likelihood_ratios

    total: dict = {}
    for seed in town_seeds:
        results, _ = run_poses(poses=poses, town_seed=seed, localize=False, workers=workers, frames=frames,
                               fusion_options=fusion_options)
        for r in results:
            for key, c in r["confusion"].items():
                total[key] = total.get(key, 0) + c
    lines += ["## Evidence tables measured on tuning towns", "",
              f"Town seeds {', '.join(map(str, town_seeds))} (500 m, organic), {poses} drive poses each x 3 "
              "contexts. Each input of the fusion is scored on the ground it observed (reading =",
              "evidence >= 0.5 against the map at the true pose): `LLR+ = log(TPR / FPR)`, "
              "`LLR- = log((1 - TPR) / (1 - FPR))`",
              "(Laplace-smoothed; `0 / 0` = fewer than 50 true pixels or 20 'present' readings). "
              "These are the",
              "defaults of `FusionSegmenter.Config` (`camera` = lidar-masked camera, `camera_shadow` = "
              "unmasked camera on the",
              "ground the mask removed). TPR / FPR in brackets.", ""]
    table = []
    for ctx in CONTEXTS:
        for name in FUSED_INPUTS:
            cells = []
            for c in TABLE_CLASSES:
                cnt = total.get((ctx, name, c))
                if cnt is None:
                    cells.append("-")
                    continue
                tp, fn, fp, tn = (float(x) for x in cnt)
                pos, neg = likelihood_ratios(cnt)
                cells.append(f"{pos:+.2f} / {neg:+.2f} ({tp / max(tp + fn, 1):.2f}, {fp / max(fp + tn, 1):.3f})")
            table.append((ctx, name, *cells))
    lines += _common.markdown_table(EVIDENCE_COLUMNS, table)
    lines += [""]
    for ctx in CONTEXTS:
        for name in FUSED_INPUTS:
            vals = {c: likelihood_ratios(total[(ctx, name, c)]) for c in CLASSES if (ctx, name, c) in total}
            lines.append(f"    {ctx}.{name}: " + ", ".join(f"{c}=({p:.2f}, {n:.2f})" for c, (p, n) in vals.items()))
    lines += [""]


def simulated(lines: list[str], *, poses: int, town_seed: int, localize: bool, workers: int = 1,
              frames: int = 1, fusion_options: dict | None = None,
              localizer_options: dict | None = None) -> None:
    import cv2

    from bevclassic.registry import create

    fusion_options = fusion_options or {}
    localizer_options = localizer_options or {}
    results, t_wall = run_poses(poses=poses, town_seed=town_seed, localize=localize, workers=workers,
                                frames=frames, fusion_options=fusion_options, localizer_options=localizer_options)
    n_samples = 3 * poses
    cpu = sum(r["cpu_total"] for r in results)
    weights = create("segmenter", "fusion", fusion_options).config
    lines += ["## Simulated town (lidar + six cameras, same poses in every context)", "",
              f"Town seed {town_seed} (500 m, organic), {poses} drive poses x 3 contexts = {n_samples} samples;",
              f"lidar: {'one sweep' if frames == 1 else f'{frames} sweeps accumulated (5 m apart, odometry with drift)'};",
              "cameras: the current frame. Fusion options: "
              + (f"`{json.dumps(fusion_options)}`" if fusion_options else "defaults") + "; localizer: `fast`"
              + (f" with `{json.dumps(localizer_options)}`" if localizer_options else "") + ".", "",
              "Evidence tables used (`FusionSegmenter.Config`, `(LLR+, LLR-)` per input and class, "
              f"measured on towns 5-7, see `camera_calibration.md`; min_evidence {weights.min_evidence}, "
              f"camera quality {'on' if weights.camera_quality else 'off'}, camera_shadow "
              f"{'on' if weights.camera_shadow else 'off'}):", ""]
    lines += _common.markdown_table(EVIDENCE_COLUMNS, [
        (ctx, name, *(f"{t.get(c)[0]:+.2f} / {t.get(c)[1]:+.2f}" for c in TABLE_CLASSES))
        for ctx in ("day", "night", "rain", "night_rain") for name in FUSED_INPUTS
        for t in (getattr(getattr(weights, ctx), name),)])
    lines += [""] + ["Fusion rule: per class, the sum of the inputs' `LLR+` (where the input says present) or", '`LLR-` (absent), linear in its evidence. The camera inputs are scaled per pixel by a quality', "measured from the images (signal-to-noise over each image's own noise estimate, and viewing", 'distance). A pixel is valid where some class reaches |log-odds| >= min_evidence, and the fused', "evidence there is the posterior (flat prior). So the night camera's road (+0.34 / -0.38) alone", 'decides nothing, and the night BEV falls back to the lidar.'] + (
        [f"Where the lidar observed the ground the camera's road reading counts at most "
         f"{weights.camera_road_cap:g} log-odds", "either way, so the lidar decides the road surface it measured."]
        if weights.camera_road_cap is not None else []) + ["See `camera_notes.md`, rounds 3 and 3b."]
    lines += ["", "### Per-class IoU", "",
              "IoU per class (evidence >= 0.5), pooled over the poses (sum of intersections / sum of",
              "unions), judged on the pixels the fused BEV observed (a sensor's unobserved pixels count",
              "as 'absent', so the camera's 35 m range costs it recall). 'camera' is the camera-only",
              "segmenter (no lidar masking or seed); the fused BEV uses the lidar-masked, lidar-seeded",
              "camera" + (" (and the unmasked one on the ground the mask removed)" if weights.camera_shadow else "")
              + ". Fused evidence is graded",
              "(a posterior), so a weak 'yes' counts at the 0.5 cut. 'observed' = mean valid pixels",
              "per sample (of 40,000).", ""]
    iou_rows = []
    for ctx in CONTEXTS:
        for name in SOURCES:
            vals = []
            for c in EVAL_CLASSES:
                inter = sum(r["iou"][(ctx, name, c)][0] for r in results)
                union = sum(r["iou"][(ctx, name, c)][1] for r in results)
                vals.append(inter / union if union else float("nan"))
            obs = np.mean([r["iou"][(ctx, name, "observed")][0] for r in results])
            iou_rows.append((ctx, name, *vals, np.nanmean(vals), obs))
    lines += _common.markdown_table([Column("context"), Column("BEV"),
                                     *(Column(c, fmt=".3f") for c in EVAL_CLASSES),
                                     Column("mean", fmt=".3f"), Column("observed", fmt=".0f")], iou_rows)
    lines += ["", f"CPU time (process_time, summed over the workers): {cpu:.0f} s for {n_samples} samples "
              f"({cpu / n_samples:.1f} s per sample: simulation, segmentation, 3 localizations); "
              f"wall {t_wall:.0f} s on {workers} worker(s).", ""]
    if localize:
        lines += ["### Localization from the raw simulated sensors", "",
                  "Each BEV localized by the `fast` localizer (pyramid retrieval + correlation alignment,",
                  "1 frame) in a 500 m window drawn by the paper's rule (offset up to +-200 m, one window per",
                  "pose shared by the three contexts and sources), heading unknown. A declined or failed",
                  "estimate is a miss.", ""]

        def errs(ctx, name, table="err"):
            return np.array([v for r in results for (c, n), v in r[table].items()
                             if n == name and (c == ctx or ctx == "overall")])
        loc_rows = []
        for ctx in list(CONTEXTS) + ["overall"]:
            for name in SOURCES:
                e, ye = errs(ctx, name), errs(ctx, name, "yaw_err")
                loc_rows.append((ctx, name, len(e), np.mean(e <= 1), np.mean(e <= 2), np.mean(e <= 5),
                                 np.mean((e <= 2) & (ye <= 2))))
        lines += _common.markdown_table([Column("context"), Column("BEV"), Column("n", align="right"),
                                         *(Column(t, fmt=".3f", align="right")
                                           for t in ("R@1m", "R@2m", "R@5m", "R@2m & 2 deg"))], loc_rows)
        lines += ["", "Paired comparison on the same samples (within 2 m): `fused only` = fused right and the",
                  "other BEV wrong, `other only` = the reverse; p = two-sided sign test on those discordant",
                  "pairs (exact binomial).", ""]
        paired = []
        for ctx in list(CONTEXTS) + ["overall"]:
            f = errs(ctx, "fused") <= 2
            for other in ("lidar", "camera"):
                o = errs(ctx, other) <= 2
                w, l = int(np.sum(f & ~o)), int(np.sum(o & ~f))
                paired.append((ctx, other, int(np.sum(f & o)), w, l, int(np.sum(~f & ~o)), _binom_p(w, l)))
        lines += _common.markdown_table(
            [Column("context"), Column("fused vs"),
             *(Column(t, align="right") for t in ("both right", "fused only", "other only", "both wrong")),
             Column("p", fmt=".3f", align="right")], paired)
        cpu_loc = [c for r in results for c in r["cpu_loc"]]
        lines += ["", f"Localizer CPU per query: median {1e3 * np.median(cpu_loc):.0f} ms (process_time, one core).",
                  ""]
    pics = results[0]["pictures"]
    save_rgb(PICS / "sim_cameras_day_night_rain.png", np.vstack([np.hstack(p[0]) for p in pics.values()]))
    rows = []
    for ctx, (_, mosaic, panels) in pics.items():
        m = mosaic.copy()
        cv2.putText(m, ctx, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
        rows.append(np.hstack([m] + panels))
    save_rgb(PICS / "sim_mosaic_camera_lidar_fused_truth.png", np.vstack(rows))
    lines += ["Pictures: `eval/camera/sim_cameras_day_night_rain.png` (the six cameras per context),",
              "`eval/camera/sim_mosaic_camera_lidar_fused_truth.png` (lidar-masked mosaic | camera only |",
              "lidar | fused | truth), first pose.", ""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=30, help="drive poses (each in day, night and rain)")
    ap.add_argument("--town-seed", type=int, default=3)
    ap.add_argument("--calibrate", metavar="SEEDS", default=None,
                    help="instead of the benchmark: measure the fusion's evidence tables on these tuning "
                         "town seeds (e.g. 5,6,7) and write them to --out (default camera_calibration.md); "
                         "the camera_shadow rows need --fusion-set camera_shadow=true")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--no-localize", action="store_true", help="skip the localization table")
    ap.add_argument("--workers", type=int, default=1, help="process pool size for the simulated part")
    ap.add_argument("--frames", type=int, default=1, help="lidar sweeps accumulated per sample")
    ap.add_argument("--fusion-set", action="append", default=[], metavar="KEY=VALUE",
                    help="fusion segmenter option, e.g. --fusion-set night.camera.divider=3.5,-0.1 (LLR+, LLR-)")
    ap.add_argument("--set", dest="localizer_set", action="append", default=[], metavar="KEY=VALUE",
                    help="localizer override on top of the fast preset, e.g. --set retriever.options.peaks=20")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = str(REPO / "eval" / "results" / ("camera_calibration.md" if args.calibrate else "camera.md"))
    if args.calibrate:
        from bevclassic.config import parse_overrides

        lines = _common.header("Fusion evidence tables (camera + lidar, per context)", __file__, argv)
        calibrate(lines, poses=args.poses, town_seeds=[int(x) for x in args.calibrate.split(",")],
                  workers=args.workers, frames=args.frames, fusion_options=parse_overrides(args.fusion_set))
        Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
        print("\n".join(lines))
        return 0
    lines = _common.header("Camera IPM, camera segmentation and context-aware fusion", __file__, argv)
    from bevclassic.config import parse_overrides

    real_keyframe(lines, parse_overrides(args.fusion_set))
    if not args.skip_sim:
        simulated(lines, poses=args.poses, town_seed=args.town_seed, localize=not args.no_localize,
                  workers=args.workers, frames=args.frames, fusion_options=parse_overrides(args.fusion_set),
                  localizer_options=parse_overrides(args.localizer_set))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
