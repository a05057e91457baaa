"""Per-pixel camera quality: the image noise estimate and the night / distance weights."""
from __future__ import annotations

import numpy as np
import pytest

from bevclassic.camera.ipm import IPMConfig, ipm_mosaic
from bevclassic.camera.quality import QualityConfig, camera_quality, noise_sigma
from bevclassic.camera.simulate import nuscenes_rig as sim_rig
from bevclassic.geometry import EgoFrame

FRAME = EgoFrame.square(100.0, 0.5)


def test_noise_sigma_recovers_added_noise_despite_edges():
    rng = np.random.default_rng(0)
    h, w = 240, 320
    yy, xx = np.mgrid[:h, :w]
    scene = 0.2 + 0.5 * xx / w + 0.2 * (((xx // 40) + (yy // 40)) % 2)  # ramp + hard-edged checks
    for sigma in (0.01, 0.03):
        img = np.clip(scene + rng.normal(0, sigma, scene.shape), 0, 1)
        u8 = (np.repeat(img[..., None], 3, -1) * 255 + 0.5).astype(np.uint8)
        assert noise_sigma(u8) == pytest.approx(sigma, rel=0.15)
    assert noise_sigma(scene) < 0.003  # a noise-free picture: only the edges respond
    with pytest.raises(ValueError, match="too small"):
        noise_sigma(np.zeros((2, 5)))


def _quality(night: bool):
    from bevclassic.camera.simulate import simulate_cameras
    from bevclassic.synth import make_town, sample_drive_pose

    town = make_town(4, size_m=300.0)
    pose = sample_drive_pose(town, np.random.default_rng(0))
    rig = sim_rig(scale=0.3)
    shots = simulate_cameras(town, pose, night=night, rng=np.random.default_rng(1), rig=rig)
    ipm = ipm_mosaic([s.image for s in shots], rig, FRAME, config=IPMConfig(fine_factor=2))
    return camera_quality(ipm, [s.image for s in shots], max_range_m=35.0, config=QualityConfig())


def _box(q, x0, x1, y0, y1):
    pts = np.array([[x, y] for x in np.arange(x0, x1, 0.5) for y in np.arange(y0, y1, 0.5)])
    rc = FRAME.rowcol(pts)
    return q[rc[:, 0], rc[:, 1]]


def test_quality_follows_light_and_viewing_distance():
    day, night = _quality(False), _quality(True)
    # measured 2026-12-13: day noise 0.006 per image, night 0.018-0.021 (the simulator's 0.035
    # std, half clipped at black)
    assert np.all(day.noise < 0.01) and np.all(night.noise > 0.012)
    seen = day.quality > 0
    near = seen & (day.distance <= 20.0)
    far = seen & (day.distance >= 32.0)
    assert near.sum() > 1000 and far.sum() > 100
    assert day.quality[near].min() > 0.95           # bright, quiet, near: full trust
    assert 0.45 <= np.median(day.quality[far]) < 0.65  # far ground: down towards far_weight 0.5
    # night: the headlight cone ahead is trusted; the ground behind the car, which the IPM
    # still shows (above its luminance floor) but only at the noise level, is not
    # (measured: snr 16 ahead, 3.2 behind; quality 1.0 / 0.04)
    seen_n = night.distance > 0
    ahead, behind = (_box(seen_n, 5.0, 12.0, -3.0, 3.0), _box(seen_n, -15.0, -8.0, -3.0, 3.0))
    assert ahead.sum() > 50 and behind.sum() > 50
    assert np.median(_box(night.quality, 5.0, 12.0, -3.0, 3.0)[ahead]) > 0.8
    assert np.median(_box(night.quality, -15.0, -8.0, -3.0, 3.0)[behind]) < 0.3


def test_snr_does_not_depend_on_the_exposure_gain():
    """A camera at half exposure, brought back by the mosaic's gain compensation, has the
    same signal-to-noise as at full exposure (its noise is gained with its brightness)."""
    from bevclassic.camera.ipm import block_reduce
    from bevclassic.camera.simulate import simulate_cameras
    from bevclassic.synth import make_town, sample_drive_pose

    town = make_town(4, size_m=300.0)
    pose = sample_drive_pose(town, np.random.default_rng(0))
    rig = sim_rig(scale=0.3)
    images = [s.image for s in simulate_cameras(town, pose, night=False, rng=np.random.default_rng(1), rig=rig)]
    dark = [(images[0].astype(np.float32) * 0.5 + 0.5).astype(np.uint8)] + images[1:]
    config = IPMConfig(fine_factor=2, gain_compensation=True)
    full, half = ipm_mosaic(images, rig, FRAME, config=config), ipm_mosaic(dark, rig, FRAME, config=config)
    assert half.gains[0] > 1.5  # the dark camera was gained back up
    q_full = camera_quality(full, images, max_range_m=35.0)
    q_half = camera_quality(half, dark, max_range_m=35.0)
    from_cam0 = (block_reduce((half.source == 0).astype(np.float32), 2) == 1) & (q_full.quality > 0)
    assert from_cam0.sum() > 500
    # measured: 59 at full exposure, 56 at half (100 before the noise was gain-scaled)
    ratio = np.median(q_half.snr[from_cam0]) / np.median(q_full.snr[from_cam0])
    assert ratio == pytest.approx(1.0, abs=0.15), ratio


def test_nan_options_are_rejected():
    # a NaN full_range_m made the quality of every observed camera pixel NaN, and the fused
    # log-odds there with it (also where the lidar looked); a NaN noise_floor meant no floor
    for bad in ({"full_range_m": float("nan")}, {"noise_floor": float("nan")}, {"far_weight": float("nan")},
                {"min_snr": float("nan")}, {"full_range_m": -1.0}):
        with pytest.raises(ValueError):
            QualityConfig(**bad)
