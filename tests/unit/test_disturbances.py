"""Unit tests of sim.disturbances: AO screens, jitter, drift, Lyot stop, offset mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.disturbances import (
    AOResiduals,
    Drift,
    LatticeProcess,
    LyotStop,
    OffsetMapping,
    OffsetSettling,
    QuasiStaticAberrations,
    SkyVariation,
    TipTiltJitter,
    coherence_time_for_lifetime,
    interp_correlation,
    noll_radial_order,
    parallactic_angle_deg,
)

# ---- AO residuals ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ao128() -> AOResiduals:
    return AOResiduals(128, 10.93, 3.776e-6, strehl=0.87, coherence_time_s=0.1, seed=3)


@pytest.fixture(scope="module")
def independent_screens(ao128: AOResiduals) -> np.ndarray:
    # samples 1 s apart are independent (correlation is zero beyond ≈ 2.1 coherence times)
    return ao128.screens(0.0, 60.0, 60)


def test_strehl_from_screen_variance_matches_target(ao128, independent_screens):
    m = ao128.pupil_mask
    var = np.array([np.mean(s[m] ** 2) for s in independent_screens])
    assert math.exp(-var.mean()) == pytest.approx(0.87, abs=0.01)
    # the true (coherent-energy) Strehl of each screen agrees with Maréchal exp(-σ²)
    true_strehl = np.array([abs(np.mean(np.exp(1j * s[m]))) ** 2 for s in independent_screens])
    assert np.mean(true_strehl) == pytest.approx(np.mean(np.exp(-var)), rel=0.02)
    assert np.mean(true_strehl) == pytest.approx(0.87, rel=0.03)


@pytest.mark.parametrize("strehl", [0.6, 0.95])
def test_strehl_range_limits_are_reached(strehl):
    ao = AOResiduals(64, strehl=strehl, seed=1)
    m = ao.pupil_mask
    var = np.mean([np.mean(s[m] ** 2) for s in ao.screens(0.0, 40.0, 40)])
    assert math.exp(-var) == pytest.approx(strehl, rel=0.03)


@pytest.mark.parametrize("strehl", [0.5, 0.59, 0.96, 1.0])
def test_strehl_outside_range_is_rejected(strehl):
    with pytest.raises(ValueError, match=r"0\.6-0\.95"):
        AOResiduals(64, strehl=strehl)


def test_piston_tip_tilt_removed_and_zero_outside_pupil(ao128, independent_screens):
    m = ao128.pupil_mask
    n = ao128.pupil_px
    c = np.arange(n) - (n - 1) / 2
    xx, yy = np.meshgrid(c, c)
    for s in independent_screens[:5]:
        rms = math.sqrt(np.mean(s[m] ** 2))
        assert abs(np.mean(s[m])) < 1e-9 * max(rms, 1)
        assert abs(np.sum(s[m] * xx[m])) / np.sum(xx[m] ** 2) < 1e-9
        assert abs(np.sum(s[m] * yy[m])) / np.sum(yy[m] ** 2) < 1e-9
        assert np.all(s[~m] == 0)


def test_screens_reproducible_and_seed_dependent():
    a = AOResiduals(64, seed=5).screens(10.0, 2.0, 4)
    b = AOResiduals(64, seed=5)
    b.screens(100.0, 3.0, 5)  # other calls first: the screen is a function of (seed, t)
    assert np.array_equal(a, b.screens(10.0, 2.0, 4))
    c = AOResiduals(64, seed=6).screens(10.0, 2.0, 4)
    assert not np.allclose(a, c)


def test_screen_time_correlation_follows_coherence_time():
    tau = 0.2
    ao = AOResiduals(64, strehl=0.8, coherence_time_s=tau, seed=11)
    m = ao.pupil_mask
    starts = np.arange(40) * 1.37  # many independent starting times

    def corr(lag: float) -> float:
        out = []
        for t in starts:
            a = ao.screen_at(float(t))[m]
            b = ao.screen_at(float(t + lag))[m]
            out.append(np.sum(a * b) / math.sqrt(np.sum(a * a) * np.sum(b * b)))
        return float(np.mean(out))

    assert corr(0.1 * tau) > 0.9
    assert corr(tau) == pytest.approx(math.exp(-1), abs=0.08)
    assert abs(corr(3.0 * tau)) < 0.08
    # and the model's own correlation function says the same
    assert interp_correlation(0.0)[0] == pytest.approx(1.0)


def test_frozen_flow_translates_screens():
    ao = AOResiduals(64, coherence_time_s=1e3, wind_speed_m_s=10.0, wind_direction_deg=0.0,
                     seed=2)
    a, b = ao.screen_at(0.0), ao.screen_at(ao.pixel_m * 4 / 10.0)
    m = ao.pupil_mask
    # the two differ, and b is mostly a shifted copy of a (re-fitted tip/tilt aside)
    assert not np.allclose(a[m], b[m])
    shifted = np.roll(a, 4, axis=1)
    inner = m & np.roll(m, 4, axis=1)
    cc = np.corrcoef(shifted[inner], b[inner])[0, 1]
    assert cc > 0.9


def test_from_dict_builds_the_same_object():
    ao = AOResiduals.from_dict({"pupil_px": 64, "strehl": 0.9, "seed": 4})
    assert np.array_equal(ao.screen_at(1.0), AOResiduals(64, strehl=0.9, seed=4).screen_at(1.0))
    assert ao.rms_nm == pytest.approx(
        math.sqrt(-math.log(0.9)) * 3.776e-6 / (2 * math.pi) * 1e9)


# ---- tip-tilt jitter ------------------------------------------------------------------------


def test_jitter_instantaneous_rms_and_exposure_mean_shrinks():
    jit = TipTiltJitter(rms_mas=4.0, coherence_time_s=0.01, seed=1)
    inst = np.array([jit.position_mas(t) for t in np.arange(2000) * 0.1])
    assert np.std(inst) == pytest.approx(4.0, rel=0.08)
    for exp_s in (0.2, 2.0):
        means = np.array([jit.mean_over(t, exp_s) for t in np.arange(300) * (exp_s + 0.5)])
        expected = jit.expected_mean_rms_mas(exp_s)
        assert expected == pytest.approx(4.0 * math.sqrt(2 * 0.01 / exp_s), rel=0.06)
        assert np.std(means) == pytest.approx(expected, rel=0.15)
        assert np.std(means) > 0  # averaged down, not to zero


def test_jitter_is_deterministic_and_consistent():
    a = TipTiltJitter(rms_mas=3.0, seed=2)
    b = TipTiltJitter(rms_mas=3.0, seed=2)
    b.mean_over(500.0, 10.0)
    assert a.mean_over(12.3, 2.0) == b.mean_over(12.3, 2.0)
    assert a.mean_over(12.3, 2.0) != TipTiltJitter(rms_mas=3.0, seed=3).mean_over(12.3, 2.0)
    # the means of the slices average to the mean of the whole exposure
    s = a.samples_mas(20.0, 2.0, 10)
    assert s.mean(axis=0) == pytest.approx(np.array(a.mean_over(20.0, 2.0)), abs=1e-9)
    assert TipTiltJitter(rms_mas=0.0).mean_over(1.0, 1.0) == (0.0, 0.0)


# ---- drift -----------------------------------------------------------------------------------


def test_linear_drift_rate_and_direction():
    d = Drift(rate_mas_per_min=2.7, direction_deg=90.0, random_walk_mas_per_sqrt_min=0.0,
              rotation_offset_mas=0.0)
    assert d.offset_mas(0.0) == (0.0, 0.0)
    x, y = d.offset_mas(600.0)
    assert x == pytest.approx(0.0, abs=1e-9)
    assert y == pytest.approx(27.0)


def test_drift_rate_recovered_with_random_walk():
    slopes = []
    for seed in range(8):
        d = Drift(rate_mas_per_min=2.7, direction_deg=0.0, random_walk_mas_per_sqrt_min=0.5,
                  rotation_offset_mas=0.0, seed=seed)
        t = np.arange(0.0, 3600.0, 30.0)
        x = np.array([d.offset_mas(float(ti))[0] for ti in t])
        slopes.append(np.polyfit(t / 60.0, x, 1)[0])
    assert np.mean(slopes) == pytest.approx(2.7, abs=0.15)


def test_random_walk_statistics_and_determinism():
    t_s = 1500.0
    w = np.array([Drift(random_walk_mas_per_sqrt_min=1.0, seed=s).random_walk_mas(t_s)
                  for s in range(300)])
    # variance per axis = (1 mas/√min)² · 25 min
    assert np.var(w[:, 0]) == pytest.approx(25.0, rel=0.2)
    d1, d2 = Drift(seed=9), Drift(seed=9)
    d2.offset_mas(9000.0)
    assert d1.offset_mas(1234.5) == d2.offset_mas(1234.5)
    assert d1.offset_mas(1234.5) != Drift(seed=10).offset_mas(1234.5)
    assert Drift(seed=9).random_walk_mas(0.0) == (0.0, 0.0)


def test_parallactic_angle_closed_form():
    # on the meridian: 0 for a target south of the zenith, 180 deg for one north of it
    assert parallactic_angle_deg(0.0, dec_deg=0.0, latitude_deg=19.826) == pytest.approx(0.0)
    assert abs(parallactic_angle_deg(0.0, dec_deg=40.0, latitude_deg=19.826)) == pytest.approx(
        180.0)
    # east (H < 0) negative, west positive for a southern target
    assert parallactic_angle_deg(-2.0, 0.0) < 0 < parallactic_angle_deg(2.0, 0.0)
    # against the spherical-triangle identity sin q = sin H cos φ / sin z
    h, dec, lat = math.radians(30.0), math.radians(-10.0), math.radians(19.826)
    cos_z = math.sin(lat) * math.sin(dec) + math.cos(lat) * math.cos(dec) * math.cos(h)
    sin_q = math.sin(h) * math.cos(lat) / math.sqrt(1 - cos_z**2)
    assert math.sin(math.radians(float(parallactic_angle_deg(2.0, -10.0)))) == pytest.approx(sin_q)


def test_rotation_term_follows_parallactic_angle():
    d = Drift(rate_mas_per_min=0.0, random_walk_mas_per_sqrt_min=0.0, rotation_offset_mas=5.0,
              dec_deg=0.0, hour_angle_start_h=-1.0)
    assert d.offset_mas(0.0) == pytest.approx((0.0, 0.0))
    dq = math.radians(d.parallactic_angle_deg(3600.0) - d.parallactic_angle_deg(0.0))
    x, y = d.offset_mas(3600.0)
    # a chord of the 5 mas circle subtending the change of parallactic angle
    assert math.hypot(x, y) == pytest.approx(2 * 5.0 * abs(math.sin(dq / 2)))
    assert math.hypot(x, y) > 0.5


def test_hour_angle_closed_form_agrees_with_astropy():
    from datetime import UTC, datetime

    from astropy.time import Time

    from sim.ephemeris import KECK_LONGITUDE_DEG, hour_angle_h

    epoch = datetime(2015, 10, 25, 7, 0, 0, tzinfo=UTC)
    ha = hour_angle_h(epoch, ra_deg=346.8696)  # HR 8799
    assert -12.0 <= ha < 12.0
    ha2 = hour_angle_h(datetime(2015, 10, 25, 8, 0, 0, tzinfo=UTC), 346.8696)
    assert (ha2 - ha) == pytest.approx(1.0027, abs=1e-3)
    # astropy's mean sidereal time is the independent reference: within 1 s of time
    lst_h = Time(epoch, scale="utc").sidereal_time("mean", longitude=KECK_LONGITUDE_DEG).hour
    assert ha == pytest.approx((lst_h - 346.8696 / 15.0 + 12.0) % 24.0 - 12.0, abs=1.0 / 3600)


# ---- Lyot stop -------------------------------------------------------------------------------


def test_lyot_stop_steps():
    ly = LyotStop(shift_x=0.011, shift_y=0.0, step_rms=0.01, max_shift=0.04, seed=1)
    assert ly.shift == (0.011, 0.0)
    st = ly.step(100.0)
    assert st.shift != (0.011, 0.0) and math.hypot(*st.shift) <= 0.04 + 1e-12
    assert ly.shift_at(50.0) == (0.011, 0.0)
    assert ly.shift_at(100.0) == st.shift
    ly.step(200.0, shift=(0.02, -0.01), rotation_deg=0.5)
    assert ly.shift == (0.02, -0.01) and ly.rotation_deg == 0.5
    again = LyotStop(shift_x=0.011, step_rms=0.01, seed=1)
    assert again.step(100.0).shift == st.shift
    with pytest.raises(ValueError, match="max_shift"):
        ly.step(300.0, shift=(0.05, 0.0))
    # A step given late but dated earlier (a live change before a scheduled move) takes its
    # place in time: it rules between its own time and the next step, not after it.
    early = ly.step(150.0, shift=(-0.01, 0.0))
    assert ly.shift_at(120.0) == st.shift and ly.shift_at(170.0) == early.shift
    assert ly.shift_at(250.0) == (0.02, -0.01)
    with pytest.raises(ValueError, match="finite"):
        ly.step(300.0, shift=(math.nan, 0.0))
    big = LyotStop(step_rms=1.0, max_shift=0.04, seed=2)
    assert math.hypot(*big.step(1.0).shift) == pytest.approx(0.04)


# ---- offset mapping ----------------------------------------------------------------------------


def test_offset_mapping_rotation_scale_flip():
    m = OffsetMapping(rotation_deg=1.0, scale_error=0.01)
    x, y = m.apply(50.0, 0.0)
    assert math.hypot(x, y) == pytest.approx(50.5)
    assert math.degrees(math.atan2(y, x)) == pytest.approx(1.0)
    f = OffsetMapping(rotation_deg=0.0, scale_error=0.0, flip=True)
    assert f.apply(3.0, 4.0) == pytest.approx((3.0, -4.0))
    r = OffsetMapping(rotation_deg=8.0, scale_error=-0.02, flip=True)
    dx, dy = np.array([1.0, -20.0, 7.5]), np.array([0.0, 3.0, -40.0])
    bx, by = r.inverse(*r.apply(dx, dy))
    assert np.allclose(bx, dx) and np.allclose(by, dy)
    assert OffsetMapping().apply(0.0, 10.0)[0] == pytest.approx(-10.1 * math.sin(math.radians(1)))
    with pytest.raises(ValueError):
        OffsetMapping(scale_error=-1.0)
    assert OffsetMapping.from_dict({"rotation_deg": 2.0}).rotation_deg == 2.0


# ---- lattice processes, lifetime, mean field ------------------------------------------------


def test_lattice_process_is_unit_variance_and_decorrelates_at_its_coherence_time():
    p = LatticeProcess(500, 10.0, seed=4, tag=1)
    starts = np.linspace(0.0, 500.0, 61)     # the correlation is averaged over the phase
    a = np.array([p.at(float(t)) for t in starts])
    b = np.array([p.at(float(t) + 10.0) for t in starts])
    far = np.array([p.at(float(t) + 100.0) for t in starts])
    assert np.std(a) == pytest.approx(1.0, rel=0.05)
    assert float(np.mean(a * b)) == pytest.approx(math.exp(-1.0), abs=0.03)
    assert abs(float(np.mean(a * far))) < 0.03
    assert np.array_equal(p.at(3.3), LatticeProcess(500, 10.0, seed=4, tag=1).at(3.3))


def test_the_lifetime_is_the_integral_time_scale_that_sets_averaging():
    # The mean of a unit-variance process over T ≫ τ has variance τ/T: τ = lifetime.
    tau = 0.05
    p = LatticeProcess(4000, coherence_time_for_lifetime(tau), seed=2, tag=3)
    t_int = 2.0
    ts = np.linspace(0.0, t_int, 2001)
    mean = np.mean([p.at(float(t)) for t in ts], axis=0)
    assert np.var(mean) == pytest.approx(tau / t_int, rel=0.1)
    ao = AOResiduals(32, coherence_time_s=coherence_time_for_lifetime(tau), seed=1)
    assert ao.lifetime_s == pytest.approx(tau, rel=1e-9)


def test_the_analytic_phase_variance_map_matches_the_screens(ao128):
    var = ao128.phase_variance_map()
    m = ao128.pupil_mask
    # 1 000 independent screens: the radial profile's Monte Carlo error is then ≤ 0.9 % per
    # ring (60 screens scatter it by 1.5-3.5 %, measured over seeds: 3 % was seed luck).
    emp = np.mean([ao128.screen_at(float(t)) ** 2 for t in range(1000)], axis=0)
    assert var[m].mean() == pytest.approx(-math.log(0.87), rel=1e-6)
    # The radial profile (edge larger than centre after the tip-tilt removal) within 3 %.
    r = np.hypot(*np.indices(m.shape) - (m.shape[0] - 1) / 2)
    for lo, hi in ((0, 20), (20, 40), (40, 55), (55, 64)):
        sel = m & (r >= lo) & (r < hi)
        assert var[sel].mean() == pytest.approx(emp[sel].mean(), rel=0.03)
    assert var[m & (r > 58)].mean() > var[m & (r < 40)].mean()


# ---- long exposures stay bounded ------------------------------------------------------------


def test_jitter_mean_over_any_window_is_bounded_and_of_the_right_size():
    jit = TipTiltJitter(rms_mas=3.0, coherence_time_s=0.01, seed=5)
    block_s = jit.block_steps * jit.dt_s
    assert jit.block_mean_rms_mas() == pytest.approx(jit.expected_mean_rms_mas(block_s),
                                                     rel=0.01)
    means = np.array([jit.mean_over(1e4 * k, 600.0) for k in range(200)])   # 29 blocks each
    assert np.std(means) == pytest.approx(jit.expected_mean_rms_mas(600.0), rel=0.2)
    huge = jit.mean_over(0.0, 6.0e6)   # 600 s × 10 000 coadds: 2.4·10⁹ lattice samples
    assert all(math.isfinite(v) and abs(v) < 0.01 for v in huge)
    assert jit.mean_over(0.0, 6.0e6) == huge


def test_drift_walk_reaches_far_times_in_o1_and_keeps_its_statistics():
    ends = np.array([Drift(rate_mas_per_min=0.0, random_walk_mas_per_sqrt_min=0.5,
                           rotation_offset_mas=0.0, seed=s).random_walk_mas(6.0e6)
                     for s in range(150)])
    expected = 0.5 * math.sqrt(6.0e6 / 60.0)   # σ per axis = rate·√(t/min)
    assert np.std(ends) == pytest.approx(expected, rel=0.15)
    d = Drift(seed=9)
    a = d.random_walk_mas(4096.0 * 3 + 17.5)
    b = Drift(seed=9).random_walk_mas(4096.0 * 3 + 17.5)
    assert a == b
    # Continuous across block boundaries (the bridge ends where the next block starts).
    edge = 4096.0 * 2
    assert np.hypot(*np.subtract(d.random_walk_mas(edge - 1e-6), d.random_walk_mas(edge))) < 1e-3


# ---- NCPA, sky, settling --------------------------------------------------------------------


def test_ncpa_static_part_spectrum_and_evolution_rate():
    q = QuasiStaticAberrations(static_rms_nm=30.0, evolving_rms_nm=10.0,
                               evolving_rate_nm_per_s=3e-3, max_radial_order=10, seed=7)
    assert math.sqrt(float(np.sum(q.static_nm**2))) == pytest.approx(30.0, rel=1e-12)
    assert not {1, 2, 3, 7, 8} & set(q.noll.tolist())
    assert q.noll.max() == 66 and q.noll.min() == 4
    orders = np.array([noll_radial_order(int(j)) for j in q.noll])
    # Power law: each mode's expected variance ∝ n^-2.
    assert q.weights[orders == 2][0] / q.weights[orders == 10][0] == pytest.approx(5.0)
    # The evolving part changes at the rate asked for (rms over many lags of one minute).
    lag = 60.0
    d = [np.sqrt(np.sum((q.coefficients_nm(t + lag) - q.coefficients_nm(t)) ** 2))
         for t in np.arange(0.0, 2.0e5, 1013.0)]
    assert np.sqrt(np.mean(np.square(d))) == pytest.approx(3e-3 * lag, rel=0.15)
    assert QuasiStaticAberrations().rms_nm(100.0) == 0.0
    assert noll_radial_order(1) == 0 and noll_radial_order(4) == 2 and noll_radial_order(11) == 4


def test_sky_variation_levels_and_a_steady_sky():
    sky = SkyVariation(level_rms=0.03, gradient_rms=0.01, coherence_time_s=60.0, seed=3)
    states = np.array([sky.state(t) for t in np.arange(0.0, 2e5, 397.0)])
    assert np.std(states[:, 0]) == pytest.approx(0.03, rel=0.15)
    assert np.mean(states[:, 0]) == pytest.approx(1.0, abs=0.005)
    assert np.std(states[:, 1:]) == pytest.approx(0.01, rel=0.15)
    assert SkyVariation().state(123.0) == (1.0, 0.0, 0.0)


def test_settling_overshoots_then_settles_within_its_time():
    s = OffsetSettling(overshoot=0.05, settle_s=3.0)
    t = np.linspace(0.0, 6.0, 60001)
    r = np.array([s.remaining(float(x)) for x in t])
    assert r[0] == 1.0 and s.remaining(-1.0) == 1.0
    assert r.min() == pytest.approx(-0.05, abs=1e-4)
    assert np.abs(r[t >= 3.0]).max() <= 0.01
    numeric = np.mean([s.remaining(float(x)) for x in np.linspace(-0.5, 2.5, 300001)])
    assert s.mean_remaining(-0.5, 2.5) == pytest.approx(numeric, abs=1e-5)
    perfect = OffsetSettling()
    assert perfect.remaining(0.0) == 0.0 and perfect.mean_remaining(-1.0, 1.0) == 0.5
