"""Unit tests of sim.crb against closed-form Fisher information of a Gaussian spot."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.crb import optics_crb, tiptilt_crb, tiptilt_crb_for_exposure, tiptilt_fisher

SIGMA = 2.5  # spot width (pixels; the "tip-tilt" unit is one pixel here)
_y, _x = np.mgrid[-40:41, -40:41].astype(float)


def gaussian_fraction(tt: tuple[float, float]) -> np.ndarray:
    """Fraction of the total flux per pixel (pixel-centre sampling, well sampled)."""
    r2 = (_x - tt[0]) ** 2 + (_y - tt[1]) ** 2
    return np.exp(-r2 / (2 * SIGMA**2)) / (2 * math.pi * SIGMA**2)


def test_photon_limited_gaussian_spot():
    flux = 1e6
    sx, sy = tiptilt_crb(lambda tt: flux * gaussian_fraction(tt), (0.0, 0.0),
                         background_e=0.0, read_noise_e=1e-9, coadds=1)
    # Fisher = F / σ² per axis: σ_T = σ / sqrt(F)
    assert sx == pytest.approx(SIGMA / math.sqrt(flux), rel=1e-3)
    assert sy == pytest.approx(sx, rel=1e-9)


def test_background_limited_gaussian_spot():
    flux, bkg = 1e4, 1e6
    sx, _ = tiptilt_crb(lambda tt: flux * gaussian_fraction(tt), (0.3, -0.2),
                        background_e=bkg, read_noise_e=0.0, coadds=1)
    # Fisher = F² / (8π σ⁴ b) when b dominates the pixel variance
    assert sx == pytest.approx(math.sqrt(8 * math.pi * SIGMA**4 * bkg) / flux, rel=2e-3)


def test_read_noise_acts_as_background_per_coadd():
    flux = 1e4
    a = tiptilt_crb(lambda tt: flux * gaussian_fraction(tt), background_e=5e5,
                    read_noise_e=100.0, coadds=50)
    b = tiptilt_crb(lambda tt: flux * gaussian_fraction(tt), background_e=5e5 + 50 * 100.0**2,
                    read_noise_e=0.0, coadds=1)
    assert a == pytest.approx(b)


def test_marginal_and_fisher_symmetry():
    fisher = tiptilt_fisher(lambda tt: 1e5 * gaussian_fraction(tt), (0.0, 0.0),
                            background_e=10.0, read_noise_e=10.0, coadds=4)
    assert fisher[0, 1] == pytest.approx(0.0, abs=1e-9 * fisher[0, 0])
    per_axis = tiptilt_crb(lambda tt: 1e5 * gaussian_fraction(tt), background_e=10.0,
                           read_noise_e=10.0, coadds=4)
    marginal = tiptilt_crb(lambda tt: 1e5 * gaussian_fraction(tt), background_e=10.0,
                           read_noise_e=10.0, coadds=4, marginal=True)
    assert marginal == pytest.approx(per_axis, rel=1e-6)
    with pytest.raises(ValueError, match="variance"):
        tiptilt_crb(lambda tt: 0 * gaussian_fraction(tt), background_e=0.0, read_noise_e=0.0,
                    coadds=1)


def test_exposure_convenience_matches_direct_call():
    rate, itime, coadds, sky, rn = 1e7, 0.5, 50, 3e4, 80.0
    direct = tiptilt_crb(lambda tt: rate * itime * coadds * gaussian_fraction(tt),
                         background_e=sky * itime * coadds, read_noise_e=rn, coadds=coadds)
    conv = tiptilt_crb_for_exposure(gaussian_fraction, star_e_per_s=rate, itime_s=itime,
                                    coadds=coadds, sky_e_per_s_px=sky, read_noise_e=rn)
    assert conv == pytest.approx(direct)
    # four times the exposure halves the bound when the noise is background-limited
    longer = tiptilt_crb_for_exposure(gaussian_fraction, star_e_per_s=rate, itime_s=itime,
                                      coadds=4 * coadds, sky_e_per_s_px=sky, read_noise_e=rn)
    assert longer[0] == pytest.approx(conv[0] / 2, rel=0.02)


class _FakeOptics:
    """Duck-typed stand-in for KeckVortexOptics: a Gaussian spot that moves with tip-tilt."""

    lod_mas = 90.0

    def __init__(self) -> None:
        self.calls: list[tuple[int, bool]] = []

    def intensities(self, tt_lod, *, phase_screens=None, coronagraph=True, patch_px=None):
        tts = np.atleast_2d(tt_lod)
        self.calls.append((len(tts), phase_screens is not None))
        return np.stack([gaussian_fraction((float(t[0]), float(t[1]))) for t in tts])


def test_optics_crb_uses_one_batched_call_and_matches_closed_form():
    from sim.detector import star_photon_rate

    fake = _FakeOptics()
    res = optics_crb(fake, lp_mag=8.0, itime_s=0.2, coadds=10, sky_e_per_s_px=0.0,
                     read_noise_e=1e-6)
    flux = star_photon_rate(8.0) * 2.0
    assert fake.calls == [(5, False)]
    assert res["sigma_lod"][0] == pytest.approx(SIGMA / math.sqrt(flux), rel=1e-3)
    assert res["sigma_mas"][1] == pytest.approx(res["sigma_lod"][1] * 90.0)
    screens = np.zeros((3, 4, 4))
    res2 = optics_crb(fake, lp_mag=8.0, itime_s=0.2, coadds=10, sky_e_per_s_px=0.0,
                      read_noise_e=1e-6, phase_screens=screens)
    assert fake.calls[-1] == (15, True)
    assert res2["sigma_lod"] == pytest.approx(res["sigma_lod"])
