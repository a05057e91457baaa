"""ICP against odometry for accumulating lidar sweeps, on simulated drives.

Writes a markdown table (``--out``)::

    PYTHONPATH=. .venv/bin/python eval/bench_icp.py --towns 100,101,102,103 --per-town 5 \\
        --out eval/results/icp.md                         # held-out towns (the committed table; the defaults)
    PYTHONPATH=. .venv/bin/python eval/bench_icp.py --towns 1,2 --per-town 4 --out /tmp/icp_tune.md

Every sample (one stream, ``default_rng([town seed, i])``, in turn) draws a pose on the road of a synthetic town, its 500 m window (paper rule)
and the ``frames - 1`` earlier poses 5 m apart along the road behind it
(``trajectory_back``); the simulated odometry (``odometry_rel_poses``, the synthetic
datasets' drift model) gives their relative poses with drift. Each sweep is simulated
once (32-beam default sensor, dry), then accumulated four ways on the same sweeps:

* *truth*: the true relative poses;
* *odometry*: the drifted odometry poses;
* *odometry + ICP*: ICP (:func:`bevclassic.lidar.icp.place_sweeps`, ``refine=True``)
  started from the odometry;
* *ICP, no odometry*: ICP alone, as for ``lidar_history`` entries without ``rel_pose``
  (a sweep whose registration fails is left out).

Measured: the error of every earlier sweep's pose against the truth, and R@1m/2m/5m of
the ``lidar`` preset (lidar BEV -> pyramid retriever -> correlation aligner) on each
accumulated cloud, plus the single current sweep for reference.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from bevclassic.geometry import EgoFrame, Pose2D, angle_diff

import _common
from _common import Column

METHODS = ("truth", "odometry", "odometry + ICP", "ICP, no odometry")
FRAME = EgoFrame.square(100.0, 0.5)


def localize_bev(bev, window, grid, localizer):
    """Retrieve + align one ready BEV query (the lidar preset minus its segmenter)."""
    from bevclassic.stages import SensorInput

    class _Given:
        def segment(self, inputs):
            return bev

    localizer.segmenter = _Given()
    return localizer.localize(SensorInput({}, {}), window, grid)


def run(towns, per_town: int, frames: int, step_m: float = 5.0):
    from bevclassic.lidar import LidarBEVConfig, accumulate, lidar_bev, simulate_sweep
    from bevclassic.lidar.icp import place_sweeps
    from bevclassic.localizer import Localizer
    from bevclassic.presets import resolve
    from bevclassic.synth.poses import OdometryNoise, odometry_rel_poses, trajectory_back

    localizer = Localizer(resolve("lidar")[1])
    bev_cfg = LidarBEVConfig()
    pose_err = {m: [] for m in METHODS}  # (k, metres, degrees) per earlier sweep; inf when dropped
    loc_err = {m: [] for m in ("1 sweep",) + METHODS}
    icp_ms = {m: [] for m in METHODS[2:]}
    for town_seed in towns:
        town = _common.town(town_seed, size_m=1000.0)
        for i in range(per_town):
            rng = np.random.default_rng([town_seed, i])
            pose = _common.draw_pose(town, rng)
            window = _common.draw_window(town, pose, rng)
            earlier = trajectory_back(town, pose, frames - 1, step_m, rng)[::-1]  # newest first
            truth = [pose.inverse() @ e for e in earlier]
            odo = odometry_rel_poses(pose, earlier[::-1], rng, OdometryNoise())[::-1]
            clouds = [simulate_sweep(town, p, rng=rng) for p in [pose] + earlier]
            given = {"truth": truth, "odometry": odo}
            placed = {m: [(clouds[0], Pose2D.identity())] + list(zip(clouds[1:], given[m])) for m in given}
            for m, rel, refine in (("odometry + ICP", odo, True), ("ICP, no odometry", [None] * len(odo), False)):
                t0 = time.process_time()
                out, regs = place_sweeps([(clouds[0], None)] + list(zip(clouds[1:], rel)), refine=refine)
                icp_ms[m].append(1000 * (time.process_time() - t0) / max(1, len(rel)))
                placed[m] = out
            for m in METHODS:
                poses = {id(c): p for c, p in placed[m][1:]}
                for k, (c, t) in enumerate(zip(clouds[1:], truth)):
                    p = poses.get(id(c))
                    pose_err[m].append((k + 1, math.inf, math.inf) if p is None else
                                       (k + 1, p.distance(t), math.degrees(abs(angle_diff(p.yaw, t.yaw)))))
            crop, grid = window.crop, window.grid
            for m, sweeps in [("1 sweep", placed["truth"][:1])] + [(m, placed[m]) for m in METHODS]:
                cloud = accumulate(sweeps) if len(sweeps) > 1 else sweeps[0][0]
                bev = lidar_bev(cloud, frame=FRAME, config=bev_cfg).raster.with_classes(crop.classes)
                res = localize_bev(bev, crop, grid, localizer)
                loc_err[m].append(res.pose.distance(pose) if res.ok and res.pose is not None else math.inf)
            print(f"town {town_seed} sample {i}: " + ", ".join(f"{m} {loc_err[m][-1]:.2f} m" for m in loc_err),
                  file=sys.stderr, flush=True)
    return pose_err, loc_err, icp_ms


def table(pose_err, loc_err, icp_ms, args) -> str:
    n = len(next(iter(loc_err.values())))
    lines = _common.header("ICP against odometry for accumulating simulated lidar sweeps", __file__, args.argv)
    lines += [
        f"Held-out towns {args.towns}, {args.per_town} poses each ({n} samples), {args.frames} sweeps per "
        f"sample (the current one and {args.frames - 1} earlier ones 5 m apart along the road), 32-beam "
        "simulated sensor, dry. Odometry: `OdometryNoise()` (1.5 % of each step in x and y, 0.2 deg yaw per "
        "step, accumulated), the synthetic datasets' model. Same sweeps, same windows for every row.",
        "",
        "## Pose of each earlier sweep against the truth",
        "",
    ]
    rows_out = []
    for m in METHODS:
        e = np.array(pose_err[m], float)
        ms = float(np.mean(icp_ms[m])) if m in icp_ms else None
        for k in sorted(set(e[:, 0].astype(int))):
            rows = e[e[:, 0] == k]
            ok = rows[np.isfinite(rows[:, 1])]
            if m == "truth":
                continue
            stats = ((np.median(ok[:, 1]), np.percentile(ok[:, 1], 90), ok[:, 1].max(), np.median(ok[:, 2]),
                      ok[:, 2].max()) if len(ok) else (None,) * 5)
            rows_out.append((m, f"{-5 * k} m", len(rows), len(ok), *stats, ms))
    lines += _common.markdown_table(
        [Column("accumulation"), Column("sweep"), Column("n"), Column("placed"),
         *(Column(t, fmt=".3f") for t in ("median error m", "90th pct m", "max m", "median yaw deg", "max yaw deg")),
         Column("ICP ms per sweep", fmt=".0f")], rows_out)
    lines += ["", "## Localization with the `lidar` preset on the accumulated cloud", ""]
    lines += _common.markdown_table(
        [Column("accumulation"), Column("n"), *(Column(f"R@{d}m", fmt=".2f") for d in (1, 2, 5)),
         Column("median error m", fmt=".2f")],
        [(m, len(e), *(np.mean(np.array(e) <= d) for d in (1, 2, 5)), np.median(np.array(e)))
         for m, e in loc_err.items()])
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--towns", default="100,101,102,103", help="town seeds (tune < 100, report >= 100)")
    ap.add_argument("--per-town", type=int, default=5)
    ap.add_argument("--frames", type=int, default=4, help="sweeps per sample (current + earlier)")
    ap.add_argument("--out", type=Path, default=_common.REPO / "eval" / "results" / "icp.md")
    args = ap.parse_args(argv)
    _common.setup_process()
    args.argv = argv
    args.towns = [int(t) for t in args.towns.split(",")]
    text = table(*run(args.towns, args.per_town, args.frames), args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
