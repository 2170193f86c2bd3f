"""The off-axis PSF: its fit and flux, and the checks that refuse an F_psf that cannot be trusted.

F_psf normalises every differential intensity: a saturated PSF makes it too low and every
estimate too large (and the loop's gain with it), a wrong star or a cloud scales them all.
`measure_off_axis_psf` (plain work on arrays, run off the event loop by the phases) fits the
PSF, measures its flux with the one `psf_flux`, and refuses, with the reason and what to do:
a peak above the camera's linear limit, a centre far from where the nod should have put the
star, a width that is not a star's core, a flux that is not positive or off the star's
expected flux.  `transparency` follows the region flux of science frames against F_psf.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from instruments.camera import CameraLimits
from instruments.frame import Frame
from qacitsd.calibration import CalibrationError, PsfFit, fit_psf
from qacitsd.core.estimator import psf_flux
from qacitsd.core.measure import star_peak_per_coadd
from qacitsd.core.model import QacitsModel
from qacitsd.settings import CalibrationParams

Vec2 = tuple[float, float]

TRANSPARENCY_REFERENCE_FRAMES = 3   # science frames whose region flux is the reference
PEAK_TARGET = 0.8                   # an ITIME hint aims at this fraction of the linear limit


class PsfRefused(Exception):  # noqa: N818 - a refusal with its code, raised as a phase fault
    """The off-axis PSF cannot be trusted: `code` and a `reason` with what to do about it."""

    def __init__(self, code: str, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


@dataclass(frozen=True)
class PsfMeasurement:
    """A trusted off-axis PSF: its fit (frame px), flux (DN in the frame), full-frame position."""

    fit: PsfFit
    flux_dn: float
    star_px: Vec2
    peak_per_coadd_dn: float

    def rate_dn_per_s(self, exptime_s: float) -> float:
        """F_psf as stored: DN per second of integration (ITIME × COADDS)."""
        return self.flux_dn / exptime_s


def fit_psf_near(frame: Frame, image: np.ndarray, guess_full_px: Vec2,
                 params: CalibrationParams, lod_px: float) -> PsfFit:
    """The PSF's core fitted near `guess_full_px` in the sky-subtracted `image` of `frame`."""
    try:
        return fit_psf(image, frame.from_full_frame(*guess_full_px), mask=frame.mask,
                       search_px=params.psf_search_px, lod_px=lod_px,
                       min_snr=params.psf_min_snr)
    except CalibrationError as exc:
        raise PsfRefused(f"psf_{exc.reason}", f"off-axis PSF: {exc}") from exc


def measure_off_axis_psf(frame: Frame, sky: np.ndarray, expected_full_px: Vec2, *,
                         params: CalibrationParams, limits: CameraLimits | None,
                         lod_px: float, model: QacitsModel) -> PsfMeasurement:
    """Fit, flux and checks of the off-axis PSF in `frame` (its sky frame given); PsfRefused
    says what cannot be trusted."""
    image = np.asarray(frame.pixels, dtype=np.float64) - sky
    fit = fit_psf_near(frame, image, expected_full_px, params, lod_px)
    peak = star_peak_per_coadd(np.asarray(frame.pixels), sky, frame.mask, fit.position_px,
                               lod_px, model, frame.coadds)
    limit = limits.linear_limit_dn if limits is not None else None
    if limit is not None and math.isfinite(peak) and peak > limit:
        raise PsfRefused("psf_saturated", (
            f"off-axis PSF: its peak reads {peak:.0f} DN per coadd, above the camera's "
            f"linear limit {limit:.0f} DN: F_psf would come out too low and every estimate "
            f"too large; {shorter_itime_hint(frame, peak, limit, limits)}"))
    star = frame.to_full_frame(*fit.position_px)
    miss_px = math.hypot(star[0] - expected_full_px[0], star[1] - expected_full_px[1])
    if miss_px > params.psf_max_miss_lod * lod_px:
        raise PsfRefused("psf_implausible", (
            f"off-axis PSF found at ({star[0]:.1f}, {star[1]:.1f}) px, {miss_px:.1f} px "
            f"({miss_px / lod_px:.2f} λ/D_L) from where the nod should have put it "
            f"({expected_full_px[0]:.1f}, {expected_full_px[1]:.1f}), beyond "
            f"calibration.psf_max_miss_lod {params.psf_max_miss_lod:g}: check the "
            "acquisition, calibration.psf_offset_px and the command mapping"))
    fwhm_lod = fit.fwhm_px / lod_px
    lo, hi = params.psf_fwhm_lod
    if not lo <= fwhm_lod <= hi:
        raise PsfRefused("psf_implausible", (
            f"off-axis PSF FWHM {fit.fwhm_px:.2f} px ({fwhm_lod:.2f} λ/D_L) outside "
            f"calibration.psf_fwhm_lod [{lo:g}, {hi:g}]: not a star's core (a hot-pixel "
            "cluster, a cosmic ray, a defocused or saturated PSF)"))
    try:
        flux_dn = psf_flux(image, fit.position_px, lod_px, radius_lod=model.psf_radius_lod,
                           sky_annulus_lod=model.psf_sky_annulus_lod, mask=frame.mask)
    except ValueError as exc:
        raise PsfRefused("psf_flux", f"off-axis PSF flux: {exc}") from exc
    if not (math.isfinite(flux_dn) and flux_dn > 0):
        raise PsfRefused("psf_flux", f"off-axis PSF flux {flux_dn:g} DN is not positive")
    expected = params.expected_psf_flux_dn_per_s
    if expected > 0:
        check_flux_ratio(flux_dn / frame.exptime_s, expected, params.psf_flux_factor,
                         "the star's expected", "calibration.expected_psf_flux_dn_per_s")
    return PsfMeasurement(fit, flux_dn, star, peak)


def check_flux_ratio(rate: float, reference: float, factor: float, what: str,
                     where: str) -> float:
    """rate / reference, or PsfRefused when it is beyond `factor` either way."""
    ratio = rate / reference
    if not 1.0 / factor <= ratio <= factor:
        raise PsfRefused("psf_flux_inconsistent", (
            f"F_psf {rate:.4g} DN/s is {ratio:.3g} × {what} {reference:.4g} DN/s ({where}), "
            f"beyond calibration.psf_flux_factor {factor:g}: clouds, another filter or pupil, "
            "or another star; every estimate would be off by that factor"))
    return ratio


def shorter_itime_hint(frame: Frame, peak_dn: float, limit_dn: float,
                       limits: CameraLimits | None) -> str:
    """What ITIME would keep the PSF's peak at 80 % of the linear limit, if the camera can."""
    itime = frame.itime_s * PEAK_TARGET * limit_dn / peak_dn
    subarray = int(frame.pixels.shape[0])
    shortest = limits.min_itime_s.get(subarray, 0.0) if limits is not None else 0.0
    if itime >= shortest:
        return (f"shorten calibration.psf_itime_s (now {frame.itime_s:g} s) to ≤ {itime:.3g} s"
                " (more calibration.psf_coadds keep the signal)")
    return (f"even the camera's shortest ITIME for a {subarray} px sub-array ({shortest:g} s) "
            f"is too long (≤ {itime:.3g} s would do): a neutral-density filter or a smaller "
            "sub-array")


def transparency(reference: list[float], estimate: Mapping[str, Any] | None
                 ) -> dict[str, Any] | None:
    """The latest science frame's region flux (over F_psf) against the median of the first
    TRANSPARENCY_REFERENCE_FRAMES (kept in `reference`, which this extends); None when the
    estimate says nothing (invalid, no flux).

    The star sits on the vortex, so the regions' flux follows the sky's transparency: a ratio
    that drifts from 1 says F_psf, and with it every estimate's scale, is out of date.
    """
    if not estimate or not estimate.get("valid"):
        return None
    flux = float(estimate.get("region_flux", math.nan))
    if not (math.isfinite(flux) and flux > 0):
        return None
    if len(reference) < TRANSPARENCY_REFERENCE_FRAMES:
        reference.append(flux)
    median = float(np.median(reference))
    return {"region_flux": flux, "reference": median, "ratio": flux / median,
            "reference_frames": len(reference)}
