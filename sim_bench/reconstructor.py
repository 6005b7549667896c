"""Least-squares modal-filtered reconstructor for the LGS loop.

1. Interaction matrix D (n_slopes x n_actuators): poke each actuator with a
   unit command and record the geometric slopes.
2. The LGS cannot measure piston, tip, tilt or focus, so their slope
   signatures S (tip, tilt and focus on the pupil; piston has none) are
   projected out of every measurement: F = I - S S^+.
3. Truncated SVD of F D (computed as an eigen-decomposition of
   (F D)^T (F D)): singular values below ``rcond`` times the largest are
   dropped (waffle, which Fried geometry cannot see, and the actuators
   outside the pupil, whose columns are ~0), giving R0 = V S^-1 U^T.
4. The commands are kept out of the same modes: with Z (4 x n_actuators) the
   pupil-weighted inner products of each influence function with Z1..Z4,
   P = I - Z^T (Z Z^T)^-1 Z makes every DM shape orthogonal (pupil-weighted)
   to piston, tip, tilt and focus, so the loop leaves the atmospheric focus
   in the residual exactly. The reconstructor is R = P R0 F.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from sim_bench.dm import DeformableMirror
from sim_bench.wfs import ShackHartmann


def interaction_matrix(wfs: ShackHartmann, dm: DeformableMirror) -> npt.NDArray[np.float64]:
    """Slopes (rad) per unit command (m) of each actuator: (n_slopes, n_actuators^2)."""
    b = dm.basis_1d
    n_a = dm.n_actuators
    cols = []
    for ay in range(n_a):
        # One row of actuators at a time bounds the memory to n_a maps.
        maps = b[None, :, ay, None] * b.T[:, None, :]  # (n_a, n, n): actuator (ay, ax)
        cols.append(wfs.slopes_stack(maps))
    return np.concatenate(cols, axis=0).T


def filtered_reconstructor(
    interaction: npt.NDArray[np.float64],
    *,
    slope_modes: npt.NDArray[np.float64],
    command_modes: npt.NDArray[np.float64],
    rcond: float,
) -> tuple[npt.NDArray[np.float64], int]:
    """R = P pinv_rcond(F D) F (see the module notes).

    Parameters
    ----------
    interaction
        D, (n_slopes, n_commands).
    slope_modes
        (n_slopes, k) slope signatures removed from the measurements.
    command_modes
        (k2, n_commands) linear functionals forced to zero on the commands.
    rcond
        Relative singular-value threshold of the truncated SVD.

    Returns
    -------
    reconstructor
        (n_commands, n_slopes).
    n_kept
        Number of singular modes kept.
    """
    if not 0.0 < rcond < 1.0:
        raise ValueError(f"rcond must be in (0, 1), got {rcond}")
    n_s = interaction.shape[0]
    filt = np.eye(n_s) - slope_modes @ np.linalg.pinv(slope_modes)
    fd = filt @ interaction
    # Truncated SVD through the eigen-decomposition of (F D)^T (F D):
    # singular values s = sqrt(eigenvalues), pinv = V S^-2 V^T (F D)^T. Twice
    # as fast as an SVD here, and exact enough: the kept s^2 are >= rcond^2 =
    # 1.6e-3 of the largest, far above the float64 rounding of the product.
    evals, evecs = np.linalg.eigh(fd.T @ fd)
    keep = evals > rcond**2 * evals.max()
    v = evecs[:, keep]
    r0 = (v / evals[keep]) @ (v.T @ fd.T)
    z = command_modes
    proj = np.eye(z.shape[1]) - z.T @ np.linalg.solve(z @ z.T, z)
    return proj @ r0 @ filt, int(keep.sum())
