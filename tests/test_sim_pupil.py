"""Keck pupil geometry: segment count, area, obscuration, spiders, grid size."""

from __future__ import annotations

import math

import numpy as np

from sim_bench.pupil import KECK_SEGMENT_FLAT_M, keck_pupil, segment_centres_m

HEX_AREA_M2 = math.sqrt(3) / 2 * KECK_SEGMENT_FLAT_M**2


def test_36_segments_in_three_rings() -> None:
    c = segment_centres_m(flat_m=KECK_SEGMENT_FLAT_M, gap_m=0.003)
    assert c.shape == (36, 2)
    r = np.hypot(c[:, 0], c[:, 1])
    assert r.min() > 1.5  # the centre position is empty
    # A hexagonal lattice of pitch p (flat-to-flat + gap): ring 1 holds 6 centres at p,
    # ring 2 6 at sqrt(3) p and 6 at 2 p, ring 3 12 at sqrt(7) p and 6 at 3 p.
    pitch = KECK_SEGMENT_FLAT_M + 0.003
    radii, counts = np.unique(np.round(r / pitch, 9), return_counts=True)
    np.testing.assert_allclose(radii, [1.0, math.sqrt(3), 2.0, math.sqrt(7), 3.0], rtol=1e-9)
    assert counts.tolist() == [6, 6, 6, 12, 6]
    # Six-fold symmetry: a 60 degree rotation maps the centres onto themselves.
    cos, sin = math.cos(math.pi / 3), math.sin(math.pi / 3)
    rotated = c @ np.array([[cos, sin], [-sin, cos]])
    dist = np.hypot(*(rotated[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
    assert np.all(dist.min(axis=1) < 1e-9)


def test_grid_convention() -> None:
    p = keck_pupil(n_px=160)
    assert p.n_px == 160 and p.amplitude.dtype == np.float32
    assert math.isclose(p.pixel_m, 10.949 / 160)
    assert p.amplitude.min() >= 0.0 and p.amplitude.max() <= 1.0
    # Grey edges: partly covered pixels exist.
    assert np.count_nonzero((p.amplitude > 0) & (p.amplitude < 1)) > 500
    # Six-fold symmetry: rotating by 180 degrees (exact on this grid) changes nothing.
    np.testing.assert_allclose(p.amplitude, p.amplitude[::-1, ::-1], atol=1e-6)


def test_segment_area_without_obscuration() -> None:
    # 36 hexagons of 1.559 m flat-to-flat, nothing else: 75.775 m^2.
    p = keck_pupil(obscuration_m=0.0, spider_width_m=0.0)
    assert abs(p.area_m2 - 36 * HEX_AREA_M2) / (36 * HEX_AREA_M2) < 2e-3


def test_obscuration_and_spider_area() -> None:
    # Without gaps the segments tile; the 2.6 m disk hides the empty central
    # hexagon (circumradius 0.90 m < 1.3 m) and part of ring 1, and each of the
    # 6 vanes covers w * (L - r_obs) where L is the pupil edge along 0 degrees.
    r_obs = 1.3
    w = 0.026
    pitch = KECK_SEGMENT_FLAT_M
    outer_x = 3 * pitch * math.sqrt(3) / 2 + KECK_SEGMENT_FLAT_M / math.sqrt(3) / 2
    expected = 36 * HEX_AREA_M2 - (math.pi * r_obs**2 - HEX_AREA_M2) - 6 * w * (outer_x - r_obs)
    p = keck_pupil(gap_m=0.0, obscuration_m=2 * r_obs, spider_width_m=w, supersample=16)
    assert abs(p.area_m2 - expected) / expected < 2e-3
    # Each ingredient removes area (checked one at a time).
    no_spider = keck_pupil(gap_m=0.0, obscuration_m=2 * r_obs, spider_width_m=0.0).area_m2
    assert 6 * w * (outer_x - r_obs) * 0.9 < no_spider - p.area_m2 < 6 * w * (outer_x - r_obs) * 1.1


def test_circumscribed_diameter() -> None:
    # The outer vertices lie at 10.968 m vertex to vertex (3 mm gaps): the
    # farthest lit pixel centre is within one pixel of the grid edge.
    p = keck_pupil(obscuration_m=0.0, spider_width_m=0.0)
    coord = (np.arange(p.n_px) - (p.n_px - 1) / 2) * p.pixel_m
    yy, xx = np.meshgrid(coord, coord, indexing="ij")
    r_lit = np.hypot(xx, yy)[p.amplitude > 0].max()
    assert p.diameter_m / 2 - p.pixel_m < r_lit <= 10.968 / 2 + p.pixel_m
    assert abs(2 * r_lit - 10.95) < 2 * p.pixel_m
    # Flat sides along x: a column of 3 segments per side along y ends on a
    # flat at 3 p + f / 2; along x the edge is the end of a gap at
    # 3 p sqrt(3) / 2 + R / 2 (p pitch, f flat-to-flat, R circumradius).
    f = KECK_SEGMENT_FLAT_M
    pitch = f + 0.003
    lit = p.amplitude > 0.5
    width_x = np.ptp(xx[lit][np.abs(yy[lit]) < p.pixel_m])
    width_y = np.ptp(yy[lit][np.abs(xx[lit]) < p.pixel_m])
    assert abs(width_y - 2 * (3 * pitch + f / 2)) < 2 * p.pixel_m
    assert abs(width_x - 2 * (3 * pitch * math.sqrt(3) / 2 + f / math.sqrt(3) / 2)) < 2 * p.pixel_m
