"""eval/_fourier_key.py: the 2-D Fourier place key of the offline gate in eval/place_ceiling.py."""
from __future__ import annotations

import numpy as np

from bevclassic.geometry import EgoFrame, Pose2D
from bevclassic.raster import render_query
from bevclassic.retrieval import _features as F
from bevclassic.retrieval import places as P
from bevclassic.retrieval.pyramid import PyramidRetriever

from _eval_modules import load_eval
from test_retrieval import toy_town

FK = load_eval("_fourier_key")
OPTS = {"nfft": 32, "bands": [1.5, 3, 4.5, 6.5, 9, 12, 16.5], "harmonics": [0, 2, 4], "taper_m": 50.0,
        "mark_taper_m": 26.0, "log": False}


def test_off_lattice_query_has_its_places_fourier_key_and_its_phases_give_the_heading():
    # a query rendered 5 m off a lattice place at three headings: its Fourier magnitudes lie among the
    # nearest of the town's places (translation- and rotation-invariant), and its harmonics' phases,
    # read in the ring harmonics' angle convention, peak at the ring harmonics' heading (mod 180 deg:
    # the key's harmonics are even)
    town = toy_town(seed=3, size_m=400.0)
    r = PyramidRetriever(PyramidRetriever.Config(place_search_min_km2=0.0))
    cfg = r.config
    pi = r.prepare_map(town).places
    sc = F.template_size(cfg.coarse_resolution, cfg.radius_m)
    coarse = F.map_canvas(town, town.frame.bounds, r.specs, resolution=cfg.coarse_resolution, pad=sc // 2 + 1,
                          edge_sigma_m=cfg.coarse_edge_sigma_m)
    res = coarse.frame.resolution
    bx0, _, _, by1 = coarse.frame.bounds
    jj = np.unique(np.round((pi.xy[:, 0] - bx0) / res).astype(int))
    ii = np.unique(np.round((by1 - pi.xy[:, 1]) / res).astype(int))
    opts = dict(OPTS, marking=[False] * len(pi.channels))
    zc = FK.place_fourier(coarse, pi.channels, ii, jj, sc, res, opts)
    mag = np.abs(zc)
    mean, std = mag.mean(0), np.maximum(mag.std(0), 1e-6)
    z = (mag - mean) / std
    inner = np.flatnonzero(((pi.xy >= 120) & (pi.xy <= 280)).all(1))
    rng = np.random.default_rng(1)
    hk = np.tile(np.array(OPTS["harmonics"], float), len(OPTS["bands"]) - 1)
    on = hk > 0
    yaws = np.arange(72) * (2 * np.pi / 72)
    ranks = []
    for at in rng.choice(inner, 3, replace=False):
        x, y = (float(v) for v in pi.xy[at])
        for yaw in (0.0, 1.1, -2.4):
            q = render_query(town, Pose2D(x + 3.0, y - 4.0, yaw), EgoFrame((200, 200), 0.5))
            (qc,) = F.query_pyramid(q, r.specs, edge_sigma_m=cfg.coarse_edge_sigma_m,
                                    resolutions=[cfg.coarse_resolution])
            fq = FK.query_fourier(qc, pi.channels, sc, res, opts)
            d = (((np.abs(fq) - mean) / std - z) ** 2).sum((1, 2))
            ranks.append(int((d < d[at]).sum()))
            # heading: the ring harmonics' profile against the Fourier harmonics' (angle convention "phi")
            qd = P.query_descriptor(qc, pi, r.specs, radius_m=cfg.radius_m, min_coverage=cfg.place_min_coverage)
            ring = P._profiles(pi.coef[[at]], qd, yaws)[0]
            zp = np.conj(zc[at][:, on] / std[:, on]).reshape(-1)
            k = np.broadcast_to(hk[on], zc[at][:, on].shape).reshape(-1)
            zq = np.conj(fq[:, on] / std[:, on]).reshape(-1) * np.exp(1j * k * np.pi / 2)
            prod = zp * np.conj(zq)
            four = prod.real @ np.cos(np.outer(k, yaws)) - prod.imag @ np.sin(np.outer(k, yaws))
            gap = (yaws[np.argmax(ring)] - yaws[np.argmax(four)]) % np.pi
            assert min(gap, np.pi - gap) < np.radians(15), (yaw, np.degrees(gap))
    # 5 m off the lattice, among ~2500 places: the truth's place in the best 2 % every time
    assert max(ranks) < 0.02 * len(pi.xy), (ranks, len(pi.xy))
