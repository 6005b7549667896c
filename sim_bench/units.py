"""Unit conversions of the simulator, each defined once.

Names read as "<unit> per <unit>": multiply a value in the second unit to
get the first (``focus_m * NM_PER_M`` is nm; ``alt_km * M_PER_KM`` is m).
The float values are those the modules used before they shared them, so
the simulated data sets are unchanged to the bit.
"""

from __future__ import annotations

import math
from typing import Final

NM_PER_M: Final = 1e9
M_PER_KM: Final = 1e3
S_PER_HOUR: Final = 3600.0
ARCSEC_PER_RAD: Final = 180.0 / math.pi * 3600.0
RAD_PER_ARCSEC: Final = math.pi / (180.0 * 3600.0)
