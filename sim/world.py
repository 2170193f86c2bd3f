"""The simulated observatory: one night's truth, the camera set-up, and the frames they render."""

from __future__ import annotations

import datetime as dt
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from instruments.camera import CameraLimits, centered_origin, plain_number
from qacitsd.runtime.logs import get_logger
from sim.blas import limit_blas_threads
from sim.config import Scenario, SimConfig, parse_change
from sim.detector import Detector
from sim.disturbances import SkyVariation
from sim.ephemeris import date_obs
from sim.frame_header import frame_header
from sim.render import CameraSetup, Renderer, StarLight, independent_realisations
from sim.truth import Truth

if TYPE_CHECKING:
    from sim.optics import KeckVortexOptics

__all__ = ["CameraSetup", "Exposure", "RenderCancelled", "World"]


class RenderCancelled(Exception):  # noqa: N818 -- the name the servers import (issue 11)
    """World.expose was cancelled (its cancel event was set) before the frame was read out."""


@dataclass
class Exposure:
    """One simulated frame: DN pixels, FITS-ready header with the truth, virtual timing."""

    pixels: np.ndarray
    header: dict[str, Any]
    start_s: float
    duration_s: float


class World:
    """One observatory: truth timeline, camera set-up, optics + detector → frames."""

    def __init__(self, sim_config: SimConfig, scenario: Scenario, *,
                 profile: str | None = None) -> None:
        self.config = sim_config
        self.scenario = scenario
        self.profile_name = profile or sim_config.default_profile
        self.profile = sim_config.profile(self.profile_name)
        inst = sim_config.instrument
        self.epoch: dt.datetime = scenario.epoch_utc
        self.lod_px: float = sim_config.lod_px
        self.limits: CameraLimits = sim_config.camera_limits
        # What config says; the truth's centre differs from it (Truth.vortex_center_px).
        self.nominal_vortex_center_px: tuple[float, float] = (
            float(inst.vortex_center_px[0]), float(inst.vortex_center_px[1]))
        d = scenario.disturbances
        # A scenario's fixed count overrides the profile's (possibly integration-scaled) one.
        self.n_realisations = int(d.ao_realisations or self.profile.ao_realisations)
        self._log = get_logger("sim.world", scenario=scenario.name, profile=self.profile_name)
        if sim_config.blas_threads is not None and not limit_blas_threads(sim_config.blas_threads):
            self._log.warning("blas_threads_not_set", wanted=sim_config.blas_threads)
        # One independent 32-bit seed per random component, all derived from the scenario seed
        # (the first four keep their order: adding components does not reshuffle the old ones).
        seeds = [int(c.generate_state(1)[0])
                 for c in np.random.SeedSequence(scenario.seed).spawn(9)]
        s_drift, s_jit, s_ao, s_det, s_vortex, s_offset, s_lyot, s_ncpa, s_sky = seeds
        self._det_seed = s_det
        self.truth_model = Truth(scenario, lod_px=self.lod_px,
                                 pixel_scale_mas=inst.pixel_scale_mas,
                                 nominal_vortex_center_px=self.nominal_vortex_center_px,
                                 settle_s=inst.settle_s, drift_seed=s_drift, jitter_seed=s_jit,
                                 vortex_seed=s_vortex, offset_seed=s_offset, lyot_seed=s_lyot)
        self.ao_enabled = d.ao_enabled
        sk = scenario.sky
        self.sky = SkyVariation(level_rms=sk.level_rms_fraction,
                                gradient_rms=sk.gradient_rms_fraction,
                                coherence_time_s=sk.coherence_time_s, seed=s_sky)
        self.renderer = Renderer(sim_config, scenario, profile_name=self.profile_name,
                                 ao_seed=s_ao, ncpa_seed=s_ncpa,
                                 aberrations_nm=scenario.aberrations.as_dict())
        self._frame_index = 0
        self.settings = self.configure(0.2, 10, 512, 2)

    # ------------------------------------------------------------------ parts
    @property
    def optics(self) -> KeckVortexOptics:
        """The optical train (built on first use)."""
        return self.renderer.optics

    @property
    def detector(self) -> Detector:
        """The NIRC2 detector."""
        return self.renderer.detector

    @property
    def aberrations_nm(self) -> dict[str, float]:
        """Static aberrations in force (Noll nm rms)."""
        return self.renderer.aberrations_nm

    @property
    def jitter_rms_mas(self) -> float:
        """Fast tip-tilt jitter in force (mas rms per axis)."""
        return self.truth_model.jitter_rms_mas

    @property
    def star_rate_e_per_s(self) -> float:
        """Detected photo-electrons per second from the whole stellar PSF."""
        return self.renderer.star_rate_e_per_s

    def vortex_center_px(self, t_s: float = 0.0) -> tuple[float, float]:
        """The true vortex centre at t (full frame px): truth, never in a frame header."""
        c = self.truth_model.vortex_center_px(t_s)
        return float(c[0]), float(c[1])

    def sky_rate(self, settings: CameraSetup | None = None, t_s: float = 0.0) -> np.ndarray:
        """Sky + glow rate (e⁻/s/px) of a sub-array at t, as the detector sees it with no star."""
        return self.renderer.sky_rate(settings or self.settings,
                                      self.truth_model.vortex_center_px(t_s),
                                      self.sky.state(t_s))

    def ao_screens(self, t0: float, duration: float, n: int) -> np.ndarray | None:
        """AO residual screens through an interval (None when AO residuals are off)."""
        return self.renderer.ao_screens(t0, duration, n) if self.ao_enabled else None

    # ------------------------------------------------------------------ camera set-up
    def configure(self, itime_s: float, coadds: int, subarray: int, sampmode: int,
                  subarray_center: tuple[float, float] | None = None) -> CameraSetup:
        """Validate and store the camera set-up; ValueError says what is allowed."""
        n_full = self.config.instrument.full_frame_px
        self.limits.check(plain_number(itime_s), plain_number(coadds), plain_number(subarray),
                          plain_number(sampmode))
        subarray = int(subarray)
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
        self.settings = CameraSetup(float(itime_s), int(coadds), subarray, int(sampmode),
                                    (x0, y0))
        return self.settings

    def exposure_duration_s(self, settings: CameraSetup | None = None) -> float:
        """Sky time of one frame: ITIME·COADDS + per-frame and per-coadd overheads."""
        s = settings or self.settings
        inst = self.config.instrument
        return (s.itime_s * s.coadds + inst.overhead_per_frame_s
                + inst.overhead_per_coadd_s * s.coadds)

    def realisations_for(self, settings: CameraSetup | None = None) -> int:
        """AO screens a frame with these settings averages (scenario override, else profile)."""
        s = settings or self.settings
        fixed = self.scenario.disturbances.ao_realisations
        if fixed is not None:
            return int(fixed)
        return self.profile.realisations(s.itime_s * s.coadds)

    def _integration_window(self, t_start_s: float, s: CameraSetup) -> tuple[float, float]:
        per_coadd = s.itime_s + self.config.instrument.overhead_per_coadd_s
        return t_start_s, t_start_s + per_coadd * s.coadds

    # ------------------------------------------------------------------ truth
    def truth(self, t_s: float) -> dict[str, Any]:
        """The true state at virtual time t (JSON-ready)."""
        level, gx, gy = self.sky.state(t_s)
        return {
            "t_s": float(t_s),
            "date_obs": date_obs(self.epoch, t_s),
            **self.truth_model.state(t_s),
            "ao_enabled": self.ao_enabled,
            "aberrations_nm": dict(self.aberrations_nm),
            "ncpa_rms_nm": self.renderer.ncpa.rms_nm(t_s),
            "sky_level": level,
            "sky_gradient": [gx, gy],
            "scenario": self.scenario.name,
            "seed": self.scenario.seed,
            "frames": self._frame_index,
        }

    def telescope_position(self) -> dict[str, Any]:
        """Accumulated commanded offsets (detector px), as the telescope reports them."""
        commanded = self.truth_model.commanded_px()
        return {"dx_px": float(commanded[0]), "dy_px": float(commanded[1]),
                "n_offsets": self.truth_model.n_offsets}

    def offset(self, t_s: float, dx_px: float, dy_px: float) -> float:
        """Apply a relative offset (detector px) through the imperfect mapping; settle time (s)."""
        limit = 4 * self.config.instrument.full_frame_px
        for name, v in (("dx_px", dx_px), ("dy_px", dy_px)):
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
            if abs(v) > limit:
                raise ValueError(f"{name}={v} px is beyond ±{limit} px")
        actual = self.truth_model.offset(t_s, dx_px, dy_px)
        self._log.debug("offset", t_s=t_s, commanded=[dx_px, dy_px], actual=actual.tolist())
        return self.config.instrument.settle_s

    def apply_scenario_change(self, t_s: float, change: dict[str, Any]) -> dict[str, Any]:
        """A live change from the control endpoint (Lyot step, drift on/off, ...); new truth."""
        c = parse_change(change)
        truth = self.truth_model
        shift, rot = truth.lyot_at(t_s)
        if c.lyot_shift is not None or c.lyot_step is not None or c.lyot_rotation_deg is not None:
            new = tuple(c.lyot_shift) if c.lyot_shift is not None else shift
            if c.lyot_step is not None:
                new = (new[0] + c.lyot_step[0], new[1] + c.lyot_step[1])
            r = c.lyot_rotation_deg if c.lyot_rotation_deg is not None else rot
            truth.move_lyot(t_s, (float(new[0]), float(new[1])), float(r))
        if c.lyot_wheel_move:
            truth.move_lyot(t_s, None)
        if c.drift_enabled is not None:
            truth.set_drift(t_s, c.drift_enabled)
        if c.jitter_rms_mas is not None:
            truth.set_jitter(c.jitter_rms_mas)
        if c.ao_enabled is not None:
            self.ao_enabled = c.ao_enabled
        if c.aberrations is not None:
            self.renderer.set_aberrations(c.aberrations.as_dict())
        if c.star_jump_px is not None:
            truth.jump(t_s, c.star_jump_px)
        if c.vortex_center_px is not None:
            truth.set_vortex_center(t_s, c.vortex_center_px)
        self._log.info("scenario_change", t_s=t_s, change=change)
        return self.truth(t_s)

    def prepare(self) -> None:
        """Build the optics, detector, far halo and AO model now (the first frame costs ≈ 3 s).

        A server can call this before it reports ready, so no request waits for the caches.
        (The sky is computed afresh each frame: there is nothing of it to build.)
        """
        _ = self.optics, self.detector
        if self.ao_enabled:
            self.renderer.ao.phase_variance_map()
        self.renderer.far_halo(self.ao_enabled)

    # ------------------------------------------------------------------ rendering
    def render_rate(self, t_start_s: float, settings: CameraSetup | None = None, *,
                    cancel: threading.Event | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Expected e-/s per pixel on the sub-array, and the truth of that exposure.

        cancel is checked between propagation batches; RenderCancelled when it is set.
        """
        check = _cancel_check(cancel)
        s = settings or self.settings
        t0, t1 = self._integration_window(t_start_s, s)
        window = max(t1 - t0, 1e-6)
        integration = s.itime_s * s.coadds
        truth = self.truth_model
        t_mid = 0.5 * (t0 + t1)
        n = self.realisations_for(s) if self.ao_enabled else 1
        j_mean, j_deltas = truth.jitter_px(t0, window, n)
        star = truth.star_mean_px(t0, t1) + j_mean
        vortex = truth.vortex_center_px(t_mid)
        tt = truth.tt_lod(star, vortex)
        light = StarLight(t0_s=t0, window_s=window, integration_s=integration, star_px=star,
                          vortex_px=vortex, tt_lod=tt, jitter_deltas_px=j_deltas,
                          n_realisations=n, lyot=truth.lyot_at(t_mid), sky=self.sky.state(t_mid))
        rate, coro, scale = self.renderer.rate(s, light, ao_enabled=self.ao_enabled,
                                               between_batches=check)
        n_ind = (independent_realisations(integration,
                                          self.scenario.disturbances.ao_speckle_lifetime_s)
                 if self.ao_enabled else 0.0)
        info = {"tt_lod": tt, "star_px": star, "vortex_px": vortex, "coronagraphic": coro,
                "realisations": n, "independent_realisations": n_ind,
                "fluctuation_scale": scale, "lyot_shift": light.lyot[0],
                "lyot_rotation_deg": light.lyot[1], "t_int_s": window,
                "sky_level": light.sky[0]}
        return rate, info

    def expose(self, t_start_s: float, settings: CameraSetup | None = None, *,
               cancel: threading.Event | None = None) -> Exposure:
        """Render and read one frame starting at virtual time t_start_s.

        cancel (cooperative): checked before the render, between propagation batches and
        before the read-out; when set, RenderCancelled is raised and the frame counter does
        not advance, so the next frame is the one this would have been.
        """
        s = settings or self.settings
        check = _cancel_check(cancel)
        if check is not None:
            check()
        frame_rng = np.random.default_rng([self._det_seed, self._frame_index])
        rate, info = self.render_rate(t_start_s, s, cancel=cancel)
        if check is not None:
            check()
        pixels = self.detector.read(rate, s.itime_s, s.coadds, s.sampmode, frame_rng,
                                    origin_px=s.origin_px)
        duration = self.exposure_duration_s(s)
        header = frame_header(
            instrument=self.config.instrument.name, scenario=self.scenario,
            profile=self.profile_name, epoch=self.epoch, t_start_s=t_start_s,
            duration_s=duration, setup=s, frame_index=self._frame_index,
            tt_lod=info["tt_lod"], lyot_shift=info["lyot_shift"],
            coronagraphic=info["coronagraphic"], realisations=info["realisations"],
            independent_realisations=info["independent_realisations"])
        self._frame_index += 1
        return Exposure(pixels=np.asarray(pixels, dtype=np.float32), header=header,
                        start_s=float(t_start_s), duration_s=duration)


def _cancel_check(cancel: threading.Event | None) -> Callable[[], None] | None:
    """A callable that raises RenderCancelled once cancel is set (None without an event)."""
    if cancel is None:
        return None

    def check() -> None:
        if cancel.is_set():
            raise RenderCancelled("render cancelled")

    return check

