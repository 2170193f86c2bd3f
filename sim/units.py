"""Angular units of the simulator: one place for radians → mas and the λ/D_L resolution element."""

from __future__ import annotations

import math

MAS_PER_RAD = math.degrees(1.0) * 3600.0e3


def lod_mas(wavelength_m: float, lyot_diameter_m: float) -> float:
    """λ/D_L in milliarcseconds."""
    return wavelength_m / lyot_diameter_m * MAS_PER_RAD
