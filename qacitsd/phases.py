"""The observing sequence's phases (paper Sect. 2.2) as async functions over Camera and Telescope.

calibrate: skies at every setting with the star nodded away, the vortex-centre glow fit, the
off-axis PSF and its flux, and the first offset onto the fitted centre.  optimize: fast frames
corrected with a high gain until |T| stays below the threshold.  science: long frames, each
followed by a proportional-integral correction.  measure_matrix: the command matrix from
offsets along x and y.  The frame boundary is the checkpoint: `run.checkpoint()` is where pause
and stop act; abort cancels the task wherever it is.  Every telescope move is labelled with its
kind (qacitsd.moves): the engine undoes the nods of an excursion a phase leaves open.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from instruments.camera import Camera, CameraLimits
from instruments.errors import InstrumentTimeout, RemoteError
from instruments.frame import Frame
from instruments.telescope import OffsetResult, Telescope
from qacitsd import events
from qacitsd.calibration import CalibrationError, PsfFit, fit_glow
from qacitsd.core.control import (
    CommandMatrix,
    CommandMatrixFit,
    HealthState,
    Move,
    OptimizationState,
    PIState,
    fit_command_matrix,
    health_step,
    optimization_skip,
    optimization_step,
    pi_step,
    travel_net,
    travel_window,
)
from qacitsd.core.measure import FrameChecks, FrameEstimate, estimate_frame
from qacitsd.core.model import QacitsModel
from qacitsd.core.plate import Plate
from qacitsd.moves import moving
from qacitsd.psf import (
    PsfMeasurement,
    PsfRefused,
    check_flux_ratio,
    fit_psf_near,
    measure_off_axis_psf,
    transparency,
)
from qacitsd.runtime.logs import bind, get_logger
from qacitsd.settings import SafetySection, SequenceParams

Vec2 = tuple[float, float]

_log = get_logger("qacitsd.phases")


class PhaseFault(Exception):  # noqa: N818 - it is what puts the daemon in its fault state
    """A phase cannot go on: the engine stops corrections and reports `reason` (code `code`)."""

    def __init__(self, code: str, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class StopRequested(Exception):  # noqa: N818 - a control-flow signal, not an error
    """The operator asked to stop: the phase ends at this frame boundary."""


@dataclass(frozen=True)
class SkyFrame:
    """A sky frame (star nodded away) at one camera setting, subtracted before estimates."""

    pixels: np.ndarray
    origin_px: tuple[int, int]
    itime_s: float
    coadds: int

    def matches(self, frame: Frame) -> bool:
        """Whether this sky was taken with the frame's geometry and exposure."""
        return (self.pixels.shape == frame.pixels.shape and self.origin_px == frame.origin_px
                and math.isclose(self.itime_s, frame.itime_s) and self.coadds == frame.coadds)


@dataclass
class Calibration:
    """What calibration measured: the vortex centre, the normaliser, the skies."""

    vortex_center_px: Vec2                 # full frame, 0-based
    vortex_center_sigma_px: Vec2
    psf_position_px: Vec2                  # full frame, where the off-axis PSF was
    psf_flux_dn_per_s: float               # F_psf per second of integration (ITIME × COADDS)
    skies: dict[str, SkyFrame] = field(default_factory=dict)
    glow: dict[str, Any] = field(default_factory=dict)
    psf: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no pixels)."""
        return {"vortex_center_px": list(self.vortex_center_px),
                "vortex_center_sigma_px": list(self.vortex_center_sigma_px),
                "psf_position_px": list(self.psf_position_px),
                "psf_flux_dn_per_s": self.psf_flux_dn_per_s,
                "skies": sorted(self.skies), "glow": dict(self.glow), "psf": dict(self.psf)}


@dataclass
class Run:
    """One sequence's context: instruments, parameters, what it has measured, its callbacks."""

    camera: Camera
    telescope: Telescope
    params: SequenceParams
    safety: SafetySection
    plate: Plate
    model: QacitsModel
    nominal_center_px: Vec2
    sequence_id: str
    emit: Callable[[events.Event], Awaitable[None]]
    checkpoint: Callable[[], Awaitable[None]]
    state: Callable[[], str]
    stopping: Callable[[], bool]
    calibration: Calibration | None = None
    matrix: CommandMatrix | None = None
    matrix_fit: dict[str, Any] | None = None
    limits: CameraLimits | None = None
    frame_number: int = 0
    science_done: int = 0
    loop_moves: tuple[Move, ...] = ()   # applied loop corrections the safety sum counts
    last_frame_s: float = 0.0           # the latest frame's time (the camera's clock)
    last_estimate: dict[str, Any] | None = None
    last_correction: dict[str, Any] | None = None
    phase_index: int = 0
    phase_total: int | None = None
    psf_measured_s: float | None = None   # frame time of the latest F_psf measurement
    psf_refresh_sky_s: float = 0.0        # sky time the F_psf refreshes took
    transparency: dict[str, Any] | None = None
    region_flux_reference: list[float] = field(default_factory=list)

    @property
    def lod_px(self) -> float:
        """λ/D_L in detector pixels."""
        return self.plate.lod_px

    def command_matrix(self) -> CommandMatrix:
        """The matrix in force: measured by calibrate_matrix, else identity × λ/D_L."""
        return self.matrix or CommandMatrix.identity(self.lod_px)


# --------------------------------------------------------------------------------------------
# Frames and offsets


async def take(run: Run, kind: str) -> Frame:
    """One exposure; a timeout is retried once (an exposure moves nothing), then it faults."""
    try:
        frame = await run.camera.expose()
    except InstrumentTimeout as first:
        await run.emit(events.Event(events.FAULT, {
            "sequence_id": run.sequence_id, "code": "camera_timeout", "retrying": True,
            "reason": f"{kind} exposure timed out, retrying once: {first}",
            "state": run.state()}))
        try:
            frame = await run.camera.expose()
        except InstrumentTimeout as second:
            raise PhaseFault("camera_timeout", f"{kind} exposure timed out twice: {second}")\
                from second
    run.frame_number += 1
    run.last_frame_s = frame.start_s
    bind(frame=run.frame_number, frame_kind=kind)
    return frame


async def emit_frame(run: Run, frame: Frame, kind: str, *, phase: str,
                     estimate: dict[str, Any] | None = None,
                     correction: dict[str, Any] | None = None,
                     controller: dict[str, Any] | None = None) -> None:
    """Publish a frame with its estimate and correction (the archive writes it)."""
    cal = run.calibration
    await run.emit(events.Event(events.FRAME, {
        "sequence_id": run.sequence_id, "frame_number": run.frame_number, "kind": kind,
        "phase": phase, "state": run.state(), "index": run.phase_index, "of": run.phase_total,
        "t_s": frame.start_s, "date_obs": frame.header.get("DATE-OBS"),
        "vortex_center_px": list(cal.vortex_center_px) if cal else None,
        "psf_flux_dn_per_s": cal.psf_flux_dn_per_s if cal else None,
        "estimate": estimate, "correction": correction, "controller": controller,
    }, frame=frame))


async def nod(run: Run, dx_px: float, dy_px: float, why: str, *, kind: str) -> OffsetResult:
    """A configured move (sky nod, to the PSF position) of `kind` (qacitsd.moves): checked
    against safety.max_nod_px, recorded in the sequence's ledger."""
    limit = run.safety.max_nod_px
    if not (math.isfinite(dx_px) and math.isfinite(dy_px)) or max(abs(dx_px), abs(dy_px)) > limit:
        raise PhaseFault("offset_refused", f"{why}: offset ({dx_px:+.1f}, {dy_px:+.1f}) px "
                         f"beyond safety.max_nod_px {limit:g}")
    with moving(kind, why):
        result = await run.telescope.offset(dx_px, dy_px)
    await run.emit(events.Event(events.OFFSET, {
        "sequence_id": run.sequence_id, "why": why, "kind": kind, "offset_px": [dx_px, dy_px],
        "position_px": list(result.position_px)}))
    return result


async def move_star(run: Run, u_lod: Vec2, why: str, *, loop: bool) -> dict[str, Any]:
    """Move the star by u (λ/D_L) through the command matrix, within the safety limits.

    A refused move (beyond a limit, or rejected by the telescope) is logged, published and
    leaves the telescope where it is: the loop holds.  Returns the correction record.
    """
    matrix = run.command_matrix()
    dx, dy = matrix.to_offset_px(u_lod)
    record: dict[str, Any] = {"applied": False, "u_lod": list(u_lod), "offset_px": [dx, dy],
                              "refused": "", "why": why}
    limit = run.safety.max_offset_px
    # the net of the loop's own moves over the window (frame time): a runaway loop piles
    # them up in minutes, the drift it is there to follow (≈ 2.7 mas/min) does not
    window_s = run.safety.loop_sum_window_s
    kept = travel_window(run.loop_moves, run.last_frame_s, window_s)
    net = travel_net((*kept, (run.last_frame_s, u_lod)))
    over = (f"the last {window_s:g} s" if window_s > 0 else "optimisation began")
    if max(abs(dx), abs(dy)) > limit:
        record["refused"] = (f"offset ({dx:+.2f}, {dy:+.2f}) px beyond safety.max_offset_px "
                             f"{limit:g}")
    elif loop and math.hypot(*net) > run.safety.max_loop_sum_lod:
        record["refused"] = (f"loop corrections since {over} would sum to "
                             f"{math.hypot(*net):.2f} λ/D_L, beyond safety.max_loop_sum_lod "
                             f"{run.safety.max_loop_sum_lod:g}")
    else:
        try:
            result = await run.telescope.offset(dx, dy)
        except RemoteError as exc:   # the telescope said no: nothing moved
            record["refused"] = f"rejected by the telescope: {exc.message}"
        else:
            record["applied"] = True
            record["position_px"] = list(result.position_px)
            if loop:
                run.loop_moves = (*kept, (run.last_frame_s, u_lod))
    await run.emit(events.Event(events.CORRECTION if loop else events.OFFSET, {
        "sequence_id": run.sequence_id, "frame_number": run.frame_number,
        "correction": record}))
    run.last_correction = record
    return record


async def estimate(run: Run, frame: Frame, kind: str) -> FrameEstimate:
    """Estimate a frame against its calibration, off the event loop (numpy work)."""
    cal = run.calibration
    if cal is None:
        raise PhaseFault("no_calibration", "no calibration to estimate against")
    sky = cal.skies.get(kind)
    if sky is None or not sky.matches(frame):
        what = ("no sky frame was taken for it" if sky is None else
                f"its sky frame was {sky.pixels.shape} at {sky.origin_px}, "
                f"{sky.itime_s:g} s × {sky.coadds}")
        result = FrameEstimate(False, f"{kind} frame {frame.shape} at {frame.origin_px}, "
                               f"{frame.itime_s:g} s × {frame.coadds} differs from its sky: "
                               f"{what}", (math.nan,) * 2, None, None, math.nan, math.nan)
    else:
        center = frame.from_full_frame(*cal.vortex_center_px)
        fpsf = cal.psf_flux_dn_per_s * frame.itime_s * frame.coadds
        limits = run.limits
        checks = FrameChecks(min_region_flux=run.params.min_region_flux,
                             linear_limit_dn=limits.linear_limit_dn if limits else None)
        result = await asyncio.to_thread(
            estimate_frame, frame.pixels, sky=sky.pixels, mask=frame.mask, center_px=center,
            lod_px=run.lod_px, psf_flux_dn=fpsf, model=run.model, coadds=frame.coadds,
            combine=run.params.estimator, checks=checks)
    record = result.as_dict(run.plate.lod_mas)
    run.last_estimate = record
    await run.emit(events.Event(events.ESTIMATE, {
        "sequence_id": run.sequence_id, "frame_number": run.frame_number, "kind": kind,
        "index": run.phase_index, "of": run.phase_total, "estimate": record}))
    return result


async def configure(run: Run, itime_s: float, coadds: int, subarray: int, sampmode: int,
                    center_px: Vec2 | None = None) -> None:
    """Set the camera, refusing settings it reports it cannot take."""
    if run.limits is None:
        run.limits = await run.camera.limits()
    try:
        run.limits.check(itime_s, coadds, subarray, sampmode)
    except ValueError as exc:
        raise PhaseFault("bad_settings", f"the camera cannot take these settings: {exc}") from exc
    await run.camera.configure(itime_s, coadds, subarray, sampmode, subarray_center=center_px)


# --------------------------------------------------------------------------------------------
# Calibration


async def calibrate(run: Run, *, measure_geometry: bool = False) -> Calibration:
    """Skies (star nodded away), glow fit, off-axis PSF and F_psf, then onto the vortex.

    With measure_geometry, nods of the off-axis PSF first measure the command mapping
    (rotation, scale, flip) from the PSF's fitted positions, and the first offset uses it.
    """
    p = run.params.calibration
    o, s = run.params.optimization, run.params.science
    nominal = run.nominal_center_px
    sky_dx, sky_dy = p.sky_offset_px
    psf_dx, psf_dy = p.psf_offset_px
    run.phase_index, run.phase_total = 0, 9 if measure_geometry else 5
    skies: dict[str, SkyFrame] = {}
    frames: dict[str, Frame] = {}
    await nod(run, sky_dx, sky_dy, "sky nod: the star away from the vortex", kind="sky_nod")
    plan = (("psf", "psf_sky", (p.psf_itime_s, p.psf_coadds, p.psf_subarray, p.sampmode),
             nominal),
            ("optimization", "sky_optimization", (o.itime_s, o.coadds, o.subarray, o.sampmode),
             None),
            ("science", "sky_science", (s.itime_s, s.coadds, s.subarray, s.sampmode), None))
    for key, kind, settings, center in plan:
        await run.checkpoint()
        await configure(run, *settings, center_px=center)
        run.phase_index += 1
        frame = await take(run, kind)
        _check_finite(frame, kind)
        skies[key] = SkyFrame(np.array(frame.pixels, dtype=np.float32, copy=True),
                              frame.origin_px, frame.itime_s, frame.coadds)
        frames[key] = frame
        await emit_frame(run, frame, kind, phase="calibrating")

    # The glow on the science-settings sky: the longest integration, the best centre.
    sci = frames["science"]
    guess = sci.from_full_frame(*nominal)
    try:
        glow = await asyncio.to_thread(fit_glow, sci.pixels, guess, mask=sci.mask,
                                       window_px=p.glow_window_px, min_snr=p.glow_min_snr)
    except CalibrationError as exc:
        raise PhaseFault(f"glow_{exc.reason}", f"vortex centre: {exc}") from exc
    center = sci.to_full_frame(*glow.center_px)
    if max(glow.sigma_center_px) > p.glow_max_sigma_px:
        raise PhaseFault("glow_imprecise", (
            f"vortex centre: glow fit σ = ({glow.sigma_center_px[0]:.3f}, "
            f"{glow.sigma_center_px[1]:.3f}) px, above "
            f"calibration.glow_max_sigma_px {p.glow_max_sigma_px:g}"))

    # The off-axis PSF, from the sky position to (vortex + psf offset).
    await run.checkpoint()
    await nod(run, psf_dx - sky_dx, psf_dy - sky_dy, "to the off-axis PSF position",
              kind="to_psf")
    await configure(run, p.psf_itime_s, p.psf_coadds, p.psf_subarray, p.sampmode,
                    center_px=nominal)
    run.phase_index += 1
    psf_frame = await take(run, "psf")
    psf_sky = skies["psf"]
    try:
        measured = await measure_psf(run, psf_frame, psf_sky,
                                     (center[0] + psf_dx, center[1] + psf_dy))
    except PhaseFault:   # the refused frame is kept: it shows what was refused
        await emit_frame(run, psf_frame, "psf", phase="calibrating")
        raise
    psf, f_dn, star = measured.fit, measured.flux_dn, measured.star_px
    geometry: dict[str, Any] | None = None
    if measure_geometry:
        await emit_frame(run, psf_frame, "psf", phase="calibrating")
        geometry = await _psf_geometry(run, psf_sky, star, psf_frame.start_s)
    cal = Calibration(
        vortex_center_px=center, vortex_center_sigma_px=glow.sigma_center_px,
        psf_position_px=star, psf_flux_dn_per_s=f_dn / psf_frame.exptime_s, skies=skies,
        glow={"width_px": glow.width_px, "amplitude_dn": glow.amplitude,
              "snr": glow.amplitude_snr, "reduced_chi2": glow.reduced_chi2},
        psf={"sigma_position_px": list(psf.sigma_position_px), "fwhm_px": psf.fwhm_px,
             "peak_dn": psf.peak, "peak_per_coadd_dn": measured.peak_per_coadd_dn,
             "flux_dn": f_dn, "exptime_s": psf_frame.exptime_s})
    if geometry is not None:
        cal.psf["geometry"] = geometry
    run.calibration = cal
    run.psf_measured_s = psf_frame.start_s
    if geometry is None:
        await emit_frame(run, psf_frame, "psf", phase="calibrating")

    # The first offset: the star onto the fitted centre.
    u = ((center[0] - star[0]) / run.lod_px, (center[1] - star[1]) / run.lod_px)
    why = "first offset onto the fitted vortex centre"
    with moving("first_offset", why):
        first = await move_star(run, u, why, loop=False)
    if not first["applied"]:
        raise PhaseFault("offset_refused", f"first offset onto the vortex: {first['refused']}")
    await run.emit(events.Event(events.CALIBRATION, {
        "sequence_id": run.sequence_id, **cal.as_dict(),
        "command_matrix_px_per_lod": [list(r) for r in run.command_matrix().px_per_lod],
        "first_offset_px": first["offset_px"]}))
    return cal


async def _fit_psf(run: Run, frame: Frame, image: np.ndarray, guess_full_px: Vec2) -> PsfFit:
    """The off-axis PSF's position in `frame`, sky-subtracted as `image` (PhaseFault if
    refused)."""
    try:
        return await asyncio.to_thread(fit_psf_near, frame, image, guess_full_px,
                                       run.params.calibration, run.lod_px)
    except PsfRefused as exc:
        raise PhaseFault(exc.code, exc.reason) from exc


async def measure_psf(run: Run, frame: Frame, sky: SkyFrame, expected_full_px: Vec2
                      ) -> PsfMeasurement:
    """The off-axis PSF of `frame` measured and checked (qacitsd.psf), off the event loop;
    PhaseFault when it cannot be trusted."""
    _check_finite(frame, "psf")
    if not sky.matches(frame):
        raise PhaseFault("bad_frame", "the PSF frame and its sky differ in geometry")
    try:
        return await asyncio.to_thread(
            measure_off_axis_psf, frame, sky.pixels, expected_full_px,
            params=run.params.calibration, limits=run.limits, lod_px=run.lod_px,
            model=run.model)
    except PsfRefused as exc:
        raise PhaseFault(exc.code, exc.reason) from exc


async def _psf_geometry(run: Run, sky: SkyFrame, star0: Vec2, t0_s: float) -> dict[str, Any]:
    """Nod the off-axis PSF along x and y, fit where it went: the mapping's geometry.

    The command matrix this gives (`run.matrix`) is pure geometry, measured on the PSF's
    fitted positions to ≈ 0.02 px; the star ends where it started.
    """
    d = run.params.matrix.psf_nod_px
    commanded: list[Vec2] = [(0.0, 0.0)]
    measured: list[Vec2] = [(star0[0] / run.lod_px, star0[1] / run.lod_px)]
    times: list[float] = [t0_s]
    here = (0.0, 0.0)
    for target in ((d, 0.0), (0.0, d), (-d, 0.0), (0.0, -d)):
        await run.checkpoint()
        await nod(run, target[0] - here[0], target[1] - here[1], "PSF nod (mapping geometry)",
                  kind="psf_nod")
        here = target
        run.phase_index += 1
        frame = await take(run, "psf")
        _check_finite(frame, "psf")
        guess = (star0[0] + target[0], star0[1] + target[1])
        image = np.asarray(frame.pixels, dtype=np.float64) - sky.pixels
        fit = await _fit_psf(run, frame, image, guess)
        pos = frame.to_full_frame(*fit.position_px)
        commanded.append(target)
        measured.append((pos[0] / run.lod_px, pos[1] / run.lod_px))
        times.append(frame.start_s)
        await emit_frame(run, frame, "psf", phase="calibrating")
    await nod(run, -here[0], -here[1], "back to the off-axis PSF position", kind="psf_back")
    try:
        fit_m = fit_command_matrix(np.array(commanded), np.array(measured), lod_px=run.lod_px,
                                   times_s=np.array(times))
    except ValueError as exc:
        raise PhaseFault("matrix_fit", f"mapping geometry from the PSF nods: {exc}") from exc
    run.matrix = fit_m.matrix
    return _fit_summary(fit_m)


def _fit_summary(fit: CommandMatrixFit) -> dict[str, Any]:
    """What is reported of a command-matrix fit (calibration, telemetry, archive)."""
    return {"rotation_deg": fit.rotation_deg, "scale": fit.scale, "flip": fit.flip,
            "residual_rms_lod": fit.residual_rms_lod, "n_points": fit.n_points,
            "command_matrix_px_per_lod": [list(r) for r in fit.matrix.px_per_lod]}


def _check_finite(frame: Frame, kind: str) -> None:
    if not np.isfinite(frame.pixels).all():
        bad = int(np.count_nonzero(~np.isfinite(frame.pixels)))
        raise PhaseFault("bad_frame", f"{kind} frame holds {bad} non-finite pixels")


# --------------------------------------------------------------------------------------------
# Optimisation and science


async def optimize(run: Run) -> None:
    """Fast frames with a high gain until converged; not converging in time is a fault."""
    o = run.params.optimization
    law = o.law()
    await configure(run, o.itime_s, o.coadds, o.subarray, o.sampmode)
    state = OptimizationState()
    health, health_params = HealthState(), run.params.health()
    run.loop_moves = ()
    run.phase_index, run.phase_total = 0, o.max_iterations
    controller = {"name": "optimization", "gain": o.gain, "threshold_lod": o.threshold_lod}
    while True:
        await run.checkpoint()
        run.phase_index += 1
        frame = await take(run, "optimization")
        result = await estimate(run, frame, "optimization")
        correction = None
        if result.valid:
            state, step = optimization_step(state, result.tt_lod, law)
            if not run.stopping():
                correction = await move_star(run, step.u_lod, "optimisation", loop=True)
        else:
            state, step = optimization_skip(state, law)
        health, fault = health_step(health, valid=result.valid,
                                    error_amp_lod=math.hypot(*result.tt_lod)
                                    if result.valid else None,
                                    corrected=bool(correction and correction["applied"]),
                                    params=health_params)
        await emit_frame(run, frame, "optimization", phase="optimizing",
                         estimate=run.last_estimate, correction=correction,
                         controller=controller)
        if fault:
            raise PhaseFault("unhealthy", f"optimisation: {fault}")
        if result.valid and step.converged:
            return
        if step.exhausted:
            raise PhaseFault("not_converged", (
                f"optimisation did not converge in {o.max_iterations} iterations "
                f"(|T| < {o.threshold_lod:g} λ/D_L for {o.n_converged} frames); last "
                f"estimate {_fmt(result)}"))


async def science(run: Run) -> None:
    """Science frames, each followed by a PI correction, until N frames or a stop."""
    s = run.params.science
    law = s.law()
    await configure(run, s.itime_s, s.coadds, s.subarray, s.sampmode)
    pi = PIState()
    health, health_params = HealthState(), run.params.health()
    run.phase_total = s.frames or None
    controller = {"name": run.params.controller, "gain_p": s.gain_p, "gain_i": s.gain_i,
                  "deadband_lod": s.deadband_lod, "max_step_lod": s.max_step_lod}
    while not s.frames or run.science_done < s.frames:
        await run.checkpoint()
        await psf_upkeep(run)
        run.phase_index = run.science_done + 1
        frame = await take(run, "science")
        result = await estimate(run, frame, "science")
        correction = None
        error_amp = None
        if result.valid:
            new_pi, step = pi_step(pi, result.tt_lod, law)
            error_amp = math.hypot(*step.error_lod)
            if step.in_deadband:
                pi = new_pi
                correction = {"applied": False, "u_lod": [0.0, 0.0], "offset_px": [0.0, 0.0],
                              "in_deadband": True, "clamped": False, "refused": "",
                              "error_lod": list(step.error_lod),
                              "integral_lod": list(step.integral_lod)}
            elif not run.stopping():
                correction = await move_star(run, step.u_lod, "science PI", loop=True)
                correction.update(error_lod=list(step.error_lod), in_deadband=False,
                                  clamped=step.clamped, integral_lod=list(step.integral_lod))
                if correction["applied"]:
                    pi = new_pi   # a refused move leaves the integral as it was
        health, fault = health_step(
            health, valid=result.valid, error_amp_lod=error_amp,
            corrected=bool(correction and correction["applied"]), params=health_params)
        run.science_done += 1
        await emit_frame(run, frame, "science", phase="science", estimate=run.last_estimate,
                         correction=correction, controller=controller)
        if fault:
            raise PhaseFault("unhealthy", f"science: {fault}")


async def psf_upkeep(run: Run) -> None:
    """Between two science frames: the transparency followed (the region flux against
    F_psf), and F_psf measured again once science.psf_refresh_min of sky time has passed."""
    await _follow_transparency(run)
    minutes = run.params.science.psf_refresh_min
    if minutes <= 0 or run.calibration is None:
        return
    if run.psf_measured_s is None:   # a reused calibration: the schedule starts now
        run.psf_measured_s = run.last_frame_s
    if run.last_frame_s - run.psf_measured_s >= 60.0 * minutes:
        await refresh_psf(run)


async def _follow_transparency(run: Run) -> None:
    """The latest science frame's region flux against the first frames' (qacitsd.psf)."""
    if run.science_done == 0:   # the latest estimate is still optimisation's
        return
    seen = transparency(run.region_flux_reference, run.last_estimate)
    if seen is None:
        return
    cal = run.calibration
    run.transparency = {"frame_number": run.frame_number, **seen,
                        "psf_flux_dn_per_s": cal.psf_flux_dn_per_s if cal else None}
    await run.emit(events.Event(events.TRANSPARENCY, {"sequence_id": run.sequence_id,
                                                      **run.transparency}))


async def refresh_psf(run: Run) -> dict[str, Any]:
    """F_psf again: the nod to the off-axis PSF position, one PSF frame, the nod back.

    A PSF the checks refuse (measure_psf) leaves F_psf as it was and is reported; a measured
    F_psf is also refused beyond calibration.psf_flux_factor of the one in force (a cloud
    passing during that frame).  The sky time taken (two settles and the frame) is counted
    in `run.psf_refresh_sky_s`.  If anything fails on the way, the nod is undone by the
    engine like every excursion.
    """
    cal = run.calibration
    assert cal is not None
    p, s = run.params.calibration, run.params.science
    dx, dy = p.psf_offset_px
    before = cal.psf_flux_dn_per_s
    away = await nod(run, dx, dy, "F_psf refresh: to the off-axis PSF position",
                     kind="psf_refresh")
    await configure(run, p.psf_itime_s, p.psf_coadds, p.psf_subarray, p.sampmode,
                    center_px=run.nominal_center_px)
    frame = await take(run, "psf")
    record: dict[str, Any] = {"accepted": False, "psf_flux_before_dn_per_s": before,
                              "frame_number": run.frame_number, "t_s": frame.start_s}
    expected = (cal.vortex_center_px[0] + dx, cal.vortex_center_px[1] + dy)
    try:
        m = await measure_psf(run, frame, cal.skies["psf"], expected)
        rate = m.rate_dn_per_s(frame.exptime_s)
        record.update(psf_flux_dn_per_s=rate, ratio=rate / before,
                      psf_position_px=list(m.star_px), fwhm_px=m.fit.fwhm_px)
        check_flux_ratio(rate, before, p.psf_flux_factor, "the one in force",
                         "kept, a cloud may have passed")
    except (PhaseFault, PsfRefused) as exc:
        record.update(code=exc.code, reason=exc.reason)
    else:
        record["accepted"] = True
        cal.psf_flux_dn_per_s = rate
        cal.psf.update(flux_dn=m.flux_dn, exptime_s=frame.exptime_s, fwhm_px=m.fit.fwhm_px)
    run.psf_measured_s = frame.start_s   # a refused one too: the schedule goes on
    await emit_frame(run, frame, "psf", phase="science")
    back = await nod(run, -dx, -dy, "F_psf refresh: back onto the vortex",
                     kind="psf_refresh_back")
    await configure(run, s.itime_s, s.coadds, s.subarray, s.sampmode)
    sky_s = away.settle_s + (frame.duration_s or frame.exptime_s) + back.settle_s
    run.psf_refresh_sky_s += sky_s
    record["sky_s"] = sky_s
    (_log.info if record["accepted"] else _log.warning)("psf_refresh", **record)
    await run.emit(events.Event(events.CALIBRATION, {
        "sequence_id": run.sequence_id, **cal.as_dict(),
        "command_matrix_px_per_lod": [list(r) for r in run.command_matrix().px_per_lod],
        "psf_refresh": record}))
    return record


async def measure_matrix(run: Run) -> CommandMatrix:
    """Offsets of ±step λ/D_L along x and y from the centre → the loop's 2×2 response.

    A least-squares fit of the outer estimates against the commands (with a drift term) gives
    the response matrix; `matrix.use` says whether the loop takes it, or keeps the mapping's
    geometry measured on the PSF nods during calibration.  Both are reported.
    """
    m = run.params.matrix
    kind = m.frames
    f = run.params.science if kind == "science" else run.params.optimization
    await configure(run, f.itime_s, f.coadds, f.subarray, f.sampmode)
    step_px = m.step_lod * run.lod_px
    points = [(0.0, 0.0), (step_px, 0.0), (-step_px, 0.0), (0.0, step_px), (0.0, -step_px)]
    commanded, measured, times = [], [], []
    run.phase_index, run.phase_total = 0, len(points) * m.frames_per_point
    here = (0.0, 0.0)
    # the points are commanded in detector px: whatever matrix is in force does not steer them
    for target in points:
        await nod(run, target[0] - here[0], target[1] - here[1], "command-matrix point",
                  kind="matrix_point")
        here = target
        for _ in range(m.frames_per_point):
            await run.checkpoint()
            run.phase_index += 1
            frame = await take(run, "matrix")
            result = await estimate(run, frame, kind)
            await emit_frame(run, frame, "matrix", phase="calibrating",
                             estimate=run.last_estimate)
            if result.valid:
                commanded.append(target)
                measured.append(result.tt_lod)
                times.append(frame.start_s)
    await nod(run, -here[0], -here[1], "back to the centre", kind="matrix_back")
    try:
        fit = fit_command_matrix(np.array(commanded), np.array(measured), lod_px=run.lod_px,
                                 times_s=np.array(times))
    except ValueError as exc:
        raise PhaseFault("matrix_fit", f"command matrix: {exc}") from exc
    geometry = run.calibration.psf.get("geometry") if run.calibration else None
    response = _fit_summary(fit)
    if m.use == "response" or geometry is None:
        run.matrix, used = fit.matrix, "response"
    else:
        used = "geometry"   # already in run.matrix since the PSF nods
    run.matrix_fit = {"used": used, "response": response, "geometry": geometry}
    matrix = run.command_matrix()
    await run.emit(events.Event(events.CALIBRATION, {
        "sequence_id": run.sequence_id,
        **(run.calibration.as_dict() if run.calibration else {}),
        "command_matrix_px_per_lod": [list(r) for r in matrix.px_per_lod],
        "command_matrix_fit": run.matrix_fit}))
    return matrix


def _fmt(result: FrameEstimate) -> str:
    if not result.valid:
        return f"invalid ({result.reason})"
    return f"({result.tt_lod[0]:+.3f}, {result.tt_lod[1]:+.3f}) λ/D_L"

