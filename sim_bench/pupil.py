"""The Keck I segmented pupil on the simulation grid.

Grid convention (shared with :mod:`sim_bench.zernike` and the AO loop): the
circumscribed diameter ``diameter_m`` spans exactly ``n_px`` pixels, so
``pixel_m = diameter_m / n_px`` and pixel centres sit at
``(i - (n_px - 1) / 2) * pixel_m``; arrays are indexed ``[y, x]`` and theta is
measured from +x towards +y.

Geometry: 36 hexagonal segments (flat-to-flat 1.559 m) on a hexagonal lattice
of pitch ``flat + gap``, in the 3 rings around an empty central position.
Each hexagon has two flat sides parallel to the x axis (vertices at 0, 60,
... degrees), so neighbouring segment centres lie at 30, 90, ... degrees. This
orientation gives an outer vertex-to-vertex size of 10.968 m (with 3 mm gaps),
within 0.2 % of the quoted 10.949 m; the other tiling (vertices at 30 degrees)
gives the same size rotated, while hexagons rotated inside a 30-degree
lattice would not tile. It is the orientation of HCIPy's
``make_keck_aperture``: the pupil spans 10.93 m along y (to the outer flats)
and 9.02 m along the x axis. The 6 outermost vertices poke at most 9.5 mm past
the edge of the grid; that clipped area (< 1e-3 m^2) is dropped. A central
obscuration of 2.6 m and 6 spider vanes at 0, 60, ..., 300 degrees complete
the aperture.

Grey edges: each pixel's transmission is the fraction of ``supersample**2``
sub-pixel samples that fall inside the aperture, an area-fraction
anti-aliasing that keeps the pupil area and the PSF wings right at 160 px.

Effective spider widths (default grid: 160 px, supersample 8, so 8.55 mm
sub-samples): the 2.6 cm vanes at 0 and 180 degrees lie along the sub-sample
rows and cover 4 of them (3.4 cm), and the 3 mm gaps beneath parts of them
fall between rows, so each blocks the light of a 3.6 cm vane; the four at
60, 120, 240 and 300 degrees come out at 2.6 cm on average. The spiders take
0.54 m^2 instead of 0.47 m^2 (13 % too much) and the transmitting area is
72.05 m^2 against 72.11 m^2 for finely sampled vanes, 0.07-0.08 % less
(0.075 % against supersample 24, 0.079 % against 42). The photometry's
collecting area is taken from this same grid, and the sampling is kept so
that the shipped data sets reproduce (docs/simulator.md, Pupil).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

# one D for the focus labels (sodium formula) and the simulated pupil: re-exported
from service.sodium import KECK_DIAMETER_M as KECK_DIAMETER_M

KECK_SEGMENT_FLAT_M: Final = 1.559
KECK_RINGS: Final = 3


@dataclass(frozen=True)
class Pupil:
    """A pupil transmission on the square simulation grid.

    Attributes
    ----------
    amplitude
        ``(n_px, n_px)`` float32 transmission in [0, 1], indexed ``[y, x]``,
        with grey (area-fraction) edges.
    pixel_m
        Pixel pitch in the pupil, m (``diameter_m / n_px``).
    diameter_m
        Circumscribed diameter spanned by the grid, m.
    """

    amplitude: npt.NDArray[np.float32]
    pixel_m: float
    diameter_m: float

    @property
    def n_px(self) -> int:
        """Pixels along one side of the grid."""
        return int(self.amplitude.shape[0])

    @property
    def area_m2(self) -> float:
        """Transmitting area, m^2 (sum of the grey transmission times the pixel area)."""
        return float(self.amplitude.sum(dtype=np.float64)) * self.pixel_m**2


def grid_coordinates_m(n_px: int, pixel_m: float) -> npt.NDArray[np.float64]:
    """Pixel-centre coordinates along one axis, m: ``(i - (n_px - 1) / 2) * pixel_m``."""
    return (np.arange(n_px, dtype=np.float64) - (n_px - 1) / 2.0) * pixel_m


def segment_centres_m(
    *, flat_m: float, gap_m: float, rings: int = KECK_RINGS
) -> npt.NDArray[np.float64]:
    """Centres ``(n, 2)`` as (x, y) in m of the segments in ``rings`` rings, centre excluded."""
    pitch_m = flat_m + gap_m
    a = pitch_m * np.array([math.cos(math.pi / 6), math.sin(math.pi / 6)])
    b = pitch_m * np.array([0.0, 1.0])
    out = [
        i * a + j * b
        for i in range(-rings, rings + 1)
        for j in range(-rings, rings + 1)
        if max(abs(i), abs(j), abs(i + j)) <= rings and (i, j) != (0, 0)
    ]
    return np.array(out)


def _inside_segments(
    x_m: npt.NDArray[np.float64],
    y_m: npt.NDArray[np.float64],
    *,
    flat_m: float,
    gap_m: float,
    rings: int,
) -> npt.NDArray[np.bool_]:
    """True where (x, y) lies on a segment (any ring 1..rings, not the centre)."""
    pitch_m = flat_m + gap_m
    # Fractional lattice coordinates for basis a = p(cos30, sin30), b = p(0, 1).
    u = x_m / (pitch_m * math.cos(math.pi / 6))
    v = y_m / pitch_m - 0.5 * u
    w = -u - v
    # Cube rounding picks the nearest lattice point (its Voronoi cell is the hexagon).
    ru, rv, rw = np.rint(u), np.rint(v), np.rint(w)
    du, dv, dw = np.abs(ru - u), np.abs(rv - v), np.abs(rw - w)
    fix_u = (du > dv) & (du > dw)
    fix_v = ~fix_u & (dv > dw)
    ru = np.where(fix_u, -rv - rw, ru)
    rv = np.where(fix_v, -ru - rw, rv)
    rw = -ru - rv
    ring = np.maximum(np.maximum(np.abs(ru), np.abs(rv)), np.abs(rw))
    cx = ru * pitch_m * math.cos(math.pi / 6)
    cy = (rv + 0.5 * ru) * pitch_m
    lx, ly = x_m - cx, y_m - cy
    half = flat_m / 2.0
    c30, s30 = math.cos(math.pi / 6), math.sin(math.pi / 6)
    # Flat-top hexagon: flats with normals at 90, 30 and -30 degrees.
    inside = (np.abs(ly) <= half) & (np.abs(lx * c30 + ly * s30) <= half)
    inside &= np.abs(lx * c30 - ly * s30) <= half
    return inside & (ring >= 1) & (ring <= rings)


def keck_pupil(
    *,
    n_px: int = 160,
    diameter_m: float = KECK_DIAMETER_M,
    gap_m: float = 0.003,
    obscuration_m: float = 2.6,
    spider_width_m: float = 0.026,
    supersample: int = 8,
) -> Pupil:
    """The Keck I pupil with grey edges.

    Parameters
    ----------
    n_px
        Grid size; the grid spans ``diameter_m``.
    diameter_m
        Circumscribed diameter spanned by the grid, m.
    gap_m
        Gap between neighbouring segments, m (pitch = 1.559 m + gap).
    obscuration_m
        Diameter of the central obscuration, m.
    spider_width_m
        Full width of each of the 6 spider vanes, m (nominal: the sub-samples
        render it wider along x, see the module docstring).
    supersample
        Sub-pixel samples per pixel along each axis for the area fraction.

    Returns
    -------
    Pupil
        float32 transmission in [0, 1].
    """
    if n_px < 8:
        raise ValueError(f"n_px must be >= 8, got {n_px}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if not diameter_m > 0:
        raise ValueError(f"diameter_m must be > 0, got {diameter_m}")
    if gap_m < 0 or obscuration_m < 0 or spider_width_m < 0:
        raise ValueError("gap_m, obscuration_m and spider_width_m must be >= 0")
    pixel_m = diameter_m / n_px
    # Sub-pixel centres: pixel i covers [(i - n/2) p, (i + 1 - n/2) p].
    sub = (np.arange(n_px * supersample, dtype=np.float64) + 0.5) / supersample
    coord = (sub - n_px / 2.0) * pixel_m
    amplitude = np.empty((n_px, n_px), dtype=np.float32)
    # Row blocks bound the memory of the supersampled grid (n * s^2 * n floats).
    block = max(1, 65536 // (n_px * supersample * supersample))
    for y0 in range(0, n_px, block):
        y1 = min(n_px, y0 + block)
        yy, xx = np.meshgrid(coord[y0 * supersample : y1 * supersample], coord, indexing="ij")
        mask = _inside_segments(xx, yy, flat_m=KECK_SEGMENT_FLAT_M, gap_m=gap_m, rings=KECK_RINGS)
        mask &= np.hypot(xx, yy) >= obscuration_m / 2.0
        if spider_width_m > 0:
            for k in range(6):
                phi = k * math.pi / 3.0
                along = xx * math.cos(phi) + yy * math.sin(phi)
                across = -xx * math.sin(phi) + yy * math.cos(phi)
                mask &= ~((along > 0) & (np.abs(across) < spider_width_m / 2.0))
        frac = mask.reshape(y1 - y0, supersample, n_px, supersample).mean(axis=(1, 3))
        amplitude[y0:y1] = frac
    return Pupil(amplitude=amplitude, pixel_m=pixel_m, diameter_m=diameter_m)
