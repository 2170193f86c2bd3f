"""Unit tests of sim.detector: photon rate, noise statistics, coadds, saturation, bad pixels."""

from __future__ import annotations

import numpy as np
import pytest

from sim.detector import (
    Detector,
    DetectorConfig,
    star_photon_rate,
    subarray_origin,
)


@pytest.fixture(scope="module")
def det() -> Detector:
    return Detector(DetectorConfig(seed=1))


def test_star_photon_rate_lp_5p2():
    assert star_photon_rate(5.2, 0.3) == pytest.approx(1.3e8, rel=0.05)
    # five magnitudes = a factor 100; throughput scales linearly
    assert star_photon_rate(10.2) == pytest.approx(star_photon_rate(5.2) / 100.0)
    assert star_photon_rate(5.2, 0.15) == pytest.approx(star_photon_rate(5.2, 0.3) / 2)
    with pytest.raises(ValueError):
        star_photon_rate(5.0, 0.0)


def _good(det: Detector, size: int) -> np.ndarray:
    return ~det.bad_pixels(size)


@pytest.mark.parametrize(("sampmode", "reads"), [(2, None), (3, 16)])
def test_flat_sky_frame_mean_and_variance(det, sampmode, reads):
    c = det.config
    itime, coadds, size = 0.02, 10, 256
    sky = det.sky_rate(size, glow=False)
    frame = det.read(sky, itime, coadds, sampmode, np.random.default_rng(2), reads=reads)
    assert frame.dtype == np.float32 and frame.shape == (size, size)
    good = _good(det, size)
    e_per_coadd = (c.sky_e_per_s_px + c.dark_e_per_s) * itime
    rn_e = c.read_noise_e / np.sqrt(1 if sampmode == 2 else reads)
    mean_dn = coadds * e_per_coadd / c.gain_e_per_dn
    var_dn = coadds * (e_per_coadd + rn_e**2) / c.gain_e_per_dn**2
    assert frame[good].mean() == pytest.approx(mean_dn, rel=2e-3)
    assert frame[good].var() == pytest.approx(var_dn, rel=0.03)


def test_read_noise_only_and_dark(det):
    c = det.config
    frame = det.read(np.zeros((128, 128)), 10.0, 4, 2, np.random.default_rng(3))
    good = _good(det, 128)
    sigma_dn = 2 * c.read_noise_e / c.gain_e_per_dn
    assert frame[good].mean() == pytest.approx(4 * c.dark_e_per_s * 10.0 / c.gain_e_per_dn,
                                               abs=4 * sigma_dn / np.sqrt(good.sum()))
    expected_var = 4 * (c.read_noise_e**2 + c.dark_e_per_s * 10.0) / c.gain_e_per_dn**2
    assert frame[good].var() == pytest.approx(expected_var, rel=0.04)


def test_coadds_are_summed(det):
    sky = det.sky_rate(256, glow=False)
    one = det.read(sky, 0.05, 1, 2, np.random.default_rng(4))
    many = det.read(sky, 0.05, 25, 2, np.random.default_rng(5))
    good = _good(det, 256)
    assert many[good].mean() == pytest.approx(25 * one[good].mean(), rel=2e-3)
    # photon and read noise both add in variance over coadds
    assert many[good].var() == pytest.approx(25 * one[good].var(), rel=0.05)


def test_saturation_clips(det):
    c = det.config
    coadds = 5
    levels = np.geomspace(2e3, 1e6, 128)  # DN per coadd (true)
    rate = np.tile(levels * c.gain_e_per_dn / 0.01, (128, 1))
    frame = det.read(rate, 0.01, coadds, 2, np.random.default_rng(6))
    good = _good(det, 128)
    rn = det.read_noise_e(2) / c.gain_e_per_dn * np.sqrt(coadds)
    assert np.all(frame[good] <= coadds * c.saturation_dn + 6 * rn)
    sat_cols = levels > 1.1 * c.saturation_dn
    saturated = frame[:, sat_cols][good[:, sat_cols]]
    assert saturated.mean() == pytest.approx(coadds * c.saturation_dn, abs=3 * rn)
    # below the linear limit the frame is linear; in between it bends below the true level
    lin = levels < 0.8 * c.linear_limit_dn
    assert np.allclose(frame[:, lin][good[:, lin]].reshape(-1).mean(),
                       coadds * levels[lin].mean(), rtol=0.01)
    mid = (levels > 1.05 * c.linear_limit_dn) & (levels < 0.95 * c.saturation_dn)
    col = np.flatnonzero(mid)[-1]
    assert frame[good[:, col], col].mean() < coadds * levels[col] * 0.995
    assert frame[good[:, col], col].mean() == pytest.approx(
        coadds * float(det.response(levels[col])), rel=2e-3)


def test_near_saturation_pixels_drawn_per_coadd(det):
    c = det.config
    level = det._x_clip  # true level where the response reaches saturation
    rate = np.full((128, 128), level * c.gain_e_per_dn / 0.01)
    frame = det.read(rate, 0.01, 20, 2, np.random.default_rng(7))
    good = _good(det, 128)
    # about half the coadds clip: the mean sits just below 20·saturation
    m = frame[good].mean()
    assert 20 * c.saturation_dn * 0.99 < m < 20 * c.saturation_dn


def test_nonlinearity_model():
    d = Detector(DetectorConfig(bad_pixel_fraction=0.0))
    c = d.config
    assert d.response(np.array([1000.0]))[0] == 1000.0
    assert d.response(np.array([c.saturation_dn]))[0] == pytest.approx(
        c.saturation_dn * (1 - c.nonlinearity_at_saturation))
    x = np.linspace(0, 2 * c.saturation_dn, 1000)
    assert np.all(np.diff(d.response(x)) >= 0)
    assert d.response(x).max() == c.saturation_dn
    with pytest.raises(ValueError, match="monotonic"):
        DetectorConfig(nonlinearity_at_saturation=0.5)


def test_bad_pixel_map_fixed(det):
    bad = det.bad_pixel_map
    assert bad.shape == (1024, 1024) and bad.dtype == bool
    assert 0.001 < bad.mean() < 0.003
    assert np.array_equal(bad, Detector(DetectorConfig(seed=1)).bad_pixel_map)
    assert not np.array_equal(bad, Detector(DetectorConfig(seed=2)).bad_pixel_map)
    assert np.array_equal(det.hot_pixel_map | det.dead_pixel_map, bad)
    sky = det.sky_rate(512, glow=False)
    f1 = det.read(sky, 0.05, 2, 2, np.random.default_rng(8))
    f2 = det.read(sky, 0.05, 2, 2, np.random.default_rng(9))
    hot = det.bad_pixels(512) & det.hot_pixel_map[256:768, 256:768]
    dead = det.dead_pixel_map[256:768, 256:768]
    rn = det.read_noise_e(2) / det.config.gain_e_per_dn * np.sqrt(2)
    normal = 2 * det.config.sky_e_per_s_px * 0.05 / det.config.gain_e_per_dn
    for f in (f1, f2):
        assert np.all(np.abs(f[dead]) < 6 * rn)  # dead pixels read ≈ 0
        assert np.all(f[hot] > normal + 10 * rn)  # hot pixels read high
    # the map follows the sub-array origin
    assert np.array_equal(det.bad_pixels(128, (10, 20)), bad[20:148, 10:138])


def test_subarray_and_itime_validation(det):
    assert {s: det.min_itime_s(s) for s in (1024, 512, 256, 128)} == {
        1024: 0.18, 512: 0.05, 256: 0.02, 128: 0.005}
    with pytest.raises(ValueError, match=r"minimum 0\.18 s"):
        det.read(np.zeros((1024, 1024)), 0.1, 1, 2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="one of"):
        det.min_itime_s(300)
    with pytest.raises(ValueError, match="one of"):
        det.read(np.zeros((300, 300)), 1.0, 1, 2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="outside"):
        det.read(np.zeros((256, 256)), 1.0, 1, 2, np.random.default_rng(0), origin_px=(900, 0))
    with pytest.raises(ValueError, match="sampmode"):
        det.validate(1.0, 1, 256, sampmode=7)
    with pytest.raises(ValueError, match="coadds"):
        det.validate(1.0, 0, 256)
    det.validate(0.005, 100, 128, 2, (448, 448))
    assert subarray_origin(512) == (256, 256)
    assert subarray_origin(256, center_px=(542.0, 497.0)) == (415, 370)


def test_vortex_glow_on_sky_frames(det):
    c = det.config
    origin = (256, 256)
    sky = det.sky_rate(512, origin, (542.0, 497.0), glow=True)
    y, x = np.unravel_index(np.argmax(sky), sky.shape)
    assert (x + origin[0], y + origin[1]) == (542, 497)
    assert sky.max() == pytest.approx(c.sky_e_per_s_px * (1 + c.glow_contrast))
    assert sky[0, 0] == pytest.approx(c.sky_e_per_s_px)
    # width: at one sigma the bump is exp(-1/2) of its peak
    sigma = round(c.glow_sigma_px)
    bump = sky[y, x + sigma] / c.sky_e_per_s_px - 1
    assert bump == pytest.approx(c.glow_contrast * np.exp(-0.5 * (sigma / c.glow_sigma_px) ** 2))
    assert np.all(det.sky_rate(512, origin, glow=False) == c.sky_e_per_s_px)


def test_config_from_dict():
    cfg = DetectorConfig.from_dict({"read_noise_e": 70.0, "glow_center_full_px": [540, 500]})
    assert cfg.read_noise_e == 70.0 and cfg.glow_center_full_px == (540.0, 500.0)
    with pytest.raises(ValueError, match="unknown"):
        DetectorConfig.from_dict({"readnoise": 1.0})
    with pytest.raises(ValueError):
        DetectorConfig(gain_e_per_dn=0.0)


def test_reproducible_with_rng(det):
    sky = det.sky_rate(128)
    a = det.read(sky, 0.01, 3, 2, np.random.default_rng(42))
    b = det.read(sky, 0.01, 3, 2, np.random.default_rng(42))
    assert np.array_equal(a, b)
    e = det.expected_dn(sky, 0.01, 3)
    good = _good(det, 128)
    assert a[good].mean() == pytest.approx(e[good].mean(), rel=0.01)


def test_sky_level_and_gradient_scale_sky_and_glow(det):
    c = det.config
    origin = (0, 0)
    base = det.sky_rate(1024, origin, (542.0, 497.0), glow=True)
    brighter = det.sky_rate(1024, origin, (542.0, 497.0), glow=True, level=1.04)
    # The glow stays the same fraction of a brighter sky.
    assert np.allclose(brighter, 1.04 * base, rtol=1e-12, atol=0.0)
    tilted = det.sky_rate(1024, origin, glow=False, level=1.04, gradient=(0.01, -0.02))
    # A gradient g raises the sky by g·level from the centre to the +x edge (−y: lowers).
    centre = c.sky_e_per_s_px * 1.04
    edge = 511.5 / 512   # pixel 0 and 1023 are half a pixel in from the detector's edges
    assert tilted[511, 1023] / centre - 1.0 == pytest.approx(0.01 * edge + 0.02 / 1024,
                                                             abs=1e-9)
    assert tilted[1023, 0] / centre - 1.0 == pytest.approx(-0.01 * edge - 0.02 * edge, abs=1e-9)
    assert float(tilted.mean()) == pytest.approx(centre, rel=1e-9)


def test_many_near_saturation_coadds_are_summed_with_the_right_statistics(monkeypatch):
    import sim.detector as detector_module

    det = Detector(DetectorConfig(seed=2, bad_pixel_fraction=0.0, read_noise_e=0.0))
    c = det.config
    # A per-coadd level right at the clip: some coadds saturate, others not.
    lam_e = det._x_clip * c.gain_e_per_dn
    rate = np.full((128, 128), lam_e / 0.02 - c.dark_e_per_s)
    n = 40
    exact = det.read(rate, 0.02, n, rng=np.random.default_rng(1))
    monkeypatch.setattr(detector_module, "_MAX_PER_COADD_DRAWS", 0)
    fast = det.read(rate, 0.02, n, rng=np.random.default_rng(1))
    assert np.mean(fast) == pytest.approx(np.mean(exact), rel=2e-4)
    assert np.std(fast) == pytest.approx(np.std(exact), rel=0.05)
    assert np.max(fast) <= n * c.saturation_dn + 1e-6


def _coadd_by_coadd(lam_e: float, coadds: int, rn_e: float, g: float, size: int,
                    rng: np.random.Generator) -> np.ndarray:
    """The read-out as the detector does it, literally: each coadd's Poisson charge and its
    read noise, summed (DN)."""
    total = np.zeros(size)
    for _ in range(coadds):
        total += rng.poisson(lam_e, size) / g + (rn_e / g) * rng.standard_normal(size)
    return total


@pytest.mark.parametrize(("lam_e", "coadds", "sampmode"),
                         [(1.0e4, 1, 3), (2.0e3, 5, 2), (1.5e4, 50, 2)])
def test_closed_form_read_out_has_the_law_of_its_coadds(lam_e, coadds, sampmode):
    # Linear pixels that collect ≥ 10⁴ e⁻ read one normal draw of their coadds' summed mean
    # and variance (sim.detector._NORMAL_MIN_E): its law is that of the coadd-by-coadd sum of
    # Poisson charge and read noise, down to the skewness at the 10⁴ e⁻ edge (MCDS: less read
    # noise to hide it).
    from scipy import stats

    det = Detector(DetectorConfig(seed=3, bad_pixel_fraction=0.0, dark_e_per_s=0.0))
    c = det.config
    itime = 0.5
    rate = np.full((256, 256), lam_e / itime)
    frames = np.concatenate([det.read(rate, itime, coadds, sampmode,
                                      np.random.default_rng(10 + k)).ravel()
                             for k in range(4)]).astype(np.float64)
    ref = _coadd_by_coadd(lam_e, coadds, det.read_noise_e(sampmode), c.gain_e_per_dn,
                          frames.size, np.random.default_rng(99))
    n = frames.size
    sd = ref.std()
    assert abs(frames.mean() - ref.mean()) < 5 * sd * np.sqrt(2.0 / n)
    assert frames.var() / ref.var() == pytest.approx(1.0, abs=5 * np.sqrt(4.0 / n))
    assert stats.skew(frames) == pytest.approx(stats.skew(ref), abs=5 * np.sqrt(12.0 / n))
    assert stats.ks_2samp(frames, ref).pvalue > 1e-4


def test_few_electrons_stay_poisson():
    # Below 10⁴ e⁻ per frame (dead pixels, the shortest frames) the charge is drawn from
    # Poisson: without read noise a frame then reads whole electrons.
    det = Detector(DetectorConfig(seed=4, bad_pixel_fraction=0.0, dark_e_per_s=0.0,
                                  read_noise_e=0.0))
    g = det.config.gain_e_per_dn
    few = det.read(np.full((128, 128), 30.0), 1.0, 3, 2, np.random.default_rng(5)) * g
    assert np.array_equal(few, np.round(few))
    assert few.mean() == pytest.approx(90.0, rel=0.01)
    assert few.var() == pytest.approx(90.0, rel=0.05)
    many = det.read(np.full((128, 128), 4.0e3), 1.0, 3, 2, np.random.default_rng(5)) * g
    assert not np.array_equal(many, np.round(many))   # the normal draw: not whole electrons
    assert many.var() == pytest.approx(1.2e4, rel=0.05)
