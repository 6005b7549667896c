"""Zernike modes: Noll convention, orthonormality, and exact weighted separation."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bench.pupil import keck_pupil
from sim_bench.zernike import ModeProjector, noll_orders, polar_grid, zernike, zernike_basis


def test_noll_table_start() -> None:
    # Noll (1976) Table 1: j -> (n, m), cos terms (m > 0) at even j.
    expected = [(0, 0), (1, 1), (1, -1), (2, 0), (2, -2), (2, 2), (3, -1), (3, 1)]
    expected += [(3, -3), (3, 3), (4, 0), (4, 2), (4, -2), (4, 4), (4, -4)]
    assert [noll_orders(j) for j in range(1, 16)] == expected
    with pytest.raises(ValueError, match="Noll index"):
        noll_orders(0)


def test_low_order_closed_forms() -> None:
    rho = np.linspace(0.0, 1.0, 7)[:, None] * np.ones((1, 5))
    theta = np.linspace(-np.pi, np.pi, 5)[None, :] * np.ones((7, 1))
    np.testing.assert_allclose(zernike(4, rho, theta), np.sqrt(3) * (2 * rho**2 - 1))
    np.testing.assert_allclose(zernike(5, rho, theta), np.sqrt(6) * rho**2 * np.sin(2 * theta))
    np.testing.assert_allclose(zernike(6, rho, theta), np.sqrt(6) * rho**2 * np.cos(2 * theta))


def test_orthonormal_on_circular_grid() -> None:
    # Unobstructed disk sampled by 160 px: the Gram matrix is the identity up to
    # the pixelisation of the rim; measured max deviation 0.0020 for j <= 21.
    n_px = 160
    basis = zernike_basis(range(1, 22), n_px=n_px)
    rho, _ = polar_grid(n_px=n_px)
    disk = rho <= 1.0
    flat = basis.reshape(basis.shape[0], -1)[:, disk.ravel()]
    gram = flat @ flat.T / disk.sum()
    assert np.max(np.abs(gram - np.eye(len(gram)))) < 0.005


def test_basis_zero_outside_unit_disk() -> None:
    basis = zernike_basis([4, 6], n_px=64)
    rho, _ = polar_grid(n_px=64)
    assert np.all(basis[:, rho > 1.0] == 0.0)
    assert np.any(basis[:, rho <= 1.0] != 0.0)


def test_projector_separates_modes_exactly_on_keck_pupil() -> None:
    pupil = keck_pupil(n_px=96)
    js = list(range(2, 12))
    basis = zernike_basis(js, n_px=96)
    proj = ModeProjector(basis=basis, weights=pupil.amplitude)
    rng = np.random.default_rng(3)
    coeffs_m = rng.normal(0.0, 100e-9, size=(4, len(js)))
    residual = rng.normal(0.0, 20e-9, size=(96, 96))
    # A residual made orthogonal (in the weighted sense) to the modes stays put.
    residual = proj.remove(residual)
    opd = np.tensordot(coeffs_m, basis, axes=1) + residual
    np.testing.assert_allclose(proj.coefficients(opd), coeffs_m, rtol=0, atol=1e-15)
    np.testing.assert_allclose(proj.coefficients(opd[0]), coeffs_m[0], rtol=0, atol=1e-15)
    inside = pupil.amplitude > 0
    np.testing.assert_allclose(
        proj.remove(opd)[:, inside], np.broadcast_to(residual, opd.shape)[:, inside], atol=1e-15
    )
    # Plain inner products would NOT separate them: focus and piston-like modes
    # overlap on the obscured pupil, which is why the projector exists.
    w = pupil.amplitude.astype(np.float64)
    naive = (basis[2] * w * opd[0]).sum() / (basis[2] ** 2 * w).sum()
    assert abs(naive - coeffs_m[0, 2]) > 1e-10


def test_projector_float32_stack() -> None:
    pupil = keck_pupil(n_px=64)
    basis = zernike_basis([4, 5, 6], n_px=64)
    proj = ModeProjector(basis=basis, weights=pupil.amplitude)
    opd = (np.tensordot(np.array([50e-9, -20e-9, 200e-9]), basis, axes=1)).astype(np.float32)
    c = proj.coefficients(np.stack([opd, 2 * opd]))
    assert c.dtype == np.float32 and c.shape == (2, 3)
    np.testing.assert_allclose(c[1], [100e-9, -40e-9, 400e-9], rtol=1e-4)


def test_unit_modes_on_the_lit_keck_pupil_have_the_documented_rms() -> None:
    # docs/conventions.md: the RMS is over the unit disk; over the lit Keck pupil
    # (transmission-weighted, piston removed) a unit Z4 is 0.809 and Z5/Z6 0.878,
    # so the 200 nm diversity is 176 nm of actual wavefront
    amp = keck_pupil().amplitude.astype(np.float64)
    w = amp / amp.sum()
    rms = []
    for z in zernike_basis([4, 5, 6], n_px=amp.shape[0]):
        mean = float((w * z).sum())
        rms.append(float(np.sqrt((w * (z - mean) ** 2).sum())))
    assert rms == pytest.approx([0.809, 0.878, 0.878], abs=2e-3)
