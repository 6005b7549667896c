"""Geometric Shack-Hartmann wavefront sensor on the LGS, with photon noise.

Model: each subaperture reports the pupil-weighted mean OPD gradient over it
(the slope, in m of OPD per m = radians of tilt), plus Gaussian noise. The
gradient is taken between neighbouring pixels of the same subaperture, each
difference weighted by the product of the two pixels' transmissions. Summed
by parts, the slope is a fixed per-pixel kernel times the OPD summed over the
subaperture (``K_x * opd`` then a block sum), so one step costs two
multiply-adds per pixel (in practice a sparse matrix: the kernel is zero
inside uniformly lit regions).

Why geometric slopes: at magnitude 8 the LGS spots are well sampled and the
centroids are linear in the local tilt over the residual range of a closed
loop (tens of nm across a subaperture, << the spot size), so a diffractive
lenslet simulation would add cost without changing the loop's behaviour; what
it would add (spot truncation, centroid non-linearity, the exact aliasing of
a real spot) is a second-order effect on the residual. The LGS cone effect is
not modelled (the bench's calibration source has none).

Noise: the centroid of N photons from a Gaussian spot of standard deviation
sigma_spot has the standard deviation sigma_spot / sqrt(N) per axis (photon
noise limit, e.g. Rousset 1999 with no read noise), so the slope noise is
``sigma_theta = fwhm / (2 sqrt(2 ln 2)) / sqrt(N_ph)`` rad with
``N_ph = F0 10^(-0.4 m) * A_sub * throughput / loop_rate``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.sparse


def slope_kernels(
    amplitude: npt.NDArray[np.floating], *, n_lenslets: int, pixel_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per-pixel kernels (2, n, n) giving slopes as block sums of ``kernel * opd``.

    Returns
    -------
    kernels
        ``(2, n, n)``: x then y; block-summing ``kernels[i] * opd`` over a
        subaperture gives its weighted mean gradient along x (i=0) or y (i=1).
    illumination
        ``(n_lenslets, n_lenslets)`` summed transmission per subaperture
        divided by its number of pixels (1 = fully illuminated).
    """
    w = np.asarray(amplitude, dtype=np.float64)
    n = w.shape[0]
    if w.shape != (n, n) or n % n_lenslets:
        raise ValueError(f"the pupil grid ({w.shape}) must be square and divisible by n_lenslets")
    b = n // n_lenslets
    if b < 2:
        raise ValueError(f"each subaperture needs >= 2 pixels per side, got {b}")
    kernels = np.zeros((2, n, n))
    for axis in (0, 1):
        wa = w if axis == 1 else w.T  # work along the last axis
        pair = wa[:, :-1] * wa[:, 1:]  # weight of the difference (x, x+1)
        # Differences straddling two subapertures belong to neither.
        cut = (np.arange(1, n) % b) == 0
        pair[:, cut] = 0.0
        # Sum of pair weights per subaperture, broadcast back to pixels.
        padded = np.concatenate([pair, np.zeros((n, 1))], axis=1)
        sums = padded.reshape(n_lenslets, b, n_lenslets, b).sum(axis=(1, 3))
        per_pix = np.repeat(np.repeat(sums, b, axis=0), b, axis=1)[:, :-1]
        wn = np.divide(pair, per_pix * pixel_m, out=np.zeros_like(pair), where=per_pix > 0)
        # sum_x wn(x) (opd[x+1] - opd[x]) = sum_x opd[x] (wn(x-1) - wn(x)).
        k = np.zeros((n, n))
        k[:, 1:] += wn
        k[:, :-1] -= wn
        kernels[1 - axis] = k if axis == 1 else k.T
    illum = w.reshape(n_lenslets, b, n_lenslets, b).mean(axis=(1, 3))
    return kernels, illum


def photons_per_subaperture(
    *,
    magnitude: float,
    zero_point_ph_s_m2: float,
    area_m2: npt.NDArray[np.float64],
    throughput: float,
    frame_s: float,
) -> npt.NDArray[np.float64]:
    """Detected photons per subaperture and frame: F0 10^(-0.4 m) A throughput t."""
    return zero_point_ph_s_m2 * 10.0 ** (-0.4 * magnitude) * area_m2 * throughput * frame_s


class ShackHartmann:
    """Geometric SH-WFS: slopes of an OPD map on the valid subapertures.

    Parameters
    ----------
    amplitude
        Pupil transmission (n, n).
    pixel_m
        Pupil pixel pitch, m.
    n_lenslets
        Subapertures per side; n must be a multiple of it.
    valid_threshold
        A subaperture is valid if its mean transmission exceeds this.

    Notes
    -----
    Slopes are ordered ``[x of each valid subaperture, y of each]``, in rad.
    The kernels vanish inside uniformly lit regions (only subaperture edges
    and grey pupil pixels contribute), so the sensor is stored as a sparse
    (n_slopes, n^2) matrix, about 12 k non-zeros at n = 160.
    """

    def __init__(
        self,
        *,
        amplitude: npt.NDArray[np.floating],
        pixel_m: float,
        n_lenslets: int,
        valid_threshold: float,
    ) -> None:
        kernels, illum = slope_kernels(amplitude, n_lenslets=n_lenslets, pixel_m=pixel_m)
        n = kernels.shape[1]
        self.n_lenslets = n_lenslets
        self.block = n // n_lenslets
        self.illumination = illum
        self.valid = illum.ravel() > valid_threshold
        if not np.any(self.valid):
            raise ValueError(f"no subaperture is above valid_threshold={valid_threshold}")
        self.subaperture_area_m2 = illum.ravel()[self.valid] * (self.block * pixel_m) ** 2
        yy, xx = np.mgrid[:n, :n]
        sub = (yy // self.block) * n_lenslets + xx // self.block
        row_of = np.full(n_lenslets**2, -1)
        row_of[self.valid] = np.arange(int(self.valid.sum()))
        rows, cols, vals = [], [], []
        for axis in (0, 1):
            keep = (kernels[axis] != 0.0) & self.valid[sub]
            rows.append(row_of[sub[keep]] + axis * int(self.valid.sum()))
            cols.append((yy * n + xx)[keep])
            vals.append(kernels[axis][keep])
        shape = (2 * int(self.valid.sum()), n * n)
        self.matrix = scipy.sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape
        )
        self._matrix32 = self.matrix.astype(np.float32)

    @property
    def n_valid(self) -> int:
        """Number of valid subapertures."""
        return int(self.valid.sum())

    @property
    def n_slopes(self) -> int:
        """Length of the slope vector (2 per valid subaperture)."""
        return 2 * self.n_valid

    def slopes(self, opd_m: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Noise-free slopes (rad), float32 ``(n_slopes,)``, of one float32 (n, n) OPD map (m)."""
        return np.asarray(self._matrix32 @ opd_m.reshape(-1))

    def slopes_stack(self, opd_m: npt.NDArray[np.floating]) -> npt.NDArray[np.float64]:
        """Noise-free slopes (rad), float64 ``(k, n_slopes)``, of (k, n, n) maps (calibration)."""
        o = np.asarray(opd_m, dtype=np.float64)
        return np.asarray(self.matrix @ o.reshape(o.shape[0], -1).T).T
