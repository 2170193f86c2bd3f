"""Analytic test images shared by the estimator tests (exact pixel integrals, no sampling)."""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf


def gaussian_pixels(shape: tuple[int, int], x0: float, y0: float, sigma: float) -> np.ndarray:
    """A unit-flux Gaussian at (x0, y0) integrated exactly over each pixel (separable erf)."""
    ny, nx = shape
    ex = np.arange(nx + 1) - 0.5
    ey = np.arange(ny + 1) - 0.5
    gx = np.diff(0.5 * erf((ex - x0) / (math.sqrt(2) * sigma)))
    gy = np.diff(0.5 * erf((ey - y0) / (math.sqrt(2) * sigma)))
    return np.outer(gy, gx)
