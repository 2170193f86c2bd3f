"""A toy sky for the engine's unit tests: mock instruments whose frames answer the star's position.

Not a simulator (the HIL tests run the real one): a flat sky with a 3 % glow at the vortex
centre, a Gaussian star when it is far from the vortex, and near it a symmetric ring plus an odd
term built so that the outer ΔI is exactly the model's a·T.  The telescope is the exact mock;
the star sits at vortex centre + initial offset + the offsets commanded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from instruments.camera import CameraSettings
from instruments.mock import MockCamera, MockTelescope
from qacitsd.core.estimator import differential_intensities
from qacitsd.core.model import QacitsModel

SKY_DN_PER_S = 7600.0     # ≈ 3 800 DN per 0.5 s coadd
STAR_DN_PER_S = 2.0e7     # F_psf per second of integration


@dataclass
class ToySky:
    """The truth of the toy: where the vortex and the star are, and what is in the way."""

    model: QacitsModel
    lod_px: float
    vortex_px: tuple[float, float] = (542.4, 496.7)
    initial_offset_lod: tuple[float, float] = (0.3, -0.2)
    dome_closed: bool = False
    nan_frames: int = 0                 # the next N coronagraphic frames of nan_itime_s
    nan_itime_s: float = 0.5
    transparency: float = 1.0           # the sky's: 0.5 is a cirrus that halves the star
    seed: int = 1
    camera: MockCamera = field(default_factory=MockCamera)
    telescope: MockTelescope = field(default_factory=MockTelescope)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._odd_gain = 1.0
        self._odd_gain = self._calibrate_odd_term()
        self.camera.frame_factory = self.render

    # ------------------------------------------------------------------ truth
    def star_px(self) -> tuple[float, float]:
        """The star on the full frame now."""
        px, py = self.telescope.position_px
        return (self.vortex_px[0] + self.initial_offset_lod[0] * self.lod_px + px,
                self.vortex_px[1] + self.initial_offset_lod[1] * self.lod_px + py)

    def tt_lod(self) -> tuple[float, float]:
        """True tip-tilt: star − vortex centre, λ/D_L."""
        sx, sy = self.star_px()
        return ((sx - self.vortex_px[0]) / self.lod_px, (sy - self.vortex_px[1]) / self.lod_px)

    # ------------------------------------------------------------------ images
    def _grid(self, s: CameraSettings) -> tuple[np.ndarray, np.ndarray]:
        x0, y0 = s.origin_px
        yy, xx = np.mgrid[y0:y0 + s.subarray, x0:x0 + s.subarray]
        return xx.astype(float), yy.astype(float)

    def _coronagraphic(self, xx: np.ndarray, yy: np.ndarray, tt: tuple[float, float]
                       ) -> np.ndarray:
        """Light per second of a star at tt (λ/D_L) behind the vortex."""
        dx, dy = xx - self.vortex_px[0], yy - self.vortex_px[1]
        r = np.hypot(dx, dy) / self.lod_px
        ring = np.exp(-0.5 * ((r - 2.0) / 0.6) ** 2)
        odd = self._odd_gain * ring * (tt[0] * dx + tt[1] * dy) / (r * self.lod_px + 1e-9)
        return STAR_DN_PER_S * 5e-5 * (ring + odd)

    def _calibrate_odd_term(self) -> float:
        """Scale the odd term so that the outer ΔI of a star at T is the model's a·T."""
        s = CameraSettings(1.0, 1, 128, 2, (478, 433))
        xx, yy = self._grid(s)
        img = self._coronagraphic(xx, yy, (0.1, 0.0))
        center = (self.vortex_px[0] - 478, self.vortex_px[1] - 433)
        di = differential_intensities(img, center, self.lod_px, STAR_DN_PER_S)
        return self.model.outer.a * 0.1 / di.outer[0]

    def render(self, s: CameraSettings) -> np.ndarray:
        """One frame in DN (summed over coadds) for the camera's current settings."""
        xx, yy = self._grid(s)
        exptime = s.itime_s * s.coadds
        dx, dy = xx - self.vortex_px[0], yy - self.vortex_px[1]
        rate = SKY_DN_PER_S * (1.0 + 0.03 * np.exp(-0.5 * (dx * dx + dy * dy) / 144.0))
        sx, sy = self.star_px()
        tt = self.tt_lod()
        if not self.dome_closed:
            if math.hypot(*tt) < 3.0:
                rate = rate + self.transparency * self._coronagraphic(xx, yy, tt)
            else:
                sigma = self.lod_px / 2.3548
                core = np.exp(-0.5 * ((xx - sx) ** 2 + (yy - sy) ** 2) / sigma**2)
                rate = rate + self.transparency * STAR_DN_PER_S * core / (2 * math.pi * sigma**2)
        img = rate * exptime
        img = img + self._rng.normal(0.0, 1.0, img.shape) * np.sqrt(img / 4.0)
        if self.nan_frames > 0 and s.itime_s == self.nan_itime_s and math.hypot(*tt) < 3.0:
            self.nan_frames -= 1
            img[:] = np.nan
        return img.astype(np.float32)
