"""Layered von Karman atmosphere in frozen flow, with infinite phase screens.

Each layer is an axis-aligned screen on the pupil grid that moves at its wind
velocity ``v = speed (cos theta, sin theta)`` (theta from +x towards +y, the
direction the turbulence travels): ``opd(x, t) = screen(x - v t)``. Screens
never wrap. The screen starts as an FFT screen (with Lane subharmonics for
the 75 m outer scale) a few pixels larger than the pupil, and is then
extended one column (or row) at a time on its leading edges by the
autoregressive method of Assemat, Wilson & Gendron (2006): the new column is
drawn from the exact von Karman conditional distribution given a stencil of
existing pixels (the two nearest columns in full plus sparser columns further
back), ``new = A @ stencil + B @ noise``. The stencil is finite, so scales
much larger than the screen are only approximately right (the stencil's
furthest column sits one screen width back); the tests check the structure
function of the extended screen against theory.

OPD is in metres and wavelength independent: r0 scales as lambda^(6/5), so
the phase scales as 1/lambda and the OPD does not. Sub-pixel positions use
bilinear interpolation (it smooths the highest spatial frequencies a little;
at the pupil's 6.8 cm pixels that is far below the DM's 55 cm pitch).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.linalg
import scipy.special
from pydantic import BaseModel, ConfigDict, Field, model_validator

# (24/5 Gamma(6/5))^(5/6), the constant behind 6.88 (r/r0)^(5/3).
_VK_C: float = (24.0 / 5.0 * math.gamma(6.0 / 5.0)) ** (5.0 / 6.0)
# Phase PSD constant: Phi(f) = _PSD_C r0^(-5/3) (f^2 + 1/L0^2)^(-11/6), ~0.0229.
_PSD_C: float = _VK_C * math.gamma(11.0 / 6.0) ** 2 / (2.0 * math.pi ** (11.0 / 3.0))


class AtmosphereConfig(BaseModel):
    """The layered atmosphere (paper, Table 1).

    Attributes
    ----------
    r0_m
        Integrated Fried parameter at ``wavelength_ref_m``, m.
    wavelength_ref_m
        Wavelength at which ``r0_m`` is given, m.
    L0_m
        von Karman outer scale, m.
    fractions
        Fraction of the integrated Cn^2 (r0^(-5/3)) in each layer; must sum to
        1 within 0.05 and is normalised (the paper's values sum to 0.97).
    altitudes_m
        Layer altitudes, m (kept for reference; the bench has no cone effect).
    wind_speed_m_s
        Layer wind speeds, m/s.
    wind_direction_rad
        Direction of travel of each layer, rad from +x towards +y.
    fft_oversampling
        The initial FFT screen is this many times larger than the stored screen.
    n_subharmonics
        Levels of Lane subharmonics added to the initial FFT screen.
    margin_px
        Extra pixels of the stored screen beyond the pupil plus interpolation.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    r0_m: float = Field(default=0.165, gt=0)
    wavelength_ref_m: float = Field(default=500e-9, gt=0)
    L0_m: float = Field(default=75.0, gt=0)
    fractions: tuple[float, ...] = (0.51, 0.11, 0.06, 0.06, 0.10, 0.08, 0.05)
    altitudes_m: tuple[float, ...] = (0.0, 500.0, 1000.0, 2000.0, 4000.0, 8000.0, 16000.0)
    wind_speed_m_s: tuple[float, ...] = (6.7, 13.9, 20.8, 29.0, 29.0, 29.0, 29.0)
    wind_direction_rad: tuple[float, ...] = (
        0.0,
        math.pi / 3,
        -math.pi / 3,
        -math.pi,
        -4 * math.pi / 3,
        -math.pi / 6,
        math.pi / 8,
    )
    fft_oversampling: int = Field(default=2, ge=1, le=16)
    n_subharmonics: int = Field(default=3, ge=0, le=6)
    margin_px: int = Field(default=4, ge=1, le=64)

    @model_validator(mode="after")
    def _check_layers(self) -> AtmosphereConfig:
        n = len(self.fractions)
        if n == 0:
            raise ValueError("fractions must name at least one layer")
        for name in ("altitudes_m", "wind_speed_m_s", "wind_direction_rad"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} layers, fractions has {n}")
        if any(f < 0 for f in self.fractions):
            raise ValueError("fractions must be >= 0")
        # The paper's fractions sum to 0.97 (rounding); they are normalised
        # (see normalised_fractions), but a sum far from 1 is a typo.
        if abs(sum(self.fractions) - 1.0) > 0.05:
            raise ValueError(
                f"fractions must sum to 1 (within 0.05), got {sum(self.fractions):.4f}"
            )
        if any(v < 0 or not math.isfinite(v) for v in self.wind_speed_m_s):
            raise ValueError("wind_speed_m_s must be finite and >= 0")
        if not all(math.isfinite(a) for a in self.wind_direction_rad):
            raise ValueError("wind_direction_rad must be finite")
        if any(h < 0 or not math.isfinite(h) for h in self.altitudes_m):
            raise ValueError("altitudes_m must be finite and >= 0")
        return self

    @property
    def normalised_fractions(self) -> tuple[float, ...]:
        """``fractions`` divided by their sum, so the integrated r0 is exactly ``r0_m``."""
        total = sum(self.fractions)
        return tuple(f / total for f in self.fractions)


def von_karman_covariance(
    r_m: npt.ArrayLike, *, r0_m: float, L0_m: float
) -> npt.NDArray[np.float64]:
    """Phase covariance B(r) of von Karman turbulence, rad^2 at r0's wavelength.

    B(r) = (L0/r0)^(5/3) Gamma(11/6) / (2^(5/6) pi^(8/3)) C (2 pi r/L0)^(5/6)
    K_5/6(2 pi r/L0), C = (24/5 Gamma(6/5))^(5/6); B(0) ~ 0.0863 (L0/r0)^(5/3).
    """
    r = np.asarray(r_m, dtype=np.float64)
    pre = (L0_m / r0_m) ** (5.0 / 3.0) * math.gamma(11.0 / 6.0) * _VK_C
    pre /= 2.0 ** (5.0 / 6.0) * math.pi ** (8.0 / 3.0)
    x = 2.0 * math.pi * r / L0_m
    small = x < 1e-10
    xs = np.where(small, 1.0, x)
    out = pre * xs ** (5.0 / 6.0) * scipy.special.kv(5.0 / 6.0, xs)
    # Limit x -> 0: x^(5/6) K_5/6(x) -> 2^(-1/6) Gamma(5/6).
    return np.where(small, pre * 2.0 ** (-1.0 / 6.0) * math.gamma(5.0 / 6.0), out)


def von_karman_structure_function(
    r_m: npt.ArrayLike, *, r0_m: float, L0_m: float
) -> npt.NDArray[np.float64]:
    """Phase structure function D(r) = 2 (B(0) - B(r)), rad^2; ~6.88 (r/r0)^(5/3) for r << L0."""
    b0 = von_karman_covariance(0.0, r0_m=r0_m, L0_m=L0_m)
    return 2.0 * (b0 - von_karman_covariance(r_m, r0_m=r0_m, L0_m=L0_m))


def von_karman_psd(f_per_m: npt.ArrayLike, *, r0_m: float, L0_m: float) -> npt.NDArray[np.float64]:
    """Phase power spectral density, rad^2 m^2, at spatial frequency ``f_per_m`` (1/m)."""
    f = np.asarray(f_per_m, dtype=np.float64)
    return _PSD_C * r0_m ** (-5.0 / 3.0) * (f**2 + L0_m**-2) ** (-11.0 / 6.0)


def fft_phase_screen(
    rng: np.random.Generator,
    *,
    n_px: int,
    pixel_m: float,
    r0_m: float,
    L0_m: float,
    oversampling: int = 2,
    n_subharmonics: int = 3,
) -> npt.NDArray[np.float64]:
    """A von Karman phase screen (rad), ``(n_px, n_px)``, by FFT plus subharmonics.

    The FFT grid is ``oversampling`` times larger (to the next power of two)
    and only one corner is kept, so the periodicity of the FFT screen does not
    show; Lane et al. (1992) subharmonics (3 x 3 frequencies at 1/3^p of the
    grid's lowest frequency) restore the low-frequency power that the FFT grid
    misses, as in Johansson & Gavel (1994).
    """
    n_fft = 1 << max(5, math.ceil(math.log2(n_px * oversampling)))
    df = 1.0 / (n_fft * pixel_m)
    fx = np.fft.fftfreq(n_fft, d=pixel_m)
    f2 = fx[None, :] ** 2 + fx[:, None] ** 2
    amp = np.sqrt(von_karman_psd(np.sqrt(f2), r0_m=r0_m, L0_m=L0_m)) * df
    amp[0, 0] = 0.0  # piston carries no information
    cn = (rng.standard_normal((n_fft, n_fft)) + 1j * rng.standard_normal((n_fft, n_fft))) * amp
    # The real part of sum_f cn e^(2 pi i f x) has variance sum PSD df^2 = integral of PSD.
    screen = np.fft.ifft2(cn).real[:n_px, :n_px] * n_fft**2
    coords = np.arange(n_px) * pixel_m
    low = np.zeros((n_px, n_px))
    for p in range(1, n_subharmonics + 1):
        dfp = df / 3.0**p
        for iy in (-1, 0, 1):
            for ix in (-1, 0, 1):
                if ix == 0 and iy == 0:
                    continue
                psd = von_karman_psd(dfp * math.hypot(ix, iy), r0_m=r0_m, L0_m=L0_m)
                c = complex(rng.standard_normal(), rng.standard_normal()) * math.sqrt(psd) * dfp
                phase_y = np.exp(2j * math.pi * iy * dfp * coords)
                phase_x = np.exp(2j * math.pi * ix * dfp * coords)
                low += (c * np.outer(phase_y, phase_x)).real
    return screen + low - low.mean()


class ExtensionOperator:
    """Assemat et al. (2006) operators adding one column to an (m, m) screen.

    For a unit screen (r0 = 1 m) the new column at local x = m is
    ``A @ stencil + B @ noise`` with ``A = C_ns C_ss^-1`` and
    ``B B^T = C_nn - A C_sn`` (von Karman covariances). The stencil is the
    two nearest columns in full plus columns at 4, 8, 16, ... pixels back
    sampled every half-distance, so the large scales are conditioned too. A
    row is added by applying the same operators to the transposed screen
    (the covariance is isotropic and the screen square).

    Parameters
    ----------
    m_px
        Side of the stored (square) screen.
    pixel_m
        Pixel pitch, m.
    L0_m
        Outer scale, m.
    """

    def __init__(self, *, m_px: int, pixel_m: float, L0_m: float) -> None:
        rows: list[npt.NDArray[np.int64]] = []
        cols: list[npt.NDArray[np.int64]] = []
        all_rows = np.arange(m_px)
        for back in (1, 2):
            rows.append(all_rows)
            cols.append(np.full(m_px, m_px - back))
        back = 4
        while back <= m_px:
            step = max(1, back // 2)
            r = np.unique(np.append(np.arange(0, m_px, step), m_px - 1))
            rows.append(r)
            cols.append(np.full(r.size, m_px - back))
            back *= 2
        self.rows = np.concatenate(rows)
        self.cols = np.concatenate(cols)
        stencil_xy = np.stack([self.cols, self.rows], axis=1).astype(np.float64) * pixel_m
        new_xy = np.stack([np.full(m_px, m_px), all_rows], axis=1).astype(np.float64) * pixel_m

        def cov(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> npt.NDArray[Any]:
            r = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
            return von_karman_covariance(r, r0_m=1.0, L0_m=L0_m)

        c_ss = cov(stencil_xy, stencil_xy)
        c_ns = cov(new_xy, stencil_xy)
        c_nn = cov(new_xy, new_xy)
        # A tiny diagonal load (1e-10 of the variance) keeps the smooth
        # covariance matrix numerically positive definite.
        c_ss[np.diag_indices_from(c_ss)] *= 1.0 + 1e-10
        factor = scipy.linalg.cho_factor(c_ss)
        a = scipy.linalg.cho_solve(factor, c_ns.T).T
        cond = c_nn - a @ c_ns.T
        evals, evecs = np.linalg.eigh(0.5 * (cond + cond.T))
        b = evecs * np.sqrt(np.clip(evals, 0.0, None))
        self.a = a.astype(np.float32)
        self.b_unit = b  # float64, scaled per layer
        self.m_px = m_px

    def stencil(self, screen: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Stencil values of an (m, m) screen for a new column at x = m."""
        return screen[self.rows, self.cols]


class _FrozenLayer:
    """One infinite screen moving at a constant velocity (internal).

    The stored screen is an (m, m) square (the "valid square") inside a
    (3m, 3m) buffer, in the pupil's own orientation (no flips, so every
    array operation runs on unit-stride rows). As the sampled window moves
    by -v t, new columns/rows are drawn on whichever edge it approaches and
    the square slides; when it reaches the buffer edge it is copied back to
    the other end (amortised), so memory stays bounded for runs of any length.
    """

    def __init__(
        self,
        *,
        screen_m: npt.NDArray[np.float64],
        velocity_px_s: tuple[float, float],
        op: ExtensionOperator,
        b_scaled: npt.NDArray[np.float32],
        rng: np.random.Generator,
        n_px: int,
    ) -> None:
        m = op.m_px
        vx, vy = velocity_px_s
        # A layer moving along one axis only (the other speed below 1e-9 px/s,
        # i.e. < 1 px in 30 years) skips that axis's interpolation pass.
        self.moves_y = abs(vy) > 1e-9
        # opd(x, t) = screen(x - v t): the window moves by -v t in the screen.
        self.window_px_s = (-vx, -vy if self.moves_y else 0.0)
        self.op = op
        self.b = b_scaled
        self.rng = rng
        self.n = n_px
        self.m = m
        self.buf = np.zeros((3 * m, 3 * m), dtype=np.float32)
        self.buf[m : 2 * m, m : 2 * m] = screen_m
        # dx[:, j] = buf[:, j + 1] - buf[:, j], kept up to date as the screen
        # grows: it saves one pass of the bilinear interpolation per step.
        self.dx = np.zeros_like(self.buf)
        self.dx[m : 2 * m, m : 2 * m - 1] = np.diff(screen_m, axis=1)
        # The valid square: world index (px) of its first row/column, and its
        # first row/column in the buffer. The window starts at world (0, 0),
        # centred in the square.
        margin = (m - n_px - 1) // 2
        self.world0 = [-margin, -margin]  # (row, column)
        self.buf0 = [m, m]
        self.last_t_s = -math.inf

    def _add(self, axis: int, high: bool) -> None:
        """Draw one column (axis 1) or row (axis 0) on the high or low edge."""
        m = self.m
        size = self.buf.shape[axis]
        start = self.buf0[axis]
        if (high and start + m >= size) or (not high and start == 0):
            # Slide the valid square to the opposite end of the buffer.
            dest = 0 if high else size - m
            src = slice(start, start + m)
            dst = slice(dest, dest + m)
            if axis == 1:
                self.buf[:, dst] = self.buf[:, src]
                self.dx[:, dst] = self.dx[:, src]
            else:
                self.buf[dst, :] = self.buf[src, :]
                self.dx[dst, :] = self.dx[src, :]
            self.buf0[axis] = dest
        r, c = self.buf0
        square = self.buf[r : r + m, c : c + m]
        view = square if axis == 1 else square.T
        if not high:
            view = view[:, ::-1]  # the leading edge is always local column m
        new = self.op.a @ self.op.stencil(view)
        new += self.b @ self.rng.standard_normal(m, dtype=np.float32)
        rows, cols = slice(r, r + m), slice(c, c + m)
        if axis == 1:
            if high:
                self.buf[rows, c + m] = new
                np.subtract(new, self.buf[rows, c + m - 1], out=self.dx[rows, c + m - 1])
            else:
                self.buf[rows, c - 1] = new
                np.subtract(self.buf[rows, c], new, out=self.dx[rows, c - 1])
        else:
            row = r + m if high else r - 1
            self.buf[row, cols] = new
            np.subtract(new[1:], new[:-1], out=self.dx[row, c : c + m - 1])
        shift = 1 if high else -1
        if not high:
            self.buf0[axis] -= 1
        else:
            self.buf0[axis] += 1
        self.world0[axis] += shift

    def window(
        self, t_s: float
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], float, float]:
        """(n+1, n) blocks of the screen and of dx, and the fractions (fy, fx), at ``t_s``."""
        if t_s < self.last_t_s:
            raise ValueError(f"t_s={t_s} is before {self.last_t_s}: time must not go back")
        self.last_t_s = t_s
        py = self.window_px_s[1] * t_s
        px = self.window_px_s[0] * t_s
        iy, ix = math.floor(py), math.floor(px)
        need = self.n + 1
        m = self.m
        while ix + need > self.world0[1] + m:
            self._add(1, high=True)
        while ix < self.world0[1]:
            self._add(1, high=False)
        while iy + need > self.world0[0] + m:
            self._add(0, high=True)
        while iy < self.world0[0]:
            self._add(0, high=False)
        by = self.buf0[0] + iy - self.world0[0]
        bx = self.buf0[1] + ix - self.world0[1]
        rows = slice(by, by + need)
        cols = slice(bx, bx + self.n)
        return self.buf[rows, cols], self.dx[rows, cols], py - iy, px - ix


class LayeredAtmosphere:
    """The sum of the frozen-flow layers' OPD on the pupil grid.

    Parameters
    ----------
    config
        Layer parameters.
    pupil_px
        Pupil grid size n (the screens cover n x n pixels plus a margin).
    pixel_m
        Pupil pixel pitch, m.
    rng
        Random generator; all screens and extensions draw from it.

    Notes
    -----
    Time must not decrease between calls (the screens are generated as they
    advance and the old part is dropped). Layers are not scaled for the LGS
    cone: the WFS and the science path see the same OPD.
    """

    def __init__(
        self, config: AtmosphereConfig, *, pupil_px: int, pixel_m: float, rng: np.random.Generator
    ) -> None:
        if pupil_px < 4:
            raise ValueError(f"pupil_px must be >= 4, got {pupil_px}")
        if not pixel_m > 0:
            raise ValueError(f"pixel_m must be > 0, got {pixel_m}")
        self.config = config
        self.n_px = pupil_px
        self.pixel_m = pixel_m
        m = pupil_px + 1 + config.margin_px
        self._op = ExtensionOperator(m_px=m, pixel_m=pixel_m, L0_m=config.L0_m)
        # Phase (rad at wavelength_ref) -> OPD (m).
        to_m = config.wavelength_ref_m / (2.0 * math.pi)
        self._layers: list[_FrozenLayer] = []
        for frac, speed, theta in zip(
            config.normalised_fractions,
            config.wind_speed_m_s,
            config.wind_direction_rad,
            strict=True,
        ):
            if frac == 0:
                continue
            r0_layer_m = config.r0_m * frac ** (-3.0 / 5.0)
            screen = fft_phase_screen(
                rng,
                n_px=m,
                pixel_m=pixel_m,
                r0_m=r0_layer_m,
                L0_m=config.L0_m,
                oversampling=config.fft_oversampling,
                n_subharmonics=config.n_subharmonics,
            )
            # The unit-r0 operators scale as r0^(-5/6) in phase.
            b = (self._op.b_unit * r0_layer_m ** (-5.0 / 6.0) * to_m).astype(np.float32)
            # m/s -> px/s on the screen's grid
            v_px_s = (speed * math.cos(theta) / pixel_m, speed * math.sin(theta) / pixel_m)
            self._layers.append(
                _FrozenLayer(
                    screen_m=screen * to_m,
                    velocity_px_s=v_px_s,
                    op=self._op,
                    b_scaled=b,
                    rng=rng,
                    n_px=pupil_px,
                )
            )
        n = pupil_px
        self._row = np.empty((n + 1, n), dtype=np.float32)
        self._tmp = np.empty((n, n), dtype=np.float32)

    def accumulate(self, t_s: float, out: npt.NDArray[np.float32]) -> None:
        """Write the total OPD (m) at ``t_s`` into the float32 (n, n) array ``out``."""
        row, tmp = self._row, self._tmp
        for i, layer in enumerate(self._layers):
            block, dx, fy, fx = layer.window(t_s)
            # Bilinear, float32, in place: along x on n+1 rows, then along y.
            # The first layer is written straight into ``out`` (no zeroing pass).
            np.multiply(dx, np.float32(fx), out=row)
            row += block
            if not layer.moves_y:
                if i == 0:
                    np.copyto(out, row[:-1])
                else:
                    out += row[:-1]
                continue
            target = out if i == 0 else tmp
            np.subtract(row[1:], row[:-1], out=target)
            target *= np.float32(fy)
            target += row[:-1]
            if i > 0:
                out += tmp

    def opd_m(self, t_s: float) -> npt.NDArray[np.float64]:
        """Total OPD (m), (n, n) float64, at time ``t_s`` (s)."""
        out = np.empty((self.n_px, self.n_px), dtype=np.float32)
        self.accumulate(t_s, out)
        return out.astype(np.float64)

    def opd_series_m(self, t0_s: float, n_steps: int, dt_s: float) -> npt.NDArray[np.float32]:
        """OPD (m) at ``t0_s + k dt_s``, k < n_steps: (n_steps, n, n) float32 (half the memory)."""
        if n_steps < 0:
            raise ValueError(f"n_steps must be >= 0, got {n_steps}")
        if not dt_s >= 0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        out = np.empty((n_steps, self.n_px, self.n_px), dtype=np.float32)
        for k in range(n_steps):
            self.accumulate(t0_s + k * dt_s, out[k])
        return out
