"""The simulated observatory: truth (star vs vortex over virtual time) and the frames it renders."""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from instruments.camera import centered_origin
from qacitsd.logs import get_logger
from sim.config import Scenario, SimConfig, parse_change
from sim.detector import Detector, DetectorConfig, star_photon_rate
from sim.disturbances import AOResiduals, Drift, OffsetMapping, TipTiltJitter

__all__ = ["CameraSettings", "Exposure", "World"]

KECK_LATITUDE_DEG = 19.8260
KECK_LONGITUDE_DEG = -155.4747


@dataclass
class CameraSettings:
    """Camera set-up for the next exposures (ITIME per coadd, NIRC2 convention)."""

    itime_s: float
    coadds: int
    subarray: int
    sampmode: int
    origin_px: tuple[int, int]  # (x0, y0) of the sub-array on the full frame, 0-based


@dataclass
class Exposure:
    """One simulated frame: DN pixels, FITS-ready header with the truth, virtual timing."""

    pixels: np.ndarray
    header: dict[str, Any]
    start_s: float
    duration_s: float


# ----------------------------------------------------------------------------- adapters


def limit_blas_threads(n_threads: int) -> bool:
    """Cap numpy's bundled OpenBLAS at n_threads (process-wide); False if it cannot be found.

    The simulator's matrix products are small (a few hundred square): a second BLAS thread
    gains little, and on a busy 2-core machine OpenBLAS's spin-waiting makes a frame ≈ 5×
    slower (measured: 0.10 s vs 0.49 s per optimisation frame under load).
    """
    import ctypes
    import glob
    import os

    libdir = os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")
    names = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
             "openblas_set_num_threads64_", "openblas_set_num_threads")
    for path in sorted(glob.glob(os.path.join(libdir, "lib*openblas*.so*"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in names:
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(ctypes.c_int(int(n_threads)))
                return True
    return False



def hour_angle_h(epoch: dt.datetime, ra_deg: float,
                 longitude_deg: float = KECK_LONGITUDE_DEG) -> float:
    """Hour angle (h, in [-12, 12)) of a target at a UTC epoch, from mean sidereal time.

    Closed form (IAU 1982 GMST) rather than astropy's, which may want IERS tables from the
    network; the error (< 1 s of time) is irrelevant to a drift model.
    """
    j2000 = dt.datetime(2000, 1, 1, 12, tzinfo=dt.UTC)
    days = (epoch - j2000).total_seconds() / 86400.0
    gmst_deg = (280.46061837 + 360.98564736629 * days) % 360.0
    ha_deg = (gmst_deg + longitude_deg - ra_deg) % 360.0
    return (ha_deg / 15.0 + 12.0) % 24.0 - 12.0


def _make_drift(sc: Scenario, seed: int) -> Drift:
    d = sc.disturbances
    return Drift(
        rate_mas_per_min=d.drift_rate_mas_per_min,
        direction_deg=d.drift_direction_deg,
        random_walk_mas_per_sqrt_min=d.drift_random_walk_mas_per_sqrt_min,
        rotation_offset_mas=d.drift_pupil_rotation_mas,
        rotation_offset_angle_deg=d.drift_pupil_rotation_angle_deg,
        dec_deg=sc.target.dec_deg,
        latitude_deg=KECK_LATITUDE_DEG,
        hour_angle_start_h=hour_angle_h(sc.epoch_utc, sc.target.ra_deg),
        seed=seed,
    )


def _make_detector(sim_config: SimConfig, vortex_center_px: tuple[float, float]) -> Detector:
    """sim.detector.Detector from the [detector] table (throughput is ours, not its)."""
    params = sim_config.detector.model_dump()
    params.pop("throughput")
    params["full_frame_px"] = sim_config.instrument.full_frame_px
    params["glow_center_full_px"] = vortex_center_px
    return Detector(DetectorConfig.from_dict(params))


# ----------------------------------------------------------------------------- the world


class World:
    """One observatory: truth timeline, camera set-up, optics + detector → frames."""

    def __init__(self, sim_config: SimConfig, scenario: Scenario, *, profile: str | None = None):
        self.config = sim_config
        self.scenario = scenario
        self.profile_name = profile or sim_config.default_profile
        self.profile = sim_config.profile(self.profile_name)
        inst = sim_config.instrument
        self.epoch: dt.datetime = scenario.epoch_utc
        self.lod_px: float = sim_config.lod_px
        self.vortex_center_px: tuple[float, float] = tuple(  # type: ignore[assignment]
            float(v) for v in (scenario.vortex.center_px or inst.vortex_center_px)
        )
        d = scenario.disturbances
        # A scenario's fixed count overrides the profile's (possibly integration-scaled) one.
        self.n_realisations = int(d.ao_realisations or self.profile.ao_realisations)
        self._log = get_logger("sim.world", scenario=scenario.name, profile=self.profile_name)
        if sim_config.blas_threads is not None and not limit_blas_threads(sim_config.blas_threads):
            self._log.warning("blas_threads_not_set", wanted=sim_config.blas_threads)
        # One independent 32-bit seed per random component, all derived from the scenario seed.
        s_drift, s_jit, s_ao, s_det = (
            int(c.generate_state(1)[0]) for c in np.random.SeedSequence(scenario.seed).spawn(4)
        )
        self._det_seed = s_det
        self._ao_seed = s_ao
        self._jitter_seed = s_jit
        self._drift = _make_drift(scenario, s_drift)
        self._mapping = OffsetMapping(rotation_deg=scenario.mapping.rotation_deg,
                                      scale_error=scenario.mapping.scale_error,
                                      flip=scenario.mapping.flip)
        self._jitter = TipTiltJitter(rms_mas=d.jitter_rms_mas,
                                     coherence_time_s=d.jitter_coherence_time_s, seed=s_jit)
        self._initial_px = np.asarray(scenario.star.initial_offset_lod, float) * self.lod_px
        self._offsets: list[tuple[float, np.ndarray, np.ndarray]] = []  # t, commanded, actual
        self._jumps: list[tuple[float, np.ndarray]] = []
        self._drift_segments: list[list[float]] = [[0.0, math.inf]] if d.drift_enabled else []
        self._lyot_events: list[tuple[float, tuple[float, float], float]] = [
            (0.0, tuple(scenario.lyot.shift), scenario.lyot.rotation_deg)  # type: ignore[list-item]
        ]
        for step in sorted(scenario.lyot.steps, key=lambda s: s.t_s):
            self._lyot_events.append((step.t_s, tuple(step.shift), step.rotation_deg))  # type: ignore[arg-type]
        self.jitter_rms_mas = d.jitter_rms_mas
        self.ao_enabled = d.ao_enabled
        self.aberrations_nm = scenario.aberrations.as_dict()
        self._frame_index = 0
        self._optics: Any = None
        self._ao: Any = None
        self._detector: Any = None
        self._halo: dict[bool, np.ndarray] = {}
        self._sky_cache: dict[tuple[int, int, int], np.ndarray] = {}
        self._star_rate = star_photon_rate(scenario.target.lp_mag,
                                           throughput=sim_config.detector.throughput)
        n = inst.full_frame_px
        self.settings = self.configure(0.2, 10, 512, 2)
        self._full_frame_px = n

    # ------------------------------------------------------------------ camera set-up
    def configure(self, itime_s: float, coadds: int, subarray: int, sampmode: int,
                  subarray_center: tuple[float, float] | None = None) -> CameraSettings:
        """Validate and store the camera set-up; ValueError says what is allowed."""
        inst = self.config.instrument
        n_full = inst.full_frame_px
        for name, value in (("subarray", subarray), ("coadds", coadds), ("sampmode", sampmode),
                            ("itime_s", itime_s)):
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise ValueError(f"{name} must be a number, got {value!r}")
        if int(subarray) != subarray or int(subarray) not in inst.subarrays:
            raise ValueError(f"subarray must be one of {list(inst.subarrays)} px, got {subarray!r}")
        subarray = int(subarray)
        if int(coadds) != coadds or not 1 <= coadds <= inst.max_coadds:
            raise ValueError(f"coadds must be an integer in [1, {inst.max_coadds}], got {coadds!r}")
        min_it = inst.min_itime_s.get(str(subarray), 0.0)
        if not math.isfinite(itime_s):
            raise ValueError(f"itime_s must be a finite number, got {itime_s!r}")
        if not min_it <= itime_s <= inst.max_itime_s:
            raise ValueError(
                f"itime_s={itime_s} s outside [{min_it}, {inst.max_itime_s}] s for a {subarray} px "
                f"sub-array (minimum integration per sub-array: {inst.min_itime_s})"
            )
        if int(sampmode) != sampmode or int(sampmode) not in inst.sampmodes:
            raise ValueError(f"sampmode must be one of {list(inst.sampmodes)}, got {sampmode!r}")
        if subarray_center is None:
            cx = cy = (n_full - 1) / 2.0
        else:
            try:
                cx, cy = (float(v) for v in subarray_center)
            except (TypeError, ValueError):
                raise ValueError(
                    f"subarray_center must be (x, y) in full-frame px, got {subarray_center!r}"
                ) from None
            if not (math.isfinite(cx) and math.isfinite(cy)):
                raise ValueError(f"subarray_center must be finite, got {subarray_center!r}")
        x0, y0 = centered_origin(subarray, (cx, cy), full_frame_px=n_full, clamp=False)
        if x0 < 0 or y0 < 0 or x0 + subarray > n_full or y0 + subarray > n_full:
            raise ValueError(
                f"a {subarray} px sub-array centred on ({cx}, {cy}) has origin ({x0}, {y0}) and "
                f"leaves the {n_full} px detector; the centre must lie in "
                f"[{(subarray - 1) / 2}, {n_full - 1 - (subarray - 1) / 2}] on each axis"
            )
        self.settings = CameraSettings(float(itime_s), int(coadds), subarray, int(sampmode),
                                       (x0, y0))
        return self.settings

    def exposure_duration_s(self, settings: CameraSettings | None = None) -> float:
        """Sky time of one frame: ITIME·COADDS + per-frame and per-coadd overheads."""
        s = settings or self.settings
        inst = self.config.instrument
        return (s.itime_s * s.coadds + inst.overhead_per_frame_s
                + inst.overhead_per_coadd_s * s.coadds)

    def realisations_for(self, settings: CameraSettings | None = None) -> int:
        """AO screens a frame with these settings averages (scenario override, else profile)."""
        s = settings or self.settings
        fixed = self.scenario.disturbances.ao_realisations
        if fixed is not None:
            return int(fixed)
        return self.profile.realisations(s.itime_s * s.coadds)

    def _integration_window(self, t_start_s: float, s: CameraSettings) -> tuple[float, float]:
        per_coadd = s.itime_s + self.config.instrument.overhead_per_coadd_s
        return t_start_s, t_start_s + per_coadd * s.coadds

    # ------------------------------------------------------------------ truth
    def _drift_raw_px(self, t_s: float) -> np.ndarray:
        return np.asarray(self._drift.offset_mas(t_s)) / self.config.instrument.pixel_scale_mas

    def _drift_px(self, t_s: float) -> np.ndarray:
        """Drift accumulated while it was switched on (continuous across on/off)."""
        total = np.zeros(2)
        for t_on, t_off in self._drift_segments:
            if t_s > t_on:
                total += self._drift_raw_px(min(t_s, t_off)) - self._drift_raw_px(t_on)
        return total

    def _star_px(self, t_s: float) -> np.ndarray:
        """True (slow) star position on the full frame at t, without the fast jitter."""
        pos = np.asarray(self.vortex_center_px) + self._initial_px + self._drift_px(t_s)
        for t_i, _, actual in self._offsets:
            if t_i <= t_s:
                pos = pos + actual
        for t_i, jump in self._jumps:
            if t_i <= t_s:
                pos = pos + jump
        return pos

    def _lyot_at(self, t_s: float) -> tuple[tuple[float, float], float]:
        shift, rot = self._lyot_events[0][1], self._lyot_events[0][2]
        for t_i, sh, r in self._lyot_events:
            if t_i <= t_s:
                shift, rot = sh, r
        return shift, rot

    def truth(self, t_s: float) -> dict[str, Any]:
        """The true state at virtual time t (JSON-ready)."""
        star = self._star_px(t_s)
        vc = np.asarray(self.vortex_center_px)
        tt = (star - vc) / self.lod_px
        shift, rot = self._lyot_at(t_s)
        commanded = sum((c for _, c, _ in self._offsets), np.zeros(2))
        actual = sum((a for _, _, a in self._offsets), np.zeros(2))
        return {
            "t_s": float(t_s),
            "date_obs": self._date_obs(t_s),
            "tt_lod": [float(tt[0]), float(tt[1])],
            "tt_mas": [float(v) * self.lod_px * self.config.instrument.pixel_scale_mas for v in tt],
            "star_px": [float(star[0]), float(star[1])],
            "vortex_center_px": [float(vc[0]), float(vc[1])],
            "lod_px": self.lod_px,
            "drift_px": [float(v) for v in self._drift_px(t_s)],
            "drift_enabled": bool(self._drift_segments and self._drift_segments[-1][1] == math.inf),
            "lyot_shift": [float(shift[0]), float(shift[1])],
            "lyot_rotation_deg": float(rot),
            "offsets_commanded_px": [float(commanded[0]), float(commanded[1])],
            "offsets_actual_px": [float(actual[0]), float(actual[1])],
            "mapping_matrix": self._mapping.matrix.tolist(),
            "jitter_rms_mas": self.jitter_rms_mas,
            "ao_enabled": self.ao_enabled,
            "aberrations_nm": dict(self.aberrations_nm),
            "scenario": self.scenario.name,
            "seed": self.scenario.seed,
            "frames": self._frame_index,
        }

    def telescope_position(self) -> dict[str, Any]:
        """Accumulated commanded offsets (detector px), as the telescope reports them."""
        commanded = sum((c for _, c, _ in self._offsets), np.zeros(2))
        return {"dx_px": float(commanded[0]), "dy_px": float(commanded[1]),
                "n_offsets": len(self._offsets)}

    def offset(self, t_s: float, dx_px: float, dy_px: float) -> float:
        """Apply a relative offset (detector px) through the imperfect mapping; settle time (s)."""
        for name, v in (("dx_px", dx_px), ("dy_px", dy_px)):
            if not (isinstance(v, int | float) and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
            if abs(v) > 4 * self.config.instrument.full_frame_px:
                raise ValueError(f"{name}={v} px is beyond ±{4 * self._full_frame_px} px")
        commanded = np.array([float(dx_px), float(dy_px)])
        actual = np.array(self._mapping.apply(*commanded))
        self._offsets.append((float(t_s), commanded, actual))
        self._log.debug("offset", t_s=t_s, commanded=commanded.tolist(), actual=actual.tolist())
        return self.config.instrument.settle_s

    def apply_scenario_change(self, t_s: float, change: dict[str, Any]) -> dict[str, Any]:
        """A live change from the control endpoint (Lyot step, drift on/off, ...); new truth."""
        c = parse_change(change)
        shift, rot = self._lyot_at(t_s)
        if c.lyot_shift is not None or c.lyot_step is not None or c.lyot_rotation_deg is not None:
            new = tuple(c.lyot_shift) if c.lyot_shift is not None else shift
            if c.lyot_step is not None:
                new = (new[0] + c.lyot_step[0], new[1] + c.lyot_step[1])
            if any(abs(v) > 0.1 for v in new):
                raise ValueError(f"lyot shift {new} outside [-0.1, 0.1] (fraction of D)")
            r = c.lyot_rotation_deg if c.lyot_rotation_deg is not None else rot
            self._lyot_events.append((float(t_s), (float(new[0]), float(new[1])), float(r)))
        if c.drift_enabled is not None:
            running = bool(self._drift_segments and self._drift_segments[-1][1] == math.inf)
            if c.drift_enabled and not running:
                self._drift_segments.append([float(t_s), math.inf])
            elif not c.drift_enabled and running:
                self._drift_segments[-1][1] = float(t_s)
        if c.jitter_rms_mas is not None:
            self.jitter_rms_mas = c.jitter_rms_mas
            self._jitter = TipTiltJitter(
                rms_mas=c.jitter_rms_mas, seed=self._jitter_seed,
                coherence_time_s=self.scenario.disturbances.jitter_coherence_time_s)
        if c.ao_enabled is not None:
            self.ao_enabled = c.ao_enabled
        if c.aberrations is not None:
            self.aberrations_nm = c.aberrations.as_dict()
            if self._optics is not None:
                self._optics.set_aberrations(self.aberrations_nm)
            self._halo.clear()
        if c.star_jump_px is not None:
            self._jumps.append((float(t_s), np.asarray(c.star_jump_px, dtype=float)))
        self._log.info("scenario_change", t_s=t_s, change=change)
        return self.truth(t_s)

    def _mjd(self, t_s: float) -> float:
        mjd0 = dt.datetime(1858, 11, 17, tzinfo=dt.UTC)
        return (self.epoch - mjd0).total_seconds() / 86400.0 + float(t_s) / 86400.0

    def _date_obs(self, t_s: float) -> str:
        when = self.epoch + dt.timedelta(seconds=float(t_s))
        return when.strftime("%Y-%m-%dT%H:%M:%S.") + f"{when.microsecond // 1000:03d}"

    def prepare(self) -> None:
        """Build the optics, detector, far halo and AO model now (the first frame costs ≈ 3 s).

        A server can call this before it reports ready, so no request waits for the caches.
        """
        _ = self.optics, self.detector
        self._far_halo()
        self._sky(self.settings)

    # ------------------------------------------------------------------ rendering
    @property
    def optics(self) -> Any:
        """The optical train (built on first use: truth-only callers never pay for HCIPy)."""
        if self._optics is None:
            from sim.optics import KeckVortexOptics, OpticsConfig, OpticsSampling

            inst = self.config.instrument
            s = self.profile.sampling
            known = {f.name for f in dataclasses.fields(OpticsSampling)}
            sampling = OpticsSampling(**{k: v for k, v in s.model_dump().items() if k in known})
            cfg = OpticsConfig(
                wavelength_m=inst.wavelength_m, pixel_scale_mas=inst.pixel_scale_mas,
                pupil_diameter_m=inst.pupil_diameter_m,
                lyot_outer_fraction=inst.lyot_outer_fraction,
                lyot_inner_fraction=inst.lyot_inner_fraction,
                lyot_spider_fraction=inst.lyot_spider_fraction,
                obstruction_fraction=inst.obstruction_fraction,
                spider_fraction=inst.spider_fraction, gap_fraction=inst.gap_fraction,
                vortex=self.scenario.vortex.kind, sampling=sampling,
            )
            self._optics = KeckVortexOptics(cfg)
            self._optics.set_aberrations(self.aberrations_nm)
            shift, rot = self._lyot_events[0][1], self._lyot_events[0][2]
            self._optics.set_lyot(shift, rot)
        return self._optics

    @property
    def detector(self) -> Any:
        """sim.detector.Detector (or a minimal stand-in until it exists)."""
        if self._detector is None:
            self._detector = _make_detector(self.config, self.vortex_center_px)
        return self._detector

    def _screens(self, t0: float, duration: float, n: int) -> np.ndarray | None:
        if not self.ao_enabled:
            return None
        if self._ao is None:
            d = self.scenario.disturbances
            inst = self.config.instrument
            self._ao = AOResiduals(
                self.profile.sampling.pupil_px, inst.pupil_diameter_m, inst.wavelength_m,
                strehl=d.ao_strehl, coherence_time_s=d.ao_coherence_time_s, n_act=d.ao_n_act,
                slow_fraction=d.ao_slow_fraction,
                slow_coherence_time_s=d.ao_slow_coherence_time_s, seed=self._ao_seed)
        return np.asarray(self._ao.screens(t0, duration, n), dtype=np.float64)

    def _far_halo(self) -> np.ndarray:
        """Cached star-centred halo map (fraction of PSF power per px) for the full frame."""
        key = bool(self.ao_enabled)
        if key in self._halo:
            return self._halo[key]
        o = self.optics
        big = min(2 * self.profile.sampling.patch_px, 512)
        n = 4 if self.ao_enabled else 1
        screens = self._screens(0.0, 1.0, n) if self.ao_enabled else None
        c = (big - 1) / 2.0
        img = o.intensities(np.zeros((1, 2)), center_px=(c, c), phase_screens=screens,
                            coronagraph=False, patch_px=big).mean(axis=0)
        yy, xx = np.indices(img.shape)
        r = np.hypot(xx - c, yy - c)
        r_bin = r.astype(int)
        prof = np.bincount(r_bin.ravel(), img.ravel()) / np.maximum(np.bincount(r_bin.ravel()), 1)
        r_max = int(c)
        radii = np.arange(r_max)
        prof = prof[:r_max]
        # Beyond the propagated box, extend the azimuthal mean with its outer power law.
        sel = (radii > 0.5 * r_max) & (prof > 0)
        slope, icpt = np.polyfit(np.log(radii[sel]), np.log(prof[sel]), 1)
        slope = min(slope, -2.0)
        ext = self.config.instrument.halo_extent_px
        hc = ext / 2.0
        yy, xx = np.indices((ext, ext), dtype=np.float32)
        rr = np.hypot(xx - hc, yy - hc)
        halo = np.where(rr < r_max - 1, np.interp(rr, radii, prof),
                        np.exp(icpt) * np.maximum(rr, 1.0) ** slope).astype(np.float32)
        self._halo[key] = halo
        return halo

    def _sky(self, s: CameraSettings) -> np.ndarray:
        key = (s.subarray, s.origin_px[0], s.origin_px[1])
        if key not in self._sky_cache:
            if len(self._sky_cache) > 8:
                self._sky_cache.clear()
            shape = (s.subarray, s.subarray)
            self._sky_cache[key] = np.asarray(
                self.detector.sky_rate(shape, s.origin_px, self.vortex_center_px, True),
                dtype=np.float64,
            )
        return self._sky_cache[key]

    def _jitter_px(self, t0: float, t_int: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Fast jitter over an exposure (px): its mean, and per-realisation deltas about it.

        The mean is the true exposure mean (it moves the frame's truth); the deltas are the
        instantaneous positions at the AO screens' sample times, minus their own mean, so the
        jitter blurs the image without the few realisations faking a large mean.
        """
        if self.jitter_rms_mas == 0.0:
            return np.zeros(2), np.zeros((n, 2))
        scale = self.config.instrument.pixel_scale_mas
        mean = np.asarray(self._jitter.mean_over(t0, t_int)) / scale
        if n < 2:
            return mean, np.zeros((n, 2))
        times = t0 + (np.arange(n) + 0.5) * (t_int / n)
        inst = np.array([self._jitter.position_mas(float(t)) for t in times]) / scale
        return mean, inst - inst.mean(axis=0)

    def render_rate(self, t_start_s: float, settings: CameraSettings | None = None
                    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Expected e-/s per pixel on the sub-array, and the truth of that exposure."""
        s = settings or self.settings
        t0, t1 = self._integration_window(t_start_s, s)
        t_int = max(t1 - t0, 1e-6)
        samples = np.linspace(t0, t1, min(max(s.coadds, 2), 16))
        star_slow = np.mean([self._star_px(t) for t in samples], axis=0)
        n = self.realisations_for(s) if self.ao_enabled else 1
        j_mean, j_deltas = self._jitter_px(t0, t_int, n)
        star = star_slow + j_mean
        vc = np.asarray(self.vortex_center_px)
        tt = (star - vc) / self.lod_px
        shift, rot = self._lyot_at(0.5 * (t0 + t1))
        o = self.optics
        if (tuple(o.lyot_shift), o.lyot_rotation_deg) != (tuple(shift), rot):
            o.set_lyot(shift, rot)

        sub = s.subarray
        x0, y0 = s.origin_px
        rate = self._sky(s).copy()
        # Far halo, centred on the star (integer shift of the cached map).
        halo = self._far_halo()
        ext = halo.shape[0]
        hx = round(star[0]) - ext // 2
        hy = round(star[1]) - ext // 2
        _add_window(rate, halo, x0 - hx, y0 - hy, self._star_rate)

        p = self.profile.sampling.patch_px
        coro = bool(np.hypot(*tt) < self.config.instrument.coronagraph_radius_lod)
        anchor = vc if coro else star
        px0 = round(anchor[0]) - p // 2
        py0 = round(anchor[1]) - p // 2
        overlap = _overlap((px0, py0, p), (x0, y0, sub))
        if overlap is not None:
            screens = self._screens(t0, t_int, n)
            deltas_lod = j_deltas / self.lod_px
            if coro:
                center = (vc[0] - px0, vc[1] - py0)
                tts = tt[None, :] + deltas_lod
            else:
                center = (star[0] - px0, star[1] - py0)
                tts = deltas_lod
            imgs = o.intensities(tts, center_px=center, phase_screens=screens,
                                 coronagraph=coro, patch_px=p)
            patch = imgs.mean(axis=0) * self._star_rate
            (sx, sy, w, h), (dx, dy) = overlap
            base = rate[dy:dy + h, dx:dx + w]
            # Replace the far halo inside the patch by the propagated light, blending the two
            # over the patch's outer rim so the seam leaves no edge in the speckle field.
            wt = _taper(p)[sy:sy + h, sx:sx + w]
            far = _window(halo, x0 - hx + dx, y0 - hy + dy, w, h) * self._star_rate
            base += wt * (patch[sy:sy + h, sx:sx + w] - far)
        info = {"tt_lod": tt, "star_px": star, "coronagraphic": coro, "realisations": n,
                "lyot_shift": shift, "lyot_rotation_deg": rot, "t_int_s": t_int}
        return rate, info

    def expose(self, t_start_s: float, settings: CameraSettings | None = None) -> Exposure:
        """Render and read one frame starting at virtual time t_start_s."""
        s = settings or self.settings
        frame_rng = np.random.default_rng([self._det_seed, self._frame_index])
        rate, info = self.render_rate(t_start_s, s)
        pixels = self._read(rate, s, frame_rng)
        duration = self.exposure_duration_s(s)
        header = self._header(t_start_s, s, info, duration)
        self._frame_index += 1
        return Exposure(pixels=pixels, header=header, start_s=float(t_start_s),
                        duration_s=duration)

    def _read(self, rate: np.ndarray, s: CameraSettings, rng: np.random.Generator) -> np.ndarray:
        out = self.detector.read(rate, s.itime_s, s.coadds, s.sampmode, rng,
                                 origin_px=s.origin_px)
        return np.asarray(out, dtype=np.float32)

    def _header(self, t_start_s: float, s: CameraSettings, info: dict[str, Any],
                duration: float) -> dict[str, Any]:
        tt = info["tt_lod"]
        sc = self.scenario
        shift = info["lyot_shift"]
        return {
            "INSTRUME": self.config.instrument.name,
            "OBJECT": sc.target.name,
            "RA": sc.target.ra_deg,
            "DEC": sc.target.dec_deg,
            "DATE-OBS": self._date_obs(t_start_s),
            "MJD-OBS": self._mjd(t_start_s),
            "ITIME": s.itime_s,
            "COADDS": s.coadds,
            "EXPTIME": s.itime_s * s.coadds,
            "SAMPMODE": s.sampmode,
            "SUBARRAY": s.subarray,
            "SUBX0": s.origin_px[0] + 1,
            "SUBY0": s.origin_px[1] + 1,
            "SIMTTX": float(tt[0]),
            "SIMTTY": float(tt[1]),
            "SIMSTARX": float(info["star_px"][0]),
            "SIMSTARY": float(info["star_px"][1]),
            "SIMVCX": float(self.vortex_center_px[0]),
            "SIMVCY": float(self.vortex_center_px[1]),
            "SIMLYOTX": float(shift[0]),
            "SIMLYOTY": float(shift[1]),
            "SIMCORO": bool(info["coronagraphic"]),
            "SIMNREAL": int(info["realisations"]),
            "SIMSCEN": sc.name,
            "SIMSEED": int(sc.seed),
            "SIMPROF": self.profile_name,
            "SIMFRAME": self._frame_index,
            "SIMT0": float(t_start_s),
            "SIMDUR": float(duration),
        }


@functools.lru_cache(maxsize=8)
def _taper(n: int, rim_px: int = 12) -> np.ndarray:
    """(n, n) weight: 1 inside, a raised-cosine fall to 0 over the outer rim_px pixels."""
    d = np.minimum(np.arange(n), np.arange(n)[::-1]).astype(float)
    edge = np.clip(d / max(rim_px, 1), 0.0, 1.0)
    w1 = 0.5 - 0.5 * np.cos(np.pi * edge)
    out = np.outer(w1, w1)
    out.setflags(write=False)
    return out


def _overlap(a: tuple[int, int, int], b: tuple[int, int, int]
             ) -> tuple[tuple[int, int, int, int], tuple[int, int]] | None:
    """Overlap of square a=(x0, y0, n) with square b: ((ax, ay, w, h) in a, (bx, by) in b)."""
    ax0, ay0, an = a
    bx0, by0, bn = b
    x_lo, y_lo = max(ax0, bx0), max(ay0, by0)
    x_hi, y_hi = min(ax0 + an, bx0 + bn), min(ay0 + an, by0 + bn)
    if x_hi <= x_lo or y_hi <= y_lo:
        return None
    return (x_lo - ax0, y_lo - ay0, x_hi - x_lo, y_hi - y_lo), (x_lo - bx0, y_lo - by0)


def _window(src: np.ndarray, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """src[y0:y0+h, x0:x0+w], zero where the window leaves src."""
    out = np.zeros((h, w), dtype=np.float64)
    n_y, n_x = src.shape
    xs, ys = max(0, x0), max(0, y0)
    xe, ye = min(n_x, x0 + w), min(n_y, y0 + h)
    if xe > xs and ye > ys:
        out[ys - y0:ye - y0, xs - x0:xe - x0] = src[ys:ye, xs:xe]
    return out


def _add_window(dst: np.ndarray, src: np.ndarray, x0: int, y0: int, scale: float) -> None:
    """dst += scale · src[y0:, x0:] (window of dst's shape), zero outside src."""
    h, w = dst.shape
    n_y, n_x = src.shape
    xs, ys = max(0, x0), max(0, y0)
    xe, ye = min(n_x, x0 + w), min(n_y, y0 + h)
    if xe > xs and ye > ys:
        dst[ys - y0:ye - y0, xs - x0:xe - x0] += scale * src[ys:ye, xs:xe]
