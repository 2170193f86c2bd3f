"""Photon-noise (Cramér–Rao) bound on tip-tilt from a frame's expected counts."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from sim.detector import star_photon_rate

__all__ = [
    "main",
    "optics_crb",
    "tiptilt_crb",
    "tiptilt_crb_for_exposure",
    "tiptilt_crb_for_star",
    "tiptilt_fisher",
]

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


def tiptilt_crb_for_star(
    image_of_tt: Callable[[tuple[float, float]], np.ndarray],
    *,
    lp_mag: float,
    itime_s: float,
    coadds: int,
    throughput: float = 0.3,
    sky_e_per_s_px: float | np.ndarray = 3.0e4,
    read_noise_e: float = 80.0,
    dark_e_per_s: float = 0.0,
    tt_lod: tuple[float, float] = (0.0, 0.0),
    step_lod: float = 1e-3,
    marginal: bool = False,
) -> tuple[float, float]:
    """CRB σ_T (λ/D_L) per axis for a star of L′ magnitude lp_mag (sim.detector photon rate)."""
    return tiptilt_crb_for_exposure(
        image_of_tt, star_e_per_s=star_photon_rate(lp_mag, throughput), itime_s=itime_s,
        coadds=coadds, sky_e_per_s_px=sky_e_per_s_px, read_noise_e=read_noise_e,
        dark_e_per_s=dark_e_per_s, tt_lod=tt_lod, step_lod=step_lod, marginal=marginal)


def optics_crb(
    optics: Any,
    *,
    lp_mag: float = 5.2,
    itime_s: float = 0.5,
    coadds: int = 50,
    throughput: float = 0.3,
    sky_e_per_s_px: float = 3.0e4,
    read_noise_e: float = 80.0,
    dark_e_per_s: float = 0.0,
    tt_lod: tuple[float, float] = (0.0, 0.0),
    patch_px: int | None = None,
    phase_screens: np.ndarray | None = None,
    step_lod: float = 1e-3,
) -> dict[str, Any]:
    """The bound for a coronagraphic frame rendered by sim.optics.KeckVortexOptics.

    μ(T) is the mean image over phase_screens (the same screens at every T, so the finite
    differences see the tip-tilt only; the AO halo then counts as photon noise). Returns σ per
    axis in λ/D_L and mas, the combined √((σx² + σy²)/2), and the inputs.
    """
    tx, ty = float(tt_lod[0]), float(tt_lod[1])
    h = step_lod
    tts = np.array([[tx, ty], [tx + h, ty], [tx - h, ty], [tx, ty + h], [tx, ty - h]])
    n_screens = 0 if phase_screens is None else len(phase_screens)
    if phase_screens is None:
        imgs = optics.intensities(tts, coronagraph=True, patch_px=patch_px)
    else:
        # every tip-tilt with every screen: rows (5·n) in tip-tilt-major order
        reps = np.repeat(tts, n_screens, axis=0)
        scr = np.tile(np.asarray(phase_screens), (5, 1, 1))
        imgs = optics.intensities(reps, phase_screens=scr, coronagraph=True, patch_px=patch_px)
        imgs = imgs.reshape(5, n_screens, *imgs.shape[1:]).mean(axis=1)
    table = {tuple(np.round(t, 12)): im for t, im in zip(tts, imgs, strict=True)}

    def image_of_tt(tt: tuple[float, float]) -> np.ndarray:
        return table[tuple(np.round(np.asarray(tt, dtype=float), 12))]

    sx, sy = tiptilt_crb_for_star(
        image_of_tt, lp_mag=lp_mag, itime_s=itime_s, coadds=coadds, throughput=throughput,
        sky_e_per_s_px=sky_e_per_s_px, read_noise_e=read_noise_e, dark_e_per_s=dark_e_per_s,
        tt_lod=(tx, ty), step_lod=h)
    lod_mas = float(optics.lod_mas)
    return {
        "sigma_lod": [sx, sy],
        "sigma_mas": [sx * lod_mas, sy * lod_mas],
        "sigma_combined_mas": math.sqrt((sx**2 + sy**2) / 2.0) * lod_mas,
        "lod_mas": lod_mas,
        "star_e_per_s": star_photon_rate(lp_mag, throughput),
        "lp_mag": lp_mag, "itime_s": itime_s, "coadds": coadds,
        "sky_e_per_s_px": sky_e_per_s_px, "read_noise_e": read_noise_e,
        "tt_lod": [tx, ty], "ao_screens": n_screens,
        "patch_px": int(imgs.shape[-1]),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m sim.crb`: print the photon-noise bound on tip-tilt for a frame's settings."""
    p = argparse.ArgumentParser(prog="python -m sim.crb", description=main.__doc__)
    p.add_argument("--scenario", metavar="NAME",
                   help="take the star magnitude, Strehl and vortex from this scenario and the "
                        "sky, read noise and throughput from config/sim.toml (flags override)")
    p.add_argument("--lp-mag", type=float, help="L′ magnitude (default 5.2)")
    p.add_argument("--throughput", type=float, help="end-to-end throughput (default 0.3)")
    p.add_argument("--itime", type=float, default=0.5, help="s per coadd")
    p.add_argument("--coadds", type=int, default=50)
    p.add_argument("--sky", type=float, help="e-/s/px (default 3e4)")
    p.add_argument("--read-noise", type=float, help="e- per coadd (default 80)")
    p.add_argument("--tt", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                   help="tip-tilt (λ/D_L) at which to evaluate the bound")
    p.add_argument("--pupil-px", type=int, default=128)
    p.add_argument("--patch-px", type=int, default=64)
    p.add_argument("--vortex", choices=["scalar+2", "scalar-2", "vector"],
                   help="vortex model (default scalar+2)")
    p.add_argument("--ao-screens", type=int, default=0, help="AO realisations (0: none)")
    p.add_argument("--strehl", type=float, help="AO Strehl at L′ (default 0.87)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    defaults: dict[str, Any] = {"lp_mag": 5.2, "throughput": 0.3, "sky": 3.0e4,
                                "read_noise": 80.0, "vortex": "scalar+2", "strehl": 0.87}
    if a.scenario:
        from sim.config import ConfigError, load_scenario, load_sim_config

        try:
            cfg, sc = load_sim_config(), load_scenario(a.scenario)
        except ConfigError as exc:
            sys.stderr.write(f"qacits-sim crb: {exc}\n")
            return 2
        defaults.update(lp_mag=sc.target.lp_mag, strehl=sc.disturbances.ao_strehl,
                        vortex=sc.vortex.kind, sky=cfg.detector.sky_e_per_s_px,
                        read_noise=cfg.detector.read_noise_e, throughput=cfg.detector.throughput)
    for key, value in defaults.items():
        if getattr(a, key) is None:
            setattr(a, key, value)

    from sim.disturbances import AOResiduals
    from sim.optics import KeckVortexOptics, OpticsConfig, OpticsSampling

    sampling = OpticsSampling(pupil_px=a.pupil_px, patch_px=a.patch_px)
    optics = KeckVortexOptics(OpticsConfig(vortex=a.vortex, sampling=sampling))
    screens = None
    if a.ao_screens > 0:
        ao = AOResiduals(a.pupil_px, strehl=a.strehl, seed=a.seed)
        screens = ao.screens(0.0, a.itime * a.coadds, a.ao_screens)
    res = optics_crb(optics, lp_mag=a.lp_mag, itime_s=a.itime, coadds=a.coadds,
                     throughput=a.throughput, sky_e_per_s_px=a.sky, read_noise_e=a.read_noise,
                     tt_lod=tuple(a.tt), patch_px=a.patch_px, phase_screens=screens)
    if a.json:
        sys.stdout.write(json.dumps(res) + "\n")
    else:
        sys.stdout.write(
            f"L'={a.lp_mag} ({res['star_e_per_s']:.3g} e-/s), {a.itime} s x {a.coadds}, "
            f"sky {a.sky:g} e-/s/px, RN {a.read_noise:g} e-, tt {list(a.tt)} λ/D_L, "
            f"{res['ao_screens']} AO screens\n"
            f"CRB sigma_x = {res['sigma_lod'][0]:.3g} λ/D_L = {res['sigma_mas'][0]:.3g} mas, "
            f"sigma_y = {res['sigma_lod'][1]:.3g} λ/D_L = {res['sigma_mas'][1]:.3g} mas, "
            f"combined {res['sigma_combined_mas']:.3g} mas\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
