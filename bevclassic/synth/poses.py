"""Where the synthetic vehicle is: poses on the road, the path behind it, odometry.

* :func:`sample_drive_pose`: a road is picked with probability proportional to its
  length inside the map, a point uniformly along it, a travel direction (either way),
  and a lane (right-hand traffic; one-lane roads are driven on the centre line).
  The heading is the road tangent plus Gaussian lane-keeping noise of
  ``heading_noise_deg`` (default 2 deg), the position gets Gaussian lateral noise of
  ``lateral_noise_m`` (default 0.3 m). The localizer never sees this heading (the
  paper treats the heading as unknown, uniform over 360 deg); the *truth* follows
  the road so that sensors and history look like real driving.
* :func:`trajectory_back`: the poses the vehicle had ``step_m``, ``2 step_m``, ...
  metres earlier along its road (through junctions it came straight or turned, drawn
  at random with a preference for going straight), oldest first.
* :func:`odometry_rel_poses`: the history frames' poses relative to the current ego
  frame as a wheel/IMU odometry would report them. Every step between consecutive
  frames gets independent Gaussian errors: ``trans_sigma_frac`` (default 1.5 %) of
  the step length on each axis and ``yaw_sigma_deg`` (default 0.2 deg) of heading.
  Errors accumulate from the current frame backwards, so after ``k`` steps of
  length ``d`` the position error has a standard deviation of about
  ``sqrt(k) * 0.015 d`` per axis plus the lever arm of the heading error
  (``0.2 deg * sqrt(k)`` at up to ``k d`` metres).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import Pose2D, wrap_angle
from .town import Town

__all__ = ["sample_drive_pose", "trajectory_back", "OdometryNoise", "odometry_rel_poses"]


def _inside(town: Town, xy, margin: float = 0.0) -> bool:
    x0, y0, x1, y1 = town.bounds
    return x0 + margin <= xy[0] <= x1 - margin and y0 + margin <= xy[1] <= y1 - margin


def _on_drivable(town: Town, xy) -> bool:
    return bool(town.frame.lookup(town.map.layer("drivable_area"), np.asarray(xy, float), False))


def sample_drive_pose(town: Town, rng: np.random.Generator, *, heading_noise_deg: float = 2.0,
                      lateral_noise_m: float = 0.3, margin_m: float = 0.0, max_tries: int = 200) -> Pose2D:
    """A pose of a vehicle driving on a road of ``town``.

    Parameters
    ----------
    town : Town
    rng : numpy.random.Generator
    heading_noise_deg : float
        Standard deviation of the heading about the road tangent (lane keeping).
    lateral_noise_m : float
        Standard deviation of the position about the lane centre.
    margin_m : float
        Keep the pose at least this far inside the map bounds.

    Returns
    -------
    Pose2D
        World frame; on ``drivable_area``, heading along the road.
    """
    x0, y0, x1, y1 = town.bounds
    w = np.array([r.length * float(np.mean((r.points[:, 0] >= x0 + margin_m) & (r.points[:, 0] <= x1 - margin_m)
                                           & (r.points[:, 1] >= y0 + margin_m) & (r.points[:, 1] <= y1 - margin_m)))
                  for r in town.roads])
    if w.sum() <= 0:
        raise ValueError("the town has no road inside its bounds")
    w = w / w.sum()
    for _ in range(max_tries):
        road = town.roads[int(rng.choice(len(town.roads), p=w))]
        s = float(rng.uniform(0.0, road.length))
        c, t = road.point_at(s)
        forward = rng.random() < 0.5
        d = t if forward else -t
        lane = int(rng.integers(0, max(1, road.lanes // 2)))
        off = road.lane_offset(lane) + float(rng.normal(0.0, lateral_noise_m))
        left = np.array([-d[1], d[0]])
        xy = c + left * off
        if not (_inside(town, xy, margin_m) and _on_drivable(town, xy)):
            continue
        if any(np.hypot(*(xy - town.nodes[k])) < ring[0] + 2.0 for k, ring in town.roundabouts.items()):
            continue  # the road centreline crosses the island; ring driving comes from histories
        yaw = math.atan2(d[1], d[0]) + math.radians(float(rng.normal(0.0, heading_noise_deg)))
        return Pose2D(float(xy[0]), float(xy[1]), wrap_angle(yaw))
    raise RuntimeError(f"no drivable pose found in {max_tries} tries")


def _locate(town: Town, pose: Pose2D):
    """(road id, arclength, +1/-1 travel direction along the road, lateral offset)."""
    xy, rid, s, tree = town.centreline_index()
    heading = np.array([math.cos(pose.yaw), math.sin(pose.yaw)])
    dist, idx = tree.query(pose.xy, k=min(24, len(xy)))
    best = None
    for d, i in zip(np.atleast_1d(dist), np.atleast_1d(idx)):
        road = town.roads[int(rid[i])]
        c, t = road.point_at(float(s[i]))
        cos = float(np.dot(t, heading))
        # a pose far off every road still works: prefer close, aligned roads
        score = d + 8.0 * (1.0 - abs(cos))
        if best is None or score < best[0]:
            rel = pose.xy - c
            lateral = float(t[0] * rel[1] - t[1] * rel[0])
            sign = 1 if cos >= 0 else -1
            best = (score, int(rid[i]), float(s[i]), sign, lateral * sign)
    return best[1:]


def _backward_polyline(road, s: float, sign: int, lateral: float) -> np.ndarray:
    """Points from arclength ``s`` back to the road end the vehicle came from, offset by
    ``lateral`` metres to the left of the travel direction ``sign``."""
    if sign > 0:
        keep = road.s < s
        pts, ts = road.points[keep][::-1], road.s[keep][::-1]
    else:
        keep = road.s > s
        pts, ts = road.points[keep], road.s[keep]
    c, _ = road.point_at(s)
    pts = np.vstack([c, pts]) if len(pts) else np.vstack([c, c])
    tan = np.gradient(road.points, axis=0)
    tan /= np.maximum(np.hypot(*tan.T), 1e-9)[:, None]
    t = np.stack([np.interp(np.concatenate([[s], ts]), road.s, tan[:, k]) for k in (0, 1)], -1) * sign
    left = np.stack([-t[:, 1], t[:, 0]], -1)
    return pts + lateral * left


def trajectory_back(town: Town, pose: Pose2D, n: int, step_m: float = 5.0,
                    rng: np.random.Generator | None = None, *, heading_noise_deg: float = 1.0) -> list[Pose2D]:
    """The ``n`` poses the vehicle had before ``pose``, ``step_m`` apart along the road.

    The path behind the vehicle is traced backwards along its road; at a junction the
    road it came from is drawn at random with weights ``exp(3 cos(turn))`` (mostly
    straight on), at a dead end it had turned round, and through a roundabout it drove
    counter-clockwise around the ring.

    Parameters
    ----------
    town : Town
    pose : Pose2D
        Current pose (normally from :func:`sample_drive_pose`).
    n : int
        Number of earlier poses.
    step_m : float
        Distance driven between consecutive poses, metres.
    rng : numpy.random.Generator, optional
        Junction choices and heading noise; a fixed default when omitted.
    heading_noise_deg : float
        Standard deviation of each earlier heading about the path tangent.

    Returns
    -------
    list of Pose2D, length ``n``, **oldest first** (the last one is ``step_m``
    behind ``pose``), like a sample's ``history``.
    """
    if n < 0 or step_m <= 0:
        raise ValueError(f"n must be >= 0 and step_m > 0, got n={n}, step_m={step_m}")
    rng = rng if rng is not None else np.random.default_rng(0)
    if n == 0:
        return []
    rid, s, sign, lateral = _locate(town, pose)
    parts = [pose.xy[None]]
    total = 0.0
    need = n * step_m + 1.0
    while total < need:
        road = town.roads[rid]
        seg = _backward_polyline(road, s, sign, lateral)
        node = road.start if sign > 0 else road.end
        ring = town.roundabouts.get(node)
        if ring is not None:
            r_mid = 0.5 * (ring[0] + ring[1])
            far = np.hypot(*(seg - town.nodes[node]).T) >= r_mid
            seg = seg[far] if far.any() else seg[:1]
        parts.append(seg)
        total += float(np.sum(np.hypot(*np.diff(np.vstack(parts[-2:]), axis=0).T)))
        if total >= need:
            break
        options = [i for i in town.node_roads(node) if i != rid]
        if not options:  # dead end: the vehicle had come down this road the other way, in its own lane
            # ``lateral`` is to the left of the travel direction, so keeping it keeps right-hand traffic
            sign = -sign
            s = 0.0 if sign < 0 else road.length
            continue
        end_t = road.point_at(0.0 if sign > 0 else road.length)[1]
        back_dir = -end_t * sign  # direction of backward motion at the node
        weights = []
        for i in options:
            o = town.roads[i]
            t = o.point_at(0.0)[1] if o.start == node else -o.point_at(o.length)[1]
            weights.append(math.exp(3.0 * float(np.dot(t, back_dir))))
        weights = np.asarray(weights) / np.sum(weights)
        rid = options[int(rng.choice(len(options), p=weights))]
        o = town.roads[rid]
        # arriving at the node while moving backwards means leaving it along o
        s, sign = (0.0, -1) if o.start == node else (o.length, 1)
        lateral = o.lane_offset(0)
        if ring is not None:
            c = town.nodes[node]
            r_mid = 0.5 * (ring[0] + ring[1])
            nxt = _backward_polyline(o, s, sign, lateral)
            d_o = np.hypot(*(nxt - c).T)
            j = int(np.argmax(d_o >= r_mid)) if np.any(d_o >= r_mid) else len(nxt) - 1
            th_b = math.atan2(*(parts[-1][-1] - c)[::-1])
            th_o = math.atan2(*(nxt[j] - c)[::-1])
            sweep = (th_b - th_o) % (2 * math.pi)  # forward ccw from th_o to th_b
            k = max(2, int(sweep * r_mid))
            th = th_b - np.linspace(0.0, sweep, k)
            parts.append(c + r_mid * np.stack([np.cos(th), np.sin(th)], -1))
            total += sweep * r_mid
    path = np.vstack(parts)
    seg_len = np.hypot(*np.diff(path, axis=0).T)
    keep = np.concatenate([[True], seg_len > 1e-6])
    path = path[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    out = []
    for k in range(1, n + 1):
        d = k * step_m
        x = np.interp(d, cum, path[:, 0])
        y = np.interp(d, cum, path[:, 1])
        # heading = forward travel = against the backward path, over +-1 m
        xa = np.array([np.interp(d - 1.0, cum, path[:, 0]), np.interp(d - 1.0, cum, path[:, 1])])
        xb = np.array([np.interp(d + 1.0, cum, path[:, 0]), np.interp(d + 1.0, cum, path[:, 1])])
        fwd = xa - xb
        yaw = math.atan2(fwd[1], fwd[0]) + math.radians(float(rng.normal(0.0, heading_noise_deg)))
        out.append(Pose2D(float(x), float(y), wrap_angle(yaw)))
    return out[::-1]


@dataclass(frozen=True)
class OdometryNoise:
    """Per-step odometry error model (standard deviations)."""

    trans_sigma_frac: float = 0.015
    yaw_sigma_deg: float = 0.2

    def bound(self, k: int, step_m: float, n_sigma: float = 4.0) -> tuple[float, float]:
        """(position m, yaw rad) error that ``k`` steps stay within at ``n_sigma``."""
        yaw = n_sigma * math.radians(self.yaw_sigma_deg) * math.sqrt(k)
        pos = n_sigma * self.trans_sigma_frac * step_m * math.sqrt(2 * k) + yaw * k * step_m
        return pos, yaw


def odometry_rel_poses(current: Pose2D, earlier: list[Pose2D], rng: np.random.Generator,
                       noise: OdometryNoise = OdometryNoise()) -> list[Pose2D]:
    """Poses of the ``earlier`` frames (oldest first) in the current ego frame, with drift.

    Returns
    -------
    list of Pose2D, same order as ``earlier``: ``current.inverse() @ earlier[i]``
    corrupted by odometry errors accumulated over the steps from frame ``i`` to now.
    """
    chain = list(earlier) + [current]
    rel = []
    acc = Pose2D.identity()  # pose of frame j in the current frame, built backwards
    for j in range(len(chain) - 2, -1, -1):
        step = chain[j + 1].inverse() @ chain[j]  # frame j in frame j+1
        d = math.hypot(step.x, step.y)
        noisy = Pose2D(step.x + rng.normal(0, noise.trans_sigma_frac * d),
                       step.y + rng.normal(0, noise.trans_sigma_frac * d),
                       wrap_angle(step.yaw + math.radians(rng.normal(0, noise.yaw_sigma_deg))))
        acc = acc @ noisy
        rel.append(acc)
    return rel[::-1]
