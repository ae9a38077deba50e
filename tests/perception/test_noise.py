"""Depth noise model statistics: sigma ~ z^2, edge dropout, per-episode pose jitter."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import math

import numpy as np
import pytest

from pipeline.perception import DepthNoise, Extrinsics


def test_sigma_grows_with_the_square_of_distance():
    noise = DepthNoise(edge_drop_prob=0.0)
    rng = np.random.default_rng(0)
    measured = {}
    for z in (0.5, 1.0, 2.0):
        clean = np.full((200, 200), z, dtype=np.float32)
        noisy = noise.apply(clean, rng)
        assert np.all(noisy > 0)  # nothing dropped on a flat plane
        measured[z] = float(np.std(noisy - clean))
        assert measured[z] == pytest.approx(noise.sigma_coeff * z**2, rel=0.03)
    assert measured[0.5] < measured[1.0] < measured[2.0]
    assert measured[2.0] / 2.0 == pytest.approx(0.02, rel=0.05)  # about 2% at 2 m
    assert measured[2.0] / measured[1.0] == pytest.approx(4.0, rel=0.05)


def test_edge_pixels_drop_with_the_configured_probability():
    noise = DepthNoise(sigma_coeff=0.0, edge_drop_prob=0.4)
    clean = np.full((400, 300), 1.0, dtype=np.float32)
    clean[:, 150:] = 1.5  # a depth step between columns 149 and 150
    clean[10:20, 10:20] = 0.0  # a hole: its rim is an edge too
    edges = noise.edge_mask(clean)
    assert edges[:, 149].all() and edges[:, 150].all()
    assert edges[9, 10:20].all() and edges[20, 10:20].all() and edges[10:20, 9].all()
    assert not edges[10:20, 10:20].any()  # invalid pixels are not "edges", they stay invalid
    assert edges.sum() == 2 * 400 + 4 * 10
    rng = np.random.default_rng(0)
    noisy = noise.apply(clean, rng)
    dropped = (noisy == 0) & (clean > 0)
    rate = dropped[edges].mean()
    n = edges.sum()
    assert abs(rate - 0.4) < 4 * math.sqrt(0.4 * 0.6 / n)
    assert not dropped[~edges].any()  # away from edges nothing drops
    assert np.all(noisy[clean == 0] == 0)
    # Smooth slopes below the threshold are not edges.
    ramp = np.tile(np.linspace(1.0, 1.5, 300, dtype=np.float32), (50, 1))
    assert not noise.edge_mask(ramp).any()


def test_pose_jitter_statistics_and_reproducibility():
    noise = DepthNoise(jitter_translation=0.004, jitter_rotation_deg=0.6)
    nominal = Extrinsics.look_at((0.45, 0.55, 0.75), (0.6, 0.0, 0.15))
    rng = np.random.default_rng(0)
    offsets, angles = [], []
    for _ in range(2000):
        delta = nominal.inverse() @ noise.jitter(nominal, rng)
        offsets.append(delta.translation)
        angles.append(math.acos(np.clip((np.trace(delta.rotation) - 1) / 2, -1, 1)))
    offsets = np.array(offsets)
    np.testing.assert_allclose(offsets.std(0), 0.004, rtol=0.1)
    # The angle of a 3-D Gaussian rotation vector has RMS sigma * sqrt(3).
    rms = math.degrees(math.sqrt(np.mean(np.square(angles))))
    assert rms == pytest.approx(0.6 * math.sqrt(3), rel=0.1)
    a = noise.jitter(nominal, np.random.default_rng(5))
    b = noise.jitter(nominal, np.random.default_rng(5))
    assert a.allclose(b, atol=0.0)


def test_noise_settings_are_validated():
    with pytest.raises(ValueError, match="edge_drop_prob"):
        DepthNoise(edge_drop_prob=1.5)
    with pytest.raises(ValueError, match="sigma_coeff"):
        DepthNoise(sigma_coeff=-0.1)
