"""One frame → one trusted (or refused) tip-tilt estimate: sky, mask, star presence, saturation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from qacitsd.core.apertures import annulus_median, crop, disk_box
from qacitsd.core.estimator import (
    DifferentialIntensities,
    TipTiltEstimate,
    differential_intensities,
    estimate_tiptilt,
    region_weights,
)
from qacitsd.core.model import QacitsModel

Vec2 = tuple[float, float]
NAN2: Vec2 = (math.nan, math.nan)


@dataclass(frozen=True)
class FrameChecks:
    """What makes a frame untrustworthy besides the estimator's own validity."""

    min_region_flux: float = 0.002            # (inner + outer flux) / F_psf: a star is there
    # the level a star's light is measured above: an annulus just outside the outer region
    background_annulus_lod: tuple[float, float] = (3.2, 4.5)
    linear_limit_dn: float | None = None      # per coadd: above it the core is saturated


@dataclass(frozen=True)
class FrameEstimate:
    """The estimate of one frame, the reason it is not trusted (empty when valid), the checks."""

    valid: bool
    reason: str
    tt_lod: Vec2                      # what the loop would act on (NaN when invalid)
    estimate: TipTiltEstimate | None
    di: DifferentialIntensities | None
    region_flux: float                # (inner + outer) flux over F_psf, above the local level
    peak_per_coadd_dn: float          # brightest good pixel of the regions, per coadd

    def as_dict(self, mas_per_lod: float) -> dict[str, object]:
        """JSON-ready form for telemetry and the archive (NaN stays NaN; the wire nulls it)."""
        est, di = self.estimate, self.di
        tt_mas = [v * mas_per_lod for v in self.tt_lod]
        return {
            "valid": self.valid, "reason": self.reason, "tt_lod": list(self.tt_lod),
            "tt_mas": tt_mas,
            "tt_outer_lod": list(est.tt_outer) if est else list(NAN2),
            "tt_inner_lod": list(est.tt_inner) if est else list(NAN2),
            "tt_combined_lod": list(est.tt_combined) if est else list(NAN2),
            "source": est.source if est else "",
            "di_outer": list(di.outer) if di else list(NAN2),
            "di_inner": list(di.inner) if di else list(NAN2),
            "bad_fraction": est.bad_fraction if est else math.nan,
            "flux_inner": di.flux_inner if di else math.nan,
            "flux_outer": di.flux_outer if di else math.nan,
            "region_flux": self.region_flux, "peak_per_coadd_dn": self.peak_per_coadd_dn,
        }


def _refused(reason: str, *, est: TipTiltEstimate | None = None,
             di: DifferentialIntensities | None = None, region_flux: float = math.nan,
             peak: float = math.nan) -> FrameEstimate:
    return FrameEstimate(False, reason, NAN2, est, di, region_flux, peak)


def estimate_frame(
    pixels: npt.ArrayLike,
    *,
    sky: npt.ArrayLike | None,
    mask: npt.ArrayLike | None,
    center_px: Vec2,
    lod_px: float,
    psf_flux_dn: float,
    model: QacitsModel,
    coadds: int,
    combine: Literal["outer", "combined"] = "outer",
    checks: FrameChecks = FrameChecks(),
) -> FrameEstimate:
    """Estimate one coronagraphic frame (pixels of the array given, centre in those pixels).

    Refused (valid False, with the reason): a frame of another shape than its sky, a frame with
    no star on the vortex (dome closed, star lost: ΔI ≈ 0 would read as "centred"), a
    saturated core, and whatever the estimator itself does not trust (NaNs or bad pixels
    over too much of a region, beyond the models' ranges).
    """
    image = np.asarray(pixels)
    if image.ndim != 2:
        return _refused(f"frame is not 2-D (shape {image.shape})")
    if sky is not None and np.shape(sky) != image.shape:
        return _refused(f"frame shape {image.shape} differs from its sky frame "
                        f"{np.shape(sky)}")
    if mask is not None and np.shape(mask) != image.shape:
        return _refused(f"frame shape {image.shape} differs from its bad-pixel mask "
                        f"{np.shape(mask)}")
    try:
        di = differential_intensities(
            image, center_px, lod_px, psf_flux_dn, sky=sky, mask=mask,
            inner_radius_lod=model.inner_radius_lod, outer_radius_lod=model.outer_radius_lod,
            max_bad_fraction=model.max_bad_fraction)
    except ValueError as exc:
        return _refused(f"cannot estimate: {exc}")
    est = estimate_tiptilt(di, model, combine=combine)
    # A sky that moved since the sky frame leaves a uniform residual: ΔI cancels it (equal
    # halves), but it would fake or hide the star in the regions' flux.  Measure that flux
    # above the local level around the regions.
    level = _local_level(image, sky, mask, center_px, lod_px, checks.background_annulus_lod)
    area_px = math.pi * (model.outer_radius_lod * lod_px) ** 2
    region_flux = di.flux_inner + di.flux_outer - level * area_px / psf_flux_dn
    peak = star_peak_per_coadd(image, sky, mask, center_px, lod_px, model, coadds)
    if di.flagged:   # NaNs or bad pixels over too much of a region: nothing else is known
        return _refused(est.reason or "a region lost too much of its area to bad pixels",
                        est=est, di=di, region_flux=region_flux, peak=peak)
    if not math.isfinite(region_flux) or region_flux < checks.min_region_flux:
        return _refused(f"no star on the vortex: region flux {region_flux:.2e} of F_psf, "
                        f"below {checks.min_region_flux:g}", est=est, di=di,
                        region_flux=region_flux, peak=peak)
    if checks.linear_limit_dn is not None and peak > checks.linear_limit_dn:
        return _refused(f"saturated core: {peak:.0f} DN per coadd above the linear limit "
                        f"{checks.linear_limit_dn:g}", est=est, di=di, region_flux=region_flux,
                        peak=peak)
    if not est.valid:
        return _refused(est.reason, est=est, di=di, region_flux=region_flux, peak=peak)
    return FrameEstimate(True, "", est.tt, est, di, region_flux, peak)


def _local_level(image: np.ndarray, sky: npt.ArrayLike | None, mask: npt.ArrayLike | None,
                 center_px: Vec2, lod_px: float, annulus_lod: tuple[float, float]) -> float:
    """Median of the sky-subtracted frame in an annulus around the centre (0 when unusable)."""
    # work on the annulus's box only: a full frame minus its sky would cost a 1024² copy
    r_in, r_out = annulus_lod[0] * lod_px, annulus_lod[1] * lod_px
    box = disk_box(float(center_px[0]), float(center_px[1]), r_out, pad=0)
    residual = crop(image, box, fill=np.nan).astype(np.float64)
    if sky is not None:
        residual -= crop(np.asarray(sky), box, fill=np.nan)
    box_mask = None if mask is None else crop(np.asarray(mask, dtype=bool), box, fill=True)
    level, n = annulus_median(residual, (center_px[0] - box[0], center_px[1] - box[1]),
                              r_in, r_out, mask=box_mask)
    return level if n >= 16 else 0.0


def star_peak_per_coadd(image: np.ndarray, sky: npt.ArrayLike | None,
                        mask: npt.ArrayLike | None, center_px: Vec2, lod_px: float,
                        model: QacitsModel, coadds: int) -> float:
    """The brightest pixel of the regions around `center_px` that the star made bright, per
    coadd (raw DN): the coronagraphic core on the vortex, or the off-axis PSF's core.

    Saturation is per read, so the raw level counts; a pixel already as bright in the sky
    frame (a hot pixel the mask missed) is not the star's and is left out.
    """
    shape = (int(image.shape[0]), int(image.shape[1]))
    w = region_weights(shape, (float(center_px[0]), float(center_px[1])),
                       model.inner_radius_lod * lod_px, model.outer_radius_lod * lod_px)
    vals = crop(image, w.box, fill=np.nan).astype(np.float64, copy=False)
    good = w.support & np.isfinite(vals)
    if mask is not None:
        good &= ~crop(np.asarray(mask, dtype=bool), w.box, fill=True)
    if sky is not None:
        sky_vals = crop(np.asarray(sky), w.box, fill=np.nan).astype(np.float64, copy=False)
        # the star's own light must be what lifts the pixel (at least half of its level)
        good &= np.isfinite(sky_vals) & (vals - sky_vals > 0.5 * vals)
    if not good.any():
        return math.nan
    return float(vals[good].max()) / max(int(coadds), 1)
