"""Camera IPM, camera segmentation and context-aware fusion: real keyframe + simulated towns.

Writes ``eval/results/camera.md`` and the pictures under ``eval/camera/``.

    .venv/bin/python eval/bench_camera.py [--poses 6] [--town-seed 3]

Real data (nuScenes keyframe in ``$BEVCLASSIC_DATA/nuscenes-onenorth-0061``):
lidar -> camera projection check, each camera's IPM and the blended mosaic, and the
road-surface IoU of camera / lidar / fused BEVs against the drivable-area map at the
ground-truth pose. Simulated: per-class IoU of lidar-only, camera-only and fused
BEVs per context (day, night, rain), the same poses rendered in every context.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bevclassic.camera.ipm import ipm_mosaic  # noqa: E402
from bevclassic.camera.occupancy import ground_occupancy  # noqa: E402
from bevclassic.camera.rig import nuscenes_rig, read_image  # noqa: E402
from bevclassic.geometry import EgoFrame, Pose2D  # noqa: E402
from bevclassic.raster import CLASSES, render_query  # noqa: E402
from bevclassic.stages import SensorInput  # noqa: E402
from bevclassic.viz import colorize, save_rgb  # noqa: E402

DATA = Path(os.environ.get("BEVCLASSIC_DATA", REPO.parent / "shared" / "data"))
KEYFRAME = DATA / "nuscenes-onenorth-0061"
PICS = REPO / "eval" / "camera"
EVAL_CLASSES = ("drivable_area", "ped_crossing", "stop_line", "divider")


def _small(rgb: np.ndarray, size: int) -> np.ndarray:
    import cv2

    h, w = rgb.shape[:2]
    s = size / max(h, w)
    return cv2.resize(rgb, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA)


def _mosaic_rgb(rgb, valid):
    o = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    o[~valid] = (40, 40, 60)
    return o


def iou(pred: np.ndarray, gt: np.ndarray, region: np.ndarray) -> float:
    inter = np.sum(pred & gt & region)
    union = np.sum((pred | gt) & region)
    return float(inter / union) if union else float("nan")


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


def real_keyframe(lines: list[str]) -> None:
    import cv2

    from bevclassic.segmentation.camera import CameraSegmenter
    from bevclassic.segmentation.fusion import FusionSegmenter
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
              "with lidar2cam over those points (closest points move most).", "",
              "| camera | bearing (deg) | rotation residual (deg) | translation residual (m) | dt (ms) "
              "| implied ego speed (m/s) | lidar points in image | max pixel diff |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in projection_check(rig):
        lines.append(f"| {r['camera']} | {r['bearing_deg']:.1f} | {r['rot_deg']:.3f} | {r['trans_m']:.3f} "
                     f"| {r['dt_ms']:.1f} | {r['speed']:.2f} | {r['in_image']} | {r['px_diff']:.1f} |")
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
    fused = FusionSegmenter(FusionSegmenter.Config()).run(inputs)
    t_fus = time.process_time() - t0
    pose = Pose2D.from_matrix(rig["ego2global"])
    vmap = read_geojson(KEYFRAME / "maps" / "onenorth_drivable_area.json")
    gt = render_vector_query(vmap, pose, frame, classes=("drivable_area",))
    g = gt.layers[0] >= 0.5
    rows = [("camera only", cam_only.bev), ("lidar only", fused.lidar), ("fused", fused.bev)]
    lines += ["### Road surface vs the nuScenes drivable-area map at the ground-truth pose", "",
              "IoU of drivable_area (evidence >= 0.5) against the map layer; `own` = over the pixels",
              "that raster observed, `camera area` = over the pixels the camera observed (all three",
              "judged on the same ground).", "",
              "| BEV | observed px | IoU (own) | IoU (camera area) |", "|---|---:|---:|---:|"]
    cam_area = cam_only.bev.valid & gt.valid
    for name, b in rows:
        if b is None:
            continue
        p = b.layer("drivable_area") >= 0.5
        lines.append(f"| {name} | {int(b.valid.sum())} | {iou(p, g, b.valid & gt.valid):.3f} | "
                     f"{iou(p & b.valid, g, cam_area):.3f} |")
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


def _localize_all(records, town, poses, *, seed: int) -> dict:
    """R@1m / R@2m per context and BEV source with the default localizer on each BEV."""
    from bevclassic.grid import SearchGrid
    from bevclassic.localizer import Localizer
    from bevclassic.protocol import perturbed_window

    loc = Localizer({"segmenter": {"name": "query"}})
    rng = np.random.default_rng(seed + 99)
    errors: dict = {}
    cpu = []
    for k, pose in enumerate(poses):
        wb = perturbed_window(pose.xy, rng, map_bounds=town.frame.bounds)
        window = town.map.crop(wb)
        grid = SearchGrid(window.frame.bounds, 10)
        index = loc.prepare(window, grid)
        for rec in records:
            if rec["pose"] != k:
                continue
            for name in ("lidar", "camera", "fused"):
                t0 = time.process_time()
                res = loc.localize(SensorInput(sensors={}, context={}, query=rec[name]), window, grid,
                                   index=index)
                cpu.append(time.process_time() - t0)
                err = pose.distance(res.pose) if res.ok and res.pose is not None else float("inf")
                errors.setdefault((rec["ctx"], name), []).append(err)
    return {"errors": errors, "cpu": cpu}


def simulated(lines: list[str], *, poses: int, town_seed: int, localize: bool) -> None:
    import cv2

    from bevclassic.camera.simulate import simulate_cameras, write_camera_files
    from bevclassic.lidar import simulate_sweep
    from bevclassic.segmentation.camera import CameraSegmenter
    from bevclassic.segmentation.fusion import FusionSegmenter
    from bevclassic.synth import make_town, sample_drive_pose

    town = make_town(town_seed, size_m=500.0)
    rng = np.random.default_rng(town_seed)
    frame = EgoFrame.square(100.0, 0.5)
    fusion = FusionSegmenter(FusionSegmenter.Config())
    camera = CameraSegmenter(CameraSegmenter.Config())
    pose_list = [sample_drive_pose(town, rng) for _ in range(poses)]
    records, pics = [], {}
    t_all = time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for k, pose in enumerate(pose_list):
            gt = render_query(town.map, pose, frame)
            for ctx, (night, rain) in CONTEXTS.items():
                srng = np.random.default_rng(1000 * k + len(ctx))
                cloud = simulate_sweep(town, pose, rain=rain, rng=srng)
                sid = f"p{k}_{ctx}"
                np.save(root / f"{sid}_lidar.npy", np.column_stack([cloud.xyz, cloud.intensity]).astype(np.float32))
                shots = simulate_cameras(town, pose, night=night, rain=rain, rng=srng)
                cams = write_camera_files(root, sid, shots)
                inputs = SensorInput(sensors={"lidar": f"{sid}_lidar.npy", "lidar_format": "npy",
                                              "T_ego_lidar": np.eye(4).tolist(), "cameras": cams},
                                     context={"night": night, "rain": rain}, root=root)
                out = fusion.run(inputs)
                cam = camera.run(inputs)
                records.append({"pose": k, "ctx": ctx, "lidar": out.lidar, "camera": cam.bev, "fused": out.bev,
                                "gt": gt})
                if k == 0:
                    pics[ctx] = (shots, out, cam, gt)
    t_sim = time.process_time() - t_all
    lines += ["## Simulated town (lidar + six cameras, same poses in every context)", "",
              f"Town seed {town_seed} (500 m, organic), {poses} drive poses x 3 contexts. IoU per class",
              "(evidence >= 0.5), pooled over the poses (sum of intersections / sum of unions), judged",
              "on the pixels the fused BEV observed (a sensor's unobserved pixels count as 'absent', so",
              "the camera's 35 m range costs it recall). 'camera' is the camera-only segmenter (no",
              "lidar masking or seed); the fused BEV uses the lidar-masked, lidar-seeded camera.", ""]
    head = "| context | BEV | " + " | ".join(EVAL_CLASSES) + " | mean |"
    lines += [head, "|" + "---|" * (len(EVAL_CLASSES) + 3)]
    for ctx in CONTEXTS:
        for name in ("lidar", "camera", "fused"):
            vals = []
            for c in EVAL_CLASSES:
                inter = union = 0
                for r in records:
                    if r["ctx"] != ctx:
                        continue
                    region = r["fused"].valid & r["gt"].valid
                    p = (r[name].layer(c) >= 0.5) & r[name].valid
                    g = r["gt"].layer(c) >= 0.5
                    inter += int(np.sum(p & g & region))
                    union += int(np.sum((p | g) & region))
                vals.append(inter / union if union else float("nan"))
            lines.append(f"| {ctx} | {name} | " + " | ".join(f"{v:.3f}" for v in vals)
                         + f" | {np.nanmean(vals):.3f} |")
    lines += ["", f"CPU time: {t_sim:.0f} s for simulation + segmentation of the {3 * poses} samples.", ""]
    if localize:
        t0 = time.process_time()
        L = _localize_all(records, town, pose_list, seed=town_seed)
        lines += ["### Localization from the raw simulated sensors", "",
                  "Default localizer (pyramid retrieval + correlation alignment, 1 frame) on each BEV, in a",
                  "500 m window drawn by the paper's rule (offset up to +-200 m), heading unknown. A",
                  "declined or failed estimate is a miss.", "",
                  "| context | BEV | n | R@1m | R@2m | R@5m |", "|---|---|---:|---:|---:|---:|"]
        for ctx in list(CONTEXTS) + ["overall"]:
            for name in ("lidar", "camera", "fused"):
                errs = [e for (c, n), v in L["errors"].items() for e in v
                        if n == name and (c == ctx or ctx == "overall")]
                e = np.array(errs)
                lines.append(f"| {ctx} | {name} | {len(e)} | {np.mean(e <= 1):.3f} | {np.mean(e <= 2):.3f} "
                             f"| {np.mean(e <= 5):.3f} |")
        lines += ["", f"Localizer CPU per query: median {1e3 * np.median(L['cpu']):.0f} ms (process_time, "
                  f"one core); whole localization part {time.process_time() - t0:.0f} s.", ""]
    rows = []
    for ctx, (shots, out, cam, gt) in pics.items():
        rows.append(np.hstack([_small(s.image, 160) for s in shots]))
    save_rgb(PICS / "sim_cameras_day_night_rain.png", np.vstack(rows))
    rows = []
    for ctx, (shots, out, cam, gt) in pics.items():
        m = _small(_mosaic_rgb(out.camera.ipm.rgb, out.camera.ipm.valid), 200)
        cv2.putText(m, ctx, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
        rows.append(np.hstack([m] + [colorize(b.layers, b.classes, b.valid)
                                     for b in (cam.bev, out.lidar, out.bev, gt)]))
    save_rgb(PICS / "sim_mosaic_camera_lidar_fused_truth.png", np.vstack(rows))
    lines += ["Pictures: `eval/camera/sim_cameras_day_night_rain.png` (the six cameras per context),",
              "`eval/camera/sim_mosaic_camera_lidar_fused_truth.png` (lidar-masked mosaic | camera only |",
              "lidar | fused | truth), first pose.", ""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=6)
    ap.add_argument("--town-seed", type=int, default=3)
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--no-localize", action="store_true", help="skip the localization table")
    ap.add_argument("--out", default=str(REPO / "eval" / "results" / "camera.md"))
    args = ap.parse_args(argv)
    cmd = "  .venv/bin/python eval/bench_camera.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = ["# Camera IPM, camera segmentation and context-aware fusion", "",
             "Reproduce:", "", "```", cmd.rstrip(), "```", ""]
    real_keyframe(lines)
    if not args.skip_sim:
        simulated(lines, poses=args.poses, town_seed=args.town_seed, localize=not args.no_localize)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
