"""Deformable mirror: 21 x 21 actuators in Fried geometry, separable influence.

Actuators sit on the corners of the 20 x 20 Shack-Hartmann subapertures
(Fried geometry), so the actuator pitch equals the subaperture size d and the
outer actuators lie on the edge of the circumscribed pupil. The influence
function is a separable Gaussian, ``exp(ln(c) ((x/d)^2 + (y/d)^2))``, with
coupling ``c`` (~15 %) at the neighbouring actuator: a continuous face-sheet
mirror's influence is close to this near its peak (its wings are a little
wider). Separability makes the surface a pair of small matrix products,
``B_y @ C @ B_x.T`` (n x 21 x 21 + n x 21 x n = n x 21 x (21 + n)
multiply-adds, about 0.61 M at n = 160), instead of a (n^2 x 441) matrix
product (11 M).

Commands and surface are OPD in metres (the reflection factor of 2 is folded
into the command), so a command of 1 m raises the OPD by 1 m at the actuator.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from sim_bench.pupil import grid_coordinates_m


def influence_1d(
    *, n_px: int, pixel_m: float, n_actuators: int, pitch_m: float, coupling: float
) -> npt.NDArray[np.float64]:
    """The 1-D influence matrix ``(n_px, n_actuators)``: actuator k at pixel rows.

    Parameters
    ----------
    n_px, pixel_m
        Pupil grid (pixel centres at ``(i - (n_px - 1) / 2) * pixel_m``).
    n_actuators
        Actuators along the axis, centred on the grid.
    pitch_m
        Actuator pitch, m.
    coupling
        Influence of an actuator at its neighbour, in (0, 1).
    """
    if not 0.0 < coupling < 1.0:
        raise ValueError(f"coupling must be in (0, 1), got {coupling}")
    x = grid_coordinates_m(n_px, pixel_m)
    act = (np.arange(n_actuators) - (n_actuators - 1) / 2.0) * pitch_m
    u = (x[:, None] - act[None, :]) / pitch_m
    b = np.exp(math.log(coupling) * u**2)
    # Far wings underflow to float32 denormals, which are ~100x slower in
    # matrix products; below 1e-9 of the peak they are set to zero.
    b[b < 1e-9] = 0.0
    return b


class DeformableMirror:
    """Separable-influence DM on the pupil grid.

    Parameters
    ----------
    n_px, pixel_m
        Pupil grid.
    n_actuators
        Actuators per side (21).
    pitch_m
        Actuator pitch (the subaperture size), m.
    coupling
        Neighbour coupling of the influence function.
    """

    def __init__(
        self, *, n_px: int, pixel_m: float, n_actuators: int, pitch_m: float, coupling: float
    ) -> None:
        b = influence_1d(
            n_px=n_px,
            pixel_m=pixel_m,
            n_actuators=n_actuators,
            pitch_m=pitch_m,
            coupling=coupling,
        )
        self.n_actuators = n_actuators
        self.basis_1d = b  # float64, for calibration
        self._b32: npt.NDArray[np.float32] = b.astype(np.float32)
        self._b32_t: npt.NDArray[np.float32] = np.ascontiguousarray(self._b32.T)

    @property
    def n_commands(self) -> int:
        """Number of actuators (n_actuators^2); commands are ordered [y, x]."""
        return self.n_actuators**2

    def surface_m(self, commands_m: npt.NDArray[np.floating]) -> npt.NDArray[np.float32]:
        """OPD (m), (n_px, n_px) float32, for ``n_actuators^2`` commands (m) ordered [y, x]."""
        c = np.asarray(commands_m, dtype=np.float32).reshape(self.n_actuators, self.n_actuators)
        return (self._b32 @ c @ self._b32_t).astype(np.float32, copy=False)

    def mode_overlaps(self, maps: npt.NDArray[np.floating]) -> npt.NDArray[np.float64]:
        """``(k, n_actuators^2)`` inner products sum(map_k * influence_a) of maps (k, n, n)."""
        b = self.basis_1d
        m = np.asarray(maps, dtype=np.float64)
        return np.einsum("ya,kyx,xb->kab", b, m, b).reshape(m.shape[0], -1)
