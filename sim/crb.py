"""Photon-noise (Cramér–Rao) bound on tip-tilt from a frame's expected counts."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = ["tiptilt_crb", "tiptilt_crb_for_exposure", "tiptilt_fisher"]

MuOfTT = Callable[[tuple[float, float]], np.ndarray]


def _variance(mu: np.ndarray, background_e: float | np.ndarray, read_noise_e: float,
              coadds: int) -> np.ndarray:
    return np.asarray(mu, dtype=float) + background_e + coadds * read_noise_e**2


def tiptilt_fisher(mu_of_tt: MuOfTT, tt_lod: tuple[float, float] = (0.0, 0.0), *,
                   background_e: float | np.ndarray, read_noise_e: float, coadds: int,
                   step_lod: float = 1e-3) -> np.ndarray:
    """2×2 Fisher matrix (per (λ/D_L)²) of (T_x, T_y) for Gaussian-approximated pixel noise.

    F_ij = Σ_pix ∂_iμ ∂_jμ / (μ + B·t + N_coadd·σ_RN²); derivatives by central differences of
    the caller's mu_of_tt (expected star electrons per pixel, summed over coadds).
    """
    if step_lod <= 0:
        raise ValueError(f"step_lod must be > 0 (got {step_lod})")
    tx, ty = float(tt_lod[0]), float(tt_lod[1])
    mu0 = np.asarray(mu_of_tt((tx, ty)), dtype=float)
    dx = (np.asarray(mu_of_tt((tx + step_lod, ty)), dtype=float)
          - np.asarray(mu_of_tt((tx - step_lod, ty)), dtype=float)) / (2.0 * step_lod)
    dy = (np.asarray(mu_of_tt((tx, ty + step_lod)), dtype=float)
          - np.asarray(mu_of_tt((tx, ty - step_lod)), dtype=float)) / (2.0 * step_lod)
    var = _variance(mu0, background_e, read_noise_e, coadds)
    if np.any(var <= 0):
        raise ValueError("pixel variance must be > 0: give a background or a read noise")
    return np.array([[np.sum(dx * dx / var), np.sum(dx * dy / var)],
                     [np.sum(dx * dy / var), np.sum(dy * dy / var)]])


def tiptilt_crb(mu_of_tt: MuOfTT, tt_lod: tuple[float, float] = (0.0, 0.0), *,
                background_e: float | np.ndarray, read_noise_e: float, coadds: int,
                step_lod: float = 1e-3, marginal: bool = False) -> tuple[float, float]:
    """Per-axis Cramér–Rao σ_T (λ/D_L): σ_T⁻² = Σ (∂μ/∂T)² / (μ + B·t + N·σ_RN²).

    mu_of_tt(tt) gives the expected star counts per pixel (electrons, summed over coadds);
    background_e is the background electrons per pixel over the frame (B·t, scalar or array);
    read_noise_e the read noise per coadd. marginal=True returns sqrt(diag(F⁻¹)) (the other
    axis unknown too) instead of the per-axis 1/sqrt(F_ii) of PHYSICS.md.
    """
    fisher = tiptilt_fisher(mu_of_tt, tt_lod, background_e=background_e,
                            read_noise_e=read_noise_e, coadds=coadds, step_lod=step_lod)
    if marginal:
        cov = np.linalg.inv(fisher)
        return math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])
    return 1.0 / math.sqrt(fisher[0, 0]), 1.0 / math.sqrt(fisher[1, 1])


def tiptilt_crb_for_exposure(
    image_of_tt: Callable[[tuple[float, float]], np.ndarray],
    *,
    star_e_per_s: float,
    itime_s: float,
    coadds: int,
    sky_e_per_s_px: float | np.ndarray = 3.0e4,
    read_noise_e: float = 80.0,
    dark_e_per_s: float = 0.0,
    tt_lod: tuple[float, float] = (0.0, 0.0),
    step_lod: float = 1e-3,
    marginal: bool = False,
) -> tuple[float, float]:
    """CRB σ_T (λ/D_L) per axis for a scenario: image_of_tt(tt) is the star's intensity per
    pixel as a fraction of its total flux (e.g. KeckVortexOptics.image); the star rate, exposure
    (itime per coadd × coadds), sky, dark and read noise set the counts and the noise.
    """
    t_total = itime_s * coadds

    def mu(tt: tuple[float, float]) -> np.ndarray:
        return np.asarray(image_of_tt(tt), dtype=float) * (star_e_per_s * t_total)

    background = (np.asarray(sky_e_per_s_px, dtype=float) + dark_e_per_s) * t_total
    return tiptilt_crb(mu, tt_lod, background_e=background, read_noise_e=read_noise_e,
                       coadds=coadds, step_lod=step_lod, marginal=marginal)
