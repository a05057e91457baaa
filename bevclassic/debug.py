"""Field-debugging bundle for one sample (``bevclassic localize``).

Writes into a folder::

    composite.png        everything below side by side, readable at a glance
    query.png            the (fused) BEV query, forward up (unknown = dark blue)
    window.png           the map window: grid, every cell's coarse score, the top
                         candidates (numbered), the final pose (red arrow + query
                         footprint, with its p_2m), the hypotheses (orange arrows +
                         footprints, each with its p_2m) and the ground truth (green
                         arrow) when known
    places.png           a whole-map place search only: the shortlisted places (dots,
                         magenta, brighter = nearer in descriptor space), those whose pairs were
                         scored for the refine (rings), the best of those pairs (numbered), the
                         answer and the truth, and where the search lost the truth
                         (``bundle.json`` "place_search",
                         :func:`~bevclassic.retrieval.place_search.place_search_verdict`)
    overlay.png          the query projected onto the map at the final pose, around it
    debug_<stage>_<key>.png   every 2D array the retriever / aligner put in its
                         ``debug`` (score or correlation surfaces), as heat maps;
                         feature matches (``matches`` with ``query_points`` /
                         ``map_points``) drawn as lines when the aligner provides them
    bundle.json          every number: config, truth, prediction, errors, cell scores,
                         candidates, each alignment, timings, scalar debug values, and
                         where a window search met and lost the truth (``window_search``,
                         :func:`~bevclassic.diagnosis.window_search_verdict`: coarse or fine
                         stage, the truth's cell rank, a search loss or a score loss), also
                         the composite's second title line and ``bevclassic localize``'s
                         ``verdict``

Pure numpy + OpenCV (no matplotlib), so it runs anywhere the pipeline runs; the drawing
primitives are :mod:`bevclassic.viz`'s.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ._io import atomic_write_text, check_own_folder, own_folder_lock, remove_stale, writing_own_folder
from . import integrity
from .geometry import Pose2D, grid_steps, pixel_transform, warp_layers
from .localizer import LocalizationResult, Localizer
from .raster import project_query_to_map
from .viz import (CYAN, GREEN, ORANGE, RED, WHITE, colorize, draw_arrow, draw_footprint, draw_text, fit, heat,
                  label, save_rgb, tile)

__all__ = ["write_bundle", "jsonable"]

def jsonable(v: Any, *, max_array: int = 400) -> Any:
    """Plain JSON value of ``v``; arrays larger than ``max_array`` become a summary."""
    if isinstance(v, Pose2D):
        return v.to_dict()
    if isinstance(v, dict):
        return {str(k): jsonable(x, max_array=max_array) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x, max_array=max_array) for x in v]
    if isinstance(v, np.ndarray):
        if v.size <= max_array:
            return jsonable(v.tolist(), max_array=max_array)
        finite = v[np.isfinite(v)] if v.dtype.kind == "f" else v.ravel()
        return {"array_shape": list(v.shape), "dtype": str(v.dtype),
                "min": float(finite.min()) if finite.size else None,
                "max": float(finite.max()) if finite.size else None}
    if isinstance(v, (np.floating, float)):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, (str, int, bool)) or v is None:
        return v
    if hasattr(v, "__dataclass_fields__"):
        from .config import to_mapping

        return jsonable(to_mapping(v), max_array=max_array)
    return repr(v)


def _shown_pose(result: LocalizationResult) -> Pose2D | None:
    """The pose a picture draws: the one written, else a declined alignment's (drawn, not scored)."""
    return result.pose if result.pose is not None else (result.alignment.pose if result.alignment else None)


def _map_base(window, size: int = 800) -> tuple[np.ndarray, float]:
    """The map, darkened so the annotations read, ``size`` px on its long side, and its scale
    (picture px per raster px). A city's raster is strided before it is coloured: its full
    resolution would be an RGB copy of GBs for an 800 px picture. Drawn on, so each picture
    takes a copy."""
    h, w = window.layers.shape[1:]
    step = max(1, max(h, w) // (2 * size))
    img = fit(colorize(window.layers[:, ::step, ::step], window.classes), size, interpolation="area")
    return (0.6 * img).astype(np.uint8), size / max(h, w)


def _window_picture(window, grid, result: LocalizationResult, truth: Pose2D | None,
                    base: tuple[np.ndarray, float]) -> np.ndarray:
    import cv2

    frame = window.frame
    img, scale = base[0].copy(), base[1]
    scores = np.asarray(result.retrieval.cell_scores, float)
    fin = np.isfinite(scores)
    lo, hi = (float(scores[fin].min()), float(scores[fin].max())) if fin.any() else (0.0, 1.0)
    # a whole city's grid (100 x 100 cells of 50 m) at 800 px: cells of 8 px, too small for a
    # score and, below 12 px, for their lines
    cell_px = min(grid.cell_size) / frame.resolution * scale
    for r in range(grid.rows if cell_px >= 12 else 0):
        for c in range(grid.cols):
            x0, y0, x1, y1 = grid.cell_bounds(r, c)
            (u0, v0), (u1, v1) = frame.to_pixel(np.array([[x0, y1], [x1, y0]])) * scale
            p0, p1 = (int(round(u0)), int(round(v0))), (int(round(u1)), int(round(v1)))
            cv2.rectangle(img, p0, p1, (90, 90, 90), 1)
            if fin[r, c] and cell_px >= 36:
                t = (scores[r, c] - lo) / max(hi - lo, 1e-12)
                cv2.putText(img, f"{scores[r, c]:.2f}", (p0[0] + 3, p0[1] + 14), cv2.FONT_HERSHEY_SIMPLEX,
                            0.36, (int(120 + 135 * t), int(120 + 135 * t), 255 - int(100 * t)), 1, cv2.LINE_AA)

    def box(cell, color, inset, width):
        x0, y0, x1, y1 = grid.cell_bounds(*cell)
        (u0, v0), (u1, v1) = frame.to_pixel(np.array([[x0, y1], [x1, y0]])) * scale
        cv2.rectangle(img, (int(u0) + inset, int(v0) + inset), (int(u1) - inset, int(v1) - inset), color, width)

    for i, cand in enumerate(result.retrieval.candidates[:5]):
        box(cand.cell, CYAN if i else RED, 2 + i, 1 if i else 2)
        x0, y0, x1, y1 = grid.cell_bounds(*cand.cell)
        u, v = frame.to_pixel(np.array([x1, y0])) * scale
        cv2.putText(img, f"#{i + 1}", (int(u) - 22, int(v) - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    CYAN if i else RED, 1, cv2.LINE_AA)
    if truth is not None and grid.contains(truth.xy):
        box(grid.cell_of(truth.xy), GREEN, 5, 1)
        draw_arrow(img, frame, truth, GREEN, 20.0, scale)
    if result.query is not None:
        for i, h in enumerate(result.hypotheses):
            draw_footprint(img, frame, h.pose, result.query.frame, ORANGE, scale)
            draw_arrow(img, frame, h.pose, ORANGE, 20.0, scale)
            draw_text(img, frame, h.pose, f"H{i + 1} p={h.p_2m:.2f}", ORANGE, scale, row=i + 1)
    shown = _shown_pose(result)
    if shown is not None and result.query is not None:
        draw_footprint(img, frame, shown, result.query.frame, RED, scale)
        draw_arrow(img, frame, shown, RED, 20.0, scale)
        if result.p_2m is not None:
            draw_text(img, frame, shown, f"p={result.p_2m:.2f}", RED, scale)
    return img


def _places_picture(window, result: LocalizationResult, truth: Pose2D | None, verdict: dict | None,
                    base: tuple[np.ndarray, float]) -> np.ndarray:
    """The first pass of a whole-map place search on the map (``debug["place_search"]``)."""
    import cv2

    tr = result.retrieval.debug["place_search"]
    frame = window.frame
    img, scale = base[0].copy(), base[1]

    def px(xy) -> np.ndarray:
        xy = np.asarray(xy, float).reshape(-1, 2)
        return np.round(frame.to_pixel(xy) * scale).astype(int).reshape(-1, 2)

    sxy = np.asarray(tr["shortlist_xy"], float).reshape(-1, 2)
    n = len(sxy)
    for k, (u, v) in reversed(list(enumerate(px(sxy)))):  # the nearest in descriptor space on top
        t = 1.0 - k / max(n - 1, 1)  # magenta, dimmer with the descriptor rank (no class is drawn so)
        cv2.circle(img, (int(u), int(v)), 2, (int(90 + 165 * t), int(20 + 40 * t), int(90 + 165 * t)), -1)
    order = np.argsort(-np.asarray(tr["rank_score"], float), kind="stable")[:tr["places_sent"]]
    for u, v in px(np.asarray(tr["best_xy"], float).reshape(-1, 2)[order]):
        cv2.circle(img, (int(u), int(v)), 5, WHITE, 1)
    best = sorted(list(tr["pairs"]) + list(tr.get("second_pairs") or []), key=lambda p: -p[0])[:10]
    for i, (score, x, y, yaw) in enumerate(best):
        (u, v), = px([x, y])
        cv2.circle(img, (int(u), int(v)), 4, ORANGE, -1)
        cv2.putText(img, str(i + 1), (int(u) + 5, int(v) - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, ORANGE, 1, cv2.LINE_AA)
    if truth is not None:
        draw_arrow(img, frame, truth, GREEN, 60.0, scale)
    shown = _shown_pose(result)
    if shown is not None:
        draw_arrow(img, frame, shown, RED, 60.0, scale)
    scored = "rescored at 2 m" if tr["rescore"] else "scored at 4 m"
    pool = len(tr["pairs"]) + len(tr.get("second_pairs") or [])
    lines = [f"{n} places shortlisted (dots), the pairs of {tr['places_sent']} {scored} (rings), best 10 "
             "numbered" + (f"; a second pass added {len(tr['second_pairs'])} pairs of further places"
                           if tr.get("second_pairs") is not None else "")]
    if verdict is not None:
        def rank(key):
            return "none" if verdict[key] is None else f"#{verdict[key] + 1}"
        deeper = (f"; {rank('second_shortlist_rank')} of the second pass's {verdict['second_shortlisted']} deeper"
                  if verdict["second_shortlisted"] else "")
        lines += [f"truth's place: {rank('shortlist_rank')} of {n} by descriptor{deeper}, {rank('order_rank')} in "
                  f"the 4 m order (the first {tr['places_sent']} offer their pairs)",
                  f"truth's pair: {rank('pair_rank')} of {pool} (the best {tr['max_pairs']} refined)",
                  "found" if verdict["stage"] == "found" else f"lost at: {verdict['stage']}"]
    band = np.zeros((16 * len(lines) + 8, img.shape[1], 3), np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(band, text, (6, 16 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, WHITE, 1, cv2.LINE_AA)
    return np.vstack([band, img])


def _overlay(window, result: LocalizationResult, truth: Pose2D | None, half_m: float = 75.0) -> np.ndarray | None:
    """Map around the final pose, with the query's classes projected on top in colour."""
    import cv2

    pose = result.pose
    if pose is None or result.query is None:
        return None
    from .geometry import MapFrame

    r = window.resolution
    b = (pose.x - half_m, pose.y - half_m, pose.x + half_m, pose.y + half_m)
    b = tuple(grid_steps(v, 0.0, r, "nearest") * r for v in b)
    sub = MapFrame(b, r)
    # only the map around the pose is warped: the whole of a city's raster as float32 was 2.4 GB
    # for a 150 m picture (a 25 km2 bundle peaked at 3.9 GB)
    fx0, fy0, fx1, fy1 = window.frame.bounds
    clip = (max(b[0], fx0), max(b[1], fy0), min(b[2], fx1), min(b[3], fy1))
    if clip[0] < clip[2] and clip[1] < clip[3]:
        rs, cs, near = window.frame.crop_slices(clip)
        m_from_w = pixel_transform(sub.pixel_from_world(), Pose2D.identity(), near.pixel_from_world())
        mp = warp_layers(window.layers[:, rs, cs].astype(np.float32), m_from_w, sub.shape, interpolation="nearest")
    else:  # the pose is off the map: no map to show under the query
        mp = np.zeros((len(window.classes),) + sub.shape, np.float32)
    ql, qv = project_query_to_map(result.query, pose, sub)
    map_rgb = colorize(mp, window.classes).astype(np.float32)
    q_rgb = colorize(ql, result.query.classes).astype(np.float32)
    out = map_rgb * 0.45
    out[qv] = 0.45 * map_rgb[qv] + 0.55 * q_rgb[qv]
    img = np.clip(out, 0, 255).astype(np.uint8)
    img = cv2.resize(img, (img.shape[1] * 2, img.shape[0] * 2), interpolation=cv2.INTER_NEAREST)
    if truth is not None:
        draw_arrow(img, sub, truth, GREEN, 8.0, 2.0)
    draw_arrow(img, sub, pose, RED, 8.0, 2.0)
    return img


def _matches_picture(alignment, result: LocalizationResult, window) -> np.ndarray | None:
    """Feature inliers: query keypoints (left) joined to where the fitted transform puts
    them in the aligned block of the map window (right).

    Uses the feature aligners' ``debug["inlier_pairs"]`` ((N, 4): query x, y in OpenCV
    pixel-centre coordinates, then the match in the aligner's own canvas) and
    ``Alignment.transform`` (query continuous pixels -> window continuous pixels).
    """
    import cv2

    debug = alignment.debug or {}
    pairs = debug.get("inlier_pairs")
    if pairs is None or alignment.transform is None or result.query is None or len(pairs) == 0:
        return None
    q_cont = np.asarray(pairs, float)[:, :2] + 0.5
    w_h = (np.asarray(alignment.transform, float) @ np.c_[q_cont, np.ones(len(q_cont))].T).T
    w_pts = w_h[:, :2] / w_h[:, 2:3]
    block = debug.get("block") or window.bounds
    try:
        rs, cs, _ = window.frame.crop_slices(block)
    except ValueError:
        rs, cs = slice(0, window.frame.shape[0]), slice(0, window.frame.shape[1])
    crop = colorize(window.layers[:, rs, cs], window.classes)
    w_pts = w_pts - np.array([cs.start, rs.start])
    q = colorize(result.query.layers, result.query.classes, result.query.valid)
    h = max(q.shape[0], crop.shape[0])
    canvas = np.zeros((h, q.shape[1] + 8 + crop.shape[1], 3), np.uint8)
    canvas[:q.shape[0], :q.shape[1]] = q
    canvas[:crop.shape[0], q.shape[1] + 8:] = crop
    off = q.shape[1] + 8
    for a, b in zip(q_cont, w_pts):
        pa, pb = (int(a[0]), int(a[1])), (int(b[0]) + off, int(b[1]))
        cv2.line(canvas, pa, pb, GREEN, 1, cv2.LINE_AA)
        cv2.circle(canvas, pa, 2, RED, -1)
        cv2.circle(canvas, pb, 2, RED, -1)
    return canvas


def write_bundle(dataset, sample_id: str, localizer: Localizer, out: str | Path, *,
                 config_record: dict | None = None) -> dict:
    """Localize one sample and write its debugging bundle into ``out`` (new, empty, or an
    earlier bundle's folder, see :func:`bevclassic._io.check_own_folder`).

    Returns the bundle's JSON content (also written to ``out/bundle.json``).
    """
    out = Path(out)
    check_own_folder(out, "bundle.json", "localize bundle")  # before the folder and its lock are made
    # one writer per bundle folder: two localize runs into one --out interleaved their pictures; the
    # earlier run's list of files is read (and they are removed) only under the lock
    with own_folder_lock(out, "bundle.json", "localize bundle") as earlier:
        sample = dataset[sample_id]
        result = localizer.localize_sample(dataset, sample, reuse_window=False)
        files: dict[str, str] = {}
        with writing_own_folder(out, "bundle.json", earlier, _BUNDLE_PICTURES, files, sample=sample_id):
            return _write_bundle(dataset, sample, sample_id, localizer, result, out, earlier, files,
                                 config_record)


#: the pictures every bundle may hold (besides its debug_<stage>_<key>.png)
_BUNDLE_PICTURES = ("query.png", "window.png", "places.png", "overlay.png", "composite.png")


def _write_bundle(dataset, sample, sample_id: str, localizer: Localizer, result, out: Path, earlier: set[str],
                  files: dict[str, str], config_record: dict | None) -> dict:
    import cv2

    window, grid = dataset.load_window(sample)
    truth = sample.pose
    panels: list[np.ndarray] = []

    if result.query is not None:
        q = colorize(result.query.layers, result.query.classes, result.query.valid)
        q = cv2.resize(q, (q.shape[1] * 2, q.shape[0] * 2), interpolation=cv2.INTER_NEAREST)
        files["query"] = save_rgb(out / "query.png", q).name
        panels.append(label(q, f"query ({result.frames_used} frame(s)), forward up"))
    base = _map_base(window)  # coloured once for the window and the place-search pictures
    wimg = _window_picture(window, grid, result, truth, base)
    files["window"] = save_rgb(out / "window.png", wimg).name
    panels.append(label(wimg, "window: cell scores, #1 red, #2-#5 cyan (next coarse cells), hypotheses orange, "
                              "truth green"))
    window_verdict = None
    if truth is not None:
        from .diagnosis import window_search_verdict

        # where the search met and lost the truth (and a place search's own verdict); with the query, a
        # fine-stage loss is told a search loss from a score loss
        window_verdict = window_search_verdict(result, truth, grid, aligner=localizer.aligner, query=result.query,
                                               window=window)
    place_verdict = window_verdict.get("place_search") if window_verdict is not None else None
    if result.retrieval is not None and "place_search" in result.retrieval.debug:
        pimg = _places_picture(window, result, truth, place_verdict, base)
        files["places"] = save_rgb(out / "places.png", pimg).name
        panels.append(label(pimg, "place search: shortlist, rescored, truth green, answer red"))
    ov = _overlay(window, result, truth)
    if ov is not None:
        files["overlay"] = save_rgb(out / "overlay.png", ov).name
        panels.append(label(ov, "query at the final pose"))

    debug_json: dict[str, Any] = {}
    stage_debug = [("retrieval", result.retrieval.debug)]
    for a in result.aligned:
        stage_debug.append((f"align{a.rank + 1}", a.alignment.debug))
    for stage, dbg in stage_debug:
        scalars = {}
        for key, val in (dbg or {}).items():
            arr = val if isinstance(val, np.ndarray) else None
            if arr is not None and arr.ndim == 2 and min(arr.shape) > 4 and arr.dtype.kind in "fiub":
                img = heat(arr.astype(float))
                name = f"debug_{stage}_{key}.png"
                files[f"{stage}.{key}"] = save_rgb(out / name, img).name
                if len([p for p in panels]) < 6 and (stage == "retrieval" or
                                                      (result.chosen is not None and
                                                       stage == f"align{result.aligned[result.chosen].rank + 1}")):
                    panels.append(label(img, f"{stage}: {key}"))
            else:
                scalars[key] = jsonable(val)
        if stage != "retrieval":
            al = next(a.alignment for a in result.aligned if f"align{a.rank + 1}" == stage)
            m = _matches_picture(al, result, window)
            if m is not None:
                files[f"{stage}.matches"] = save_rgb(out / f"debug_{stage}_matches.png", m).name
                if result.chosen is not None and al is result.alignment:
                    panels.append(label(m, f"{stage}: {len(al.debug['inlier_pairs'])} inliers"))
        debug_json[stage] = scalars

    err = None
    if truth is not None and result.pose is not None:
        err = {"position_m": result.pose.distance(truth),
               "heading_deg": math.degrees(result.pose.yaw_error(truth))}
    true_cell = grid.cell_of(truth.xy) if truth is not None and grid.contains(truth.xy) else None
    rated = integrity.estimates_p_2m(localizer.config)
    bundle = {
        "sample": sample_id,
        "config": config_record if config_record is not None else localizer.config.to_mapping(),
        "window": list(grid.window), "grid_cells": grid.cells,
        "truth": truth.to_dict() if truth else None, "true_cell": list(true_cell) if true_cell else None,
        "ok": result.ok, "reason": result.reason, "pose": result.pose.to_dict() if result.pose else None,
        # calibration none estimates no p_2m: null, as predictions.jsonl leaves it out (0.0 read as a
        # confident rejection)
        "confidence": result.confidence, "p_2m": result.p_2m if rated else None,
        "accept": result.accepted,
        "accept_p_2m": localizer.config.accept_p_2m,
        "hypotheses": [dict(h.to_dict(), error_m=h.pose.distance(truth) if truth is not None else None)
                       for h in result.hypotheses],
        "cell": list(result.cell) if result.cell else None,
        "top1x1": bool(true_cell is not None and result.cell == true_cell),
        "error": err, "frames_used": result.frames_used, "timings_s": result.timings,
        "retrieval": {"ok": result.retrieval.ok, "reason": result.retrieval.reason,
                      "margin": result.retrieval.margin,
                      "cell_scores": jsonable(np.asarray(result.retrieval.cell_scores)),
                      "candidates": [{"rank": i + 1, "cell": list(c.cell), "score": c.score,
                                      "pose": c.pose.to_dict() if c.pose else None,
                                      "headings_deg": [[math.degrees(h), s] for h, s in c.headings]}
                                     for i, c in enumerate(result.retrieval.candidates)]},
        "alignments": [{"rank": a.rank + 1, "cell": list(a.candidate.cell), "ok": a.alignment.ok,
                        "reason": a.alignment.reason, "confidence": a.alignment.confidence,
                        "inliers": a.alignment.inliers,
                        "pose": a.alignment.pose.to_dict() if a.alignment.pose else None,
                        "error_m": (a.alignment.pose.distance(truth)
                                    if a.alignment.pose is not None and truth is not None else None),
                        "transform": jsonable(a.alignment.transform), "seconds": a.seconds,
                        "chosen": i == result.chosen}
                       for i, a in enumerate(result.aligned)],
        "place_search": place_verdict,
        "window_search": window_verdict,
        "debug": debug_json,
        "files": files,
    }
    bundle = jsonable(bundle)
    # the decision localize prints (ACCEPT / REJECT / UNRATED): "OK" read as accepted where localize said REJECT
    decision = {True: "ACCEPT", False: "REJECT", None: "UNRATED"}[result.accepted]
    verdict = (f"{decision} ({'ok' if result.ok else 'declined'})"
               + (f", error {err['position_m']:.2f} m / {err['heading_deg']:.1f} deg" if err else ""))
    comp = tile(panels)
    truth_text = f" (truth {true_cell})" if true_cell is not None else (" (truth outside the window)"
                                                                          if truth is not None else "")
    p_text = "no p_2m" if result.p_2m is None or not rated else f"p_2m {result.p_2m:.2f}"
    cell = result.cell if result.cell is not None else "none"  # declined before retrieval ranked one: "None"
    lines = [f"{sample_id}: {verdict}; top-1 cell {cell}{truth_text}; {p_text}, "
             f"{len(result.hypotheses)} hypotheses"]
    if window_verdict is not None and window_verdict["stage"] != "found":
        where = f" (place search: {place_verdict['stage']})" if place_verdict is not None else ""
        lines.append(window_verdict["message"] + where)
    title = np.zeros((28 + 22 * (len(lines) - 1), comp.shape[1], 3), np.uint8)
    for i, text in enumerate(lines):
        # the verdict is cut to the picture's width, about 6 px a character at this size (bundle.json has it whole)
        width = max(20, comp.shape[1] // 7)
        if i and len(text) > width:
            text = text[:width - 3] + "..."
        cv2.putText(title, text, (6, 20 + 22 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.55 if i == 0 else 0.45, WHITE, 1,
                    cv2.LINE_AA)
    files["composite"] = save_rgb(out / "composite.png", np.vstack([title, comp])).name
    bundle["files"] = files
    bundle["title"] = lines  # the composite's title, whole (the picture cuts it to its width)
    atomic_write_text(out / "bundle.json", json.dumps(bundle, indent=2) + "\n")
    remove_stale(out, earlier, files.values())  # an earlier bundle's pictures (another sample, aligner)
    return bundle
