"""Stellar photometry: photons per exposure collected by Keck I and detected by TRICK.

photons = zero point(band) * 10^(-0.4 m) * collecting area * exposure * throughput,
with the zero points and band centres of ``conventions.md``.

Defaults (see docs/simulator.md):

- collecting area 72.05 m^2: the transmitting area of :func:`sim_bench.pupil.keck_pupil`
  (36 segments of 2.105 m^2 = 75.78 m^2, less 3.19 m^2 of ring 1 behind the
  2.6 m central obscuration and 0.54 m^2 of spiders);
- throughput 0.30: end-to-end from the top of the atmosphere to detected
  electrons for the Keck I AO bench feeding TRICK in the near-IR, a product
  of about 0.90 (three aluminium telescope mirrors) x 0.60 (AO bench relay,
  DM, dichroics and TRICK's pick-off and optics) x 0.70 (filter and cold
  optics) x 0.80 (H2RG quantum efficiency).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

from service.sampling import BAND_CENTRE_M

Band = Literal["H", "K", "Ks"]

KECK_COLLECTING_AREA_M2: Final = 72.05
DEFAULT_THROUGHPUT: Final = 0.30


@dataclass(frozen=True)
class BandData:
    """One photometric band (conventions.md): centre and width in m, photons/s/m^2 at mag 0."""

    centre_m: float
    width_m: float
    zero_point_photons_s_m2: float


# conventions.md gives um; converted to m here, at the boundary. The centres
# are the shared contract's (service.sampling), which the daemon's resampling uses.
_C = BAND_CENTRE_M
BANDS: Final[dict[str, BandData]] = {
    "H": BandData(centre_m=_C["H"], width_m=0.29e-6, zero_point_photons_s_m2=2.85e9),
    "K": BandData(centre_m=_C["K"], width_m=0.41e-6, zero_point_photons_s_m2=1.90e9),
    "Ks": BandData(centre_m=_C["Ks"], width_m=0.32e-6, zero_point_photons_s_m2=1.49e9),
}


def band_data(band: str) -> BandData:
    """The :class:`BandData` of ``band`` (H, K or Ks); ValueError naming the bands otherwise."""
    try:
        return BANDS[band]
    except KeyError:
        raise ValueError(f"band must be one of {', '.join(BANDS)}, got {band!r}") from None


def photons_per_exposure(
    *,
    band: str,
    magnitude: float,
    exptime_s: float,
    collecting_area_m2: float = KECK_COLLECTING_AREA_M2,
    throughput: float = DEFAULT_THROUGHPUT,
) -> float:
    """Mean detected photo-electrons from a star of ``magnitude`` in one exposure."""
    if not exptime_s > 0:
        raise ValueError(f"exptime_s must be > 0, got {exptime_s}")
    if not collecting_area_m2 > 0:
        raise ValueError(f"collecting_area_m2 must be > 0, got {collecting_area_m2}")
    if not 0 < throughput <= 1:
        raise ValueError(f"throughput must be in (0, 1], got {throughput}")
    zp = band_data(band).zero_point_photons_s_m2
    return zp * 10.0 ** (-0.4 * magnitude) * collecting_area_m2 * exptime_s * throughput
