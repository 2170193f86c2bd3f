"""`qacits-sim serve`: camera, telescope and sim-only control servers around one World."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import json
import math
import os
import queue
import re
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any, TypeVar

import numpy as np
import zmq
import zmq.asyncio
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from instruments.wire import BUSY, UUID_PATTERN, is_local_endpoint, new_request_id
from instruments.zmq_curve import CurveError, load_keypair, start_authenticator
from instruments.zmq_guard import BindRefusedError, prepare_ipc, raise_fd_limit
from instruments.zmq_server import Command, CommandError, RequestServer, Result, ServerRequest
from qacitsd.runtime.logs import configure_logging, flush_suppressed, get_logger
from qacitsd.runtime.sdnotify import Notifier, watchdog_pings
from sim.clock import VirtualClock
from sim.config import (
    Scenario,
    SimConfig,
    default_scenarios_dir,
    parse_change,
    scenario_names,
)
from sim.world import RenderCancelled, World

T = TypeVar("T")

log = get_logger("sim.servers")

# A scenario `load` names a file of the scenarios directory: no paths, no dots, no separators.
SCENARIO_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$"
_SCENARIO_NAME = re.compile(SCENARIO_NAME_PATTERN)

# How long an abort waits for the exposures it cancelled to be over before it answers.
ABORT_SETTLE_S = 10.0


# --------------------------------------------------------------------------------------------
# Arguments of each command (validated strictly: unknown keys are errors, a number is a JSON
# number — an integer is accepted where a float is expected, never a bool or a string)


def _finite(value: Any) -> Any:
    # before the range checks: NaN fails every comparison, and "must be ≤ 86400" misleads
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("must be finite")
    return value


FiniteFloat = Annotated[float, BeforeValidator(_finite)]
PairPx = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]


class _Args(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class NoArgs(_Args):
    """Commands without arguments."""


class ConfigureArgs(_Args):
    """camera.configure: ranges are the camera's limits (status → limits), checked by World."""

    itime_s: FiniteFloat
    coadds: int
    subarray: int
    sampmode: int
    subarray_center: PairPx | None = None


class AbortArgs(_Args):
    """camera.abort: one request id, or every exposure in flight."""

    request_id: str | None = Field(None, max_length=64, pattern=UUID_PATTERN)


class OffsetArgs(_Args):
    """telescope.offset (relative, detector px)."""

    dx_px: FiniteFloat
    dy_px: FiniteFloat


class ScenarioArgs(_Args):
    """control.scenario: load a named scenario (fresh World and clock) and/or change it live."""

    load: str | None = Field(None, max_length=4096)
    change: dict[str, Any] | None = None


class DropReply(_Args):
    """Lose the next `count` final replies of `command` on `server` (work still done once)."""

    server: str = Field(pattern="^(camera|telescope|control)$")
    command: str = Field(pattern=r"^[a-z][a-z0-9_.]{0,63}$")
    count: int = Field(1, ge=1, le=100)


FrameCount = Annotated[int, Field(ge=0, le=1000)]


class InjectArgs(_Args):
    """control.inject: faults for tests.  The frame and offset faults hit the next N of them."""

    stall_expose_s: FiniteFloat | None = Field(None, ge=0.0, le=3600.0)
    stall_exposures: FrameCount | None = None       # how many exposures stall (default 1)
    stall_render_s: FiniteFloat | None = Field(None, ge=0.0, le=3600.0)
    drop_reply: DropReply | None = None
    reject_offsets: FrameCount | None = None        # answered with an error, nothing moves
    nan_frames: FrameCount | None = None            # every pixel NaN
    dome_closed_frames: FrameCount | None = None    # no star: the sky alone
    wrong_shape_frames: FrameCount | None = None    # 8 rows short of the configured sub-array
    saturated_frames: FrameCount | None = None      # a saturated core on the vortex
    lyot_step: PairPx | None = None                 # the wheel moves now (fraction of D)
    star_lost_lod: FiniteFloat | None = Field(None, ge=-20.0, le=20.0)   # a jump along +x, +y
    # a slow camera: the next abort_delays aborts (default 1) act and answer this late
    abort_delay_s: FiniteFloat | None = Field(None, ge=0.0, le=3600.0)
    abort_delays: FrameCount | None = None
    # a slow telescope: the next offset_delays offsets (default 1) move at once, then take
    # this long (wall time) to settle and answer: mid-move meanwhile
    offset_delay_s: FiniteFloat | None = Field(None, ge=0.0, le=3600.0)
    offset_delays: FrameCount | None = None


class WaitArgs(_Args):
    """control.wait: let virtual time pass (drift keeps running)."""

    dt_s: FiniteFloat = Field(ge=0.0, le=86400.0)


A = TypeVar("A", bound=_Args)


def _parse(model: type[A], req: ServerRequest) -> A:
    return model.model_validate(req.args)


# --------------------------------------------------------------------------------------------
# Rendering off the event loop


def _in_daemon_thread(lock: threading.Lock, fn: Callable[[], T], *,
                      name: str = "sim-render") -> asyncio.Future[T]:
    """Run fn in the render thread (one at a time, under `lock`).

    The event loop only ever awaits the returned future, so every port keeps answering while
    fn runs; a daemon thread never holds up process exit on SIGTERM.  Cancelling the future
    does not stop fn: a render is stopped through its cancel event (World.expose).  One
    long-lived thread runs every job: a new thread per frame got a fresh malloc arena, whose
    frame-sized arrays were page-faulted in anew each time (≈ 10 % of a science frame).
    """
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[T] = loop.create_future()

    def settle(value: Any, error: BaseException | None) -> None:
        if fut.done():
            return
        if error is not None:
            fut.set_exception(error)
        else:
            fut.set_result(value)

    def work() -> None:
        with lock:
            try:
                value = fn()
            except BaseException as exc:
                with contextlib.suppress(RuntimeError):  # loop closed at shutdown
                    loop.call_soon_threadsafe(settle, None, exc)
                return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle, value, None)

    _worker(name).put(work)
    return fut


_workers: dict[str, queue.SimpleQueue[Callable[[], None]]] = {}
_workers_lock = threading.Lock()


def _worker(name: str) -> queue.SimpleQueue[Callable[[], None]]:
    """The job queue of the long-lived daemon thread `name` (started on first use)."""
    with _workers_lock:
        jobs = _workers.get(name)
        if jobs is None:
            jobs = _workers[name] = queue.SimpleQueue()

            def run() -> None:
                while True:
                    jobs.get()()

            threading.Thread(target=run, name=name, daemon=True).start()
        return jobs


# --------------------------------------------------------------------------------------------
# The observatory


class Observatory:
    """One World, one clock, and the command handlers of the three servers.

    `boot_id` (a UUID drawn at start) is shared by the three servers, so a client sees one
    boot per process.  `scenario_files` maps the names (and paths) of scenario files given on
    the command line to their paths: with the scenarios directory, all `scenario load` reads.
    """

    def __init__(self, sim_config: SimConfig, scenario: Scenario, *, profile: str | None,
                 time_scale: float, boot_id: str | None = None,
                 scenario_files: Mapping[str, Path] | None = None) -> None:

        self.sim_config = sim_config
        self.profile = profile or sim_config.default_profile
        self.world = World(sim_config, scenario, profile=self.profile)
        self.clock = VirtualClock(time_scale, epoch_utc=scenario.epoch_utc)
        self.boot_id = boot_id or new_request_id()
        self.scenario_files = dict(scenario_files or {})
        self.servers: dict[str, RequestServer] = {}
        self.stall_expose_s = 0.0
        self.stall_exposures = 0
        self.stall_render_s = 0.0
        self.frame_faults: Counter[str] = Counter()   # kind → next N frames it spoils
        self.reject_offsets = 0
        self.abort_delay = (0.0, 0)       # (seconds, how many aborts it still applies to)
        self.offset_delay = (0.0, 0)      # (seconds, how many offsets it still applies to)
        self.render_wall_s = 2.0          # running guess of a render's wall time (for acks)
        self._render_lock = threading.Lock()
        self._exposing: set[str] = set()
        self._cancels: dict[str, threading.Event] = {}    # request id → its render's cancel
        self._ended: dict[str, asyncio.Event] = {}         # request id → set once it is over
        self._mask: tuple[World, np.ndarray] | None = None
        self._loading = False

    # ---------------------------------------------------------------- shared
    def _now(self) -> dict[str, Any]:
        t = self.clock.now_s()
        return {"t_s": t, "utc": self.clock.utc(t).isoformat()}

    async def ping(self, req: ServerRequest) -> dict[str, Any]:
        """Every endpoint: boot id, scenario, pid and virtual time."""
        _parse(NoArgs, req)
        return {"boot_id": self.boot_id, "scenario": self.world.scenario.name,
                "pid": os.getpid(), **self._now()}

    # ---------------------------------------------------------------- camera
    def camera_handlers(self) -> dict[str, Command]:
        """Handler table of the camera server."""
        return {
            "ping": Command(self.ping, immediate=True),
            "status": Command(self.camera_status, immediate=True),
            "bad_pixels": Command(self.bad_pixels, immediate=True),
            "configure": Command(self.configure),
            "expose": Command(self.expose, eta_s=self._expose_eta),
            "abort": Command(self.abort),
        }

    def _settings_dict(self) -> dict[str, Any]:
        s = self.world.settings
        d = asdict(s)
        d["origin_px"] = list(s.origin_px)
        d["duration_s"] = self.world.exposure_duration_s(s)
        return d

    async def camera_status(self, req: ServerRequest) -> dict[str, Any]:
        """Current settings, whether an exposure is in flight, the limits, virtual time."""
        _parse(NoArgs, req)
        return {"settings": self._settings_dict(), "exposing": sorted(self._exposing),
                "limits": self.world.limits.to_dict(),
                "scenario": self.world.scenario.name, **self._now()}

    async def bad_pixels(self, req: ServerRequest) -> Result:
        """The detector's full-frame bad-pixel mask as uint8 (1 = hot or dead)."""
        _parse(NoArgs, req)
        world = self.world
        if self._mask is None or self._mask[0] is not world:
            mask = world.detector.bad_pixel_map.astype(np.uint8)
            mask.setflags(write=False)   # sent without a copy, again and again
            self._mask = (world, mask)
        mask = self._mask[1]
        return Result({"shape": list(mask.shape), "n_bad": int(mask.sum()),
                       "meaning": "1 = bad (hot or dead), 0 = good; full frame, row = y"}, mask)

    async def configure(self, req: ServerRequest) -> dict[str, Any]:
        """Validate and set ITIME, COADDS, sub-array, SAMPMODE (World raises ValueError)."""
        a = _parse(ConfigureArgs, req)
        if self._exposing:
            raise CommandError(BUSY, "cannot configure during an exposure; abort it first")
        if self._loading:   # the World being replaced would forget these settings
            raise CommandError(BUSY, "a scenario is loading; configure when it is loaded")
        center = None if a.subarray_center is None else (a.subarray_center[0],
                                                         a.subarray_center[1])
        self.world.configure(a.itime_s, a.coadds, a.subarray, a.sampmode, center)
        return self._settings_dict()

    def _expose_eta(self, req: ServerRequest) -> float:
        duration = self.world.exposure_duration_s(self.world.settings)
        return duration * self.clock.time_scale + self.render_wall_s

    async def expose(self, req: ServerRequest) -> Result:
        """Render one frame in a worker thread while the clock advances by its duration.

        An abort (or a scenario load) cancels this handler: that sets the render's cancel
        event, so the worker stops at its next check and releases the render lock.
        """
        _parse(NoArgs, req)
        if self._exposing:
            raise CommandError(BUSY, f"an exposure is in flight ({sorted(self._exposing)[0]}); "
                                     "abort it first")
        if self._loading:   # it would render the World being replaced
            raise CommandError(BUSY, "a scenario is loading; expose when it is loaded")
        world = self.world
        settings = world.settings
        t0 = self.clock.now_s()
        duration = world.exposure_duration_s(settings)
        cancel = threading.Event()
        self._exposing.add(req.id)
        self._cancels[req.id] = cancel
        self._ended[req.id] = asyncio.Event()
        rlog = log.bind(request_id=req.id)
        rlog.info("expose_start", t_s=t0, duration_s=duration, subarray=settings.subarray,
                  itime_s=settings.itime_s, coadds=settings.coadds)
        stall = self.stall_expose_s if self.stall_exposures > 0 else 0.0   # armed N times
        self.stall_exposures = max(0, self.stall_exposures - 1)
        hold, self.stall_render_s = self.stall_render_s, 0.0
        wall0 = time.monotonic()
        render = _in_daemon_thread(self._render_lock, functools.partial(
            _render, world, t0, settings, cancel, req.id, hold))
        advance = asyncio.ensure_future(self.clock.advance(duration))
        try:
            exposure, _ = await asyncio.gather(render, advance)
            self.render_wall_s = 0.5 * self.render_wall_s + 0.5 * (time.monotonic() - wall0)
            if stall > 0:   # fault injection: hang after reading out
                rlog.warning("expose_stalling", stall_s=stall)
                await asyncio.sleep(stall)
        except asyncio.CancelledError:
            cancel.set()        # the render thread stops at its next check
            render.cancel()
            advance.cancel()
            rlog.info("expose_aborted", t_s=self.clock.now_s())
            raise
        except BaseException:
            cancel.set()        # e.g. the render failed: stop the clock's advance too
            advance.cancel()
            raise
        finally:
            self._exposing.discard(req.id)
            self._cancels.pop(req.id, None)
            ended = self._ended.pop(req.id, None)
            if ended is not None:
                ended.set()
        s = settings
        result = {
            "origin_px": list(s.origin_px),
            "itime_s": s.itime_s,
            "coadds": s.coadds,
            "subarray": s.subarray,
            "sampmode": s.sampmode,
            "start_s": exposure.start_s,
            "start_utc": self.clock.utc(exposure.start_s).isoformat(),
            "duration_s": exposure.duration_s,
            "header": _json_safe(exposure.header),
        }
        rlog.info("expose_done", t_s=self.clock.now_s())
        return Result(result, self._spoiled(exposure.pixels, world, settings, t0, rlog))

    def _spoiled(self, pixels: Any, world: World, settings: Any, t0: float, rlog: Any) -> Any:
        """The frame as a fault injection leaves it (most often: as it is)."""
        kind = next((k for k in ("nan", "dome_closed", "wrong_shape", "saturated")
                     if self.frame_faults[k] > 0), None)
        if kind is None:
            return pixels
        self.frame_faults[kind] -= 1
        rlog.warning("frame_spoiled_by_fault_injection", fault=kind)
        if kind == "nan":
            return np.full_like(pixels, np.nan)
        if kind == "wrong_shape":
            return np.ascontiguousarray(pixels[8:])
        if kind == "dome_closed":
            rate = world.sky_rate(settings, t0)
            rng = np.random.default_rng(int(t0 * 1000) & 0xFFFFFFFF)
            return world.detector.read(rate, settings.itime_s, settings.coadds, settings.sampmode,
                                       rng, origin_px=settings.origin_px)
        # saturated: the core on the vortex reads the saturation level in every coadd
        out = np.array(pixels, copy=True)
        cx, cy = world.vortex_center_px(t0)
        x, y = round(cx) - settings.origin_px[0], round(cy) - settings.origin_px[1]
        level = settings.coadds * self.sim_config.detector.saturation_dn
        out[max(y - 2, 0):y + 3, max(x - 2, 0):x + 3] = level
        return out

    def _cancel_exposures(self, request_ids: list[str]) -> list[str]:
        """Cancel exposures in flight: their renders stop, their replies say `aborted`."""
        server = self.servers["camera"]
        cancelled = []
        for rid in request_ids:
            event = self._cancels.get(rid)
            if event is not None:
                event.set()   # at once, even before the handler task sees its cancellation
            if server.cancel(rid):
                cancelled.append(rid)
        # no longer in flight for the client from now: the abort's reply may reach it, and its
        # next expose arrive, before the cancelled handler has run its cleanup (the render
        # lock still keeps the two renders apart)
        self._exposing.difference_update(cancelled)
        return cancelled

    async def abort(self, req: ServerRequest) -> dict[str, Any]:
        """Cancel one exposure (by request id) or all in flight; their expose replies `aborted`."""
        a = _parse(AbortArgs, req)
        delay = self._take_delay("abort_delay")
        if delay > 0:   # fault injection: a camera slow to act on an abort
            log.warning("abort_delayed_by_fault_injection", request_id=req.id, delay_s=delay)
            await asyncio.sleep(delay)
        targets = ([a.request_id] if a.request_id
                   else self.servers["camera"].in_progress("expose"))
        ends = [self._ended[rid] for rid in targets if rid in self._ended]
        aborted = self._cancel_exposures(targets)
        # answered once they are over (a render stops at its next check): a configure sent
        # after this reply finds the camera free
        if ends:
            try:
                await asyncio.wait_for(asyncio.gather(*(e.wait() for e in ends)),
                                       ABORT_SETTLE_S)
            except TimeoutError:
                log.error("abort_unsettled", request_id=req.id, aborted=aborted,
                          waited_s=ABORT_SETTLE_S)
        log.info("abort", request_id=req.id, aborted=aborted)
        return {"aborted": aborted}

    # ---------------------------------------------------------------- telescope
    def telescope_handlers(self) -> dict[str, Command]:
        """Handler table of the telescope server."""
        return {
            "ping": Command(self.ping, immediate=True),
            "status": Command(self.telescope_status, immediate=True),
            "position": Command(self.position, immediate=True),
            "offset": Command(self.offset, eta_s=lambda r: (
                self.sim_config.instrument.settle_s * self.clock.time_scale)),
        }

    def _position(self) -> dict[str, Any]:
        p = self.world.telescope_position()
        return {"position_px": [p["dx_px"], p["dy_px"]], "n_offsets": p.get("n_offsets", 0)}

    async def position(self, req: ServerRequest) -> dict[str, Any]:
        """Accumulated commanded offsets (px)."""
        _parse(NoArgs, req)
        return self._position()

    async def telescope_status(self, req: ServerRequest) -> dict[str, Any]:
        """Position, tracking, virtual time."""
        _parse(NoArgs, req)
        return {**self._position(), "tracking": True, "scenario": self.world.scenario.name,
                **self._now()}

    async def offset(self, req: ServerRequest) -> dict[str, Any]:
        """Apply a relative offset through the World's mapping, then let it settle."""
        a = _parse(OffsetArgs, req)
        if self.reject_offsets > 0:   # fault injection: the telescope says no, nothing moves
            self.reject_offsets -= 1
            log.warning("offset_rejected_by_fault_injection", request_id=req.id)
            raise CommandError("rejected", "offset rejected by the telescope (fault injection)")
        t = self.clock.now_s()
        settle_s = float(self.world.offset(t, a.dx_px, a.dy_px))
        log.info("offset", request_id=req.id, t_s=t, dx_px=a.dx_px, dy_px=a.dy_px,
                 settle_s=settle_s)
        delay = self._take_delay("offset_delay")
        if delay > 0:   # fault injection: moved at once, settling (in wall time) meanwhile
            log.warning("offset_delayed_by_fault_injection", request_id=req.id, delay_s=delay)
            await asyncio.sleep(delay)
        await self.clock.advance(settle_s)
        return {"dx_px": a.dx_px, "dy_px": a.dy_px, "settle_s": settle_s, **self._position(),
                **self._now()}

    def _take_delay(self, name: str) -> float:
        """An armed delay (`abort_delay` or `offset_delay`) for this call, counted down."""
        delay_s, left = getattr(self, name)
        if left <= 0:
            return 0.0
        setattr(self, name, (delay_s, left - 1))
        return float(delay_s)

    # ---------------------------------------------------------------- control (sim only)
    def control_handlers(self) -> dict[str, Command]:
        """Handler table of the sim-only control server."""
        return {
            "ping": Command(self.ping, immediate=True),
            "truth": Command(self.truth, immediate=True),
            "scenario": Command(self.scenario),
            "inject": Command(self.inject),
            "wait": Command(self.wait),
        }

    async def truth(self, req: ServerRequest) -> dict[str, Any]:
        """The World's truth now (true tip-tilt, star, vortex, Lyot shift, …)."""
        _parse(NoArgs, req)
        t = self.clock.now_s()
        return {**self.world.truth(t), "utc": self.clock.utc(t).isoformat(),
                "time_scale": self.clock.time_scale, "profile": self.profile}

    def scenario_path(self, name: str) -> Path:
        """The file a `scenario load` of `name` reads; ValueError for anything else.

        Only a scenario name of the scenarios directory, or a file given on the command line
        (by its name or its path as given): a path from the wire is never opened.
        """
        given = self.scenario_files.get(name)
        if given is not None:
            return given
        directory = default_scenarios_dir(self.sim_config)
        known = sorted({*scenario_names(directory),
                        *(k for k in self.scenario_files if _SCENARIO_NAME.match(k))})
        if not _SCENARIO_NAME.match(name):
            raise ValueError(
                f"load: {name[:80]!r} is not a scenario name (letters, digits, '-', '_'; "
                f"no paths: other files only if given to qacits-sim serve --scenario-file); "
                f"known: {', '.join(known)}")
        path = directory / f"{name}.toml"
        if not path.is_file():
            raise ValueError(f"load: no scenario named {name!r}; known: {', '.join(known)}")
        return path

    async def scenario(self, req: ServerRequest) -> dict[str, Any]:
        """Load a scenario (new World, clock back to its epoch) and/or apply a live change."""
        from sim.config import load_scenario

        a = _parse(ScenarioArgs, req)
        # everything is validated before anything changes: a bad change loads nothing
        scenario = load_scenario(self.scenario_path(a.load)) if a.load is not None else None
        if a.change is not None:
            parse_change(a.change)   # unknown keys, strict types and ranges, named (sim.config)
        if scenario is not None:
            if self._loading:   # one World in the making at a time: memory stays bounded
                raise CommandError(BUSY, "a scenario load is in progress; retry when it ends")
            self._loading = True
            try:
                self._cancel_exposures(self.servers["camera"].in_progress("expose"))
                # built and prepared in the worker (seconds of work): the ports keep answering
                world = await _in_daemon_thread(self._render_lock, functools.partial(
                    _new_world, self.sim_config, scenario, self.profile), name="sim-load")
            finally:
                self._loading = False
            self.world = world
            self.clock.reset(epoch_utc=scenario.epoch_utc)
            log.info("scenario_loaded", request_id=req.id, scenario=scenario.name)
        if a.change is not None:
            self.world.apply_scenario_change(self.clock.now_s(), a.change)
        return await self.truth(ServerRequest(id=req.id, command="truth", args={}))

    async def inject(self, req: ServerRequest) -> dict[str, Any]:
        """Arm faults: stall the next exposure (after its read-out, on the event loop, or in
        its render, holding the render lock as a very long render does), lose the next final
        reply(ies) of a command, slow the next aborts or offsets (in wall time), refuse
        offsets, spoil frames, move the Lyot stop or the star."""
        a = _parse(InjectArgs, req)
        if a.drop_reply is not None:
            known = self.servers[a.drop_reply.server].commands
            if a.drop_reply.command not in known:   # the fault table holds known keys only
                raise ValueError(f"drop_reply.command: {a.drop_reply.command!r} is not a "
                                 f"{a.drop_reply.server} command ({', '.join(sorted(known))})")
        if a.stall_expose_s is not None:
            self.stall_expose_s = a.stall_expose_s
            self.stall_exposures = 1 if a.stall_exposures is None else a.stall_exposures
        if a.stall_render_s is not None:
            self.stall_render_s = a.stall_render_s
        if a.drop_reply is not None:
            self.servers[a.drop_reply.server].drop_replies[a.drop_reply.command] += (
                a.drop_reply.count)
        for kind in ("nan", "dome_closed", "wrong_shape", "saturated"):
            n = getattr(a, f"{kind}_frames")
            if n is not None:
                self.frame_faults[kind] = n
        if a.reject_offsets is not None:
            self.reject_offsets = a.reject_offsets
        if a.abort_delay_s is not None:
            self.abort_delay = (a.abort_delay_s, 1 if a.abort_delays is None else a.abort_delays)
        if a.offset_delay_s is not None:
            self.offset_delay = (a.offset_delay_s,
                                 1 if a.offset_delays is None else a.offset_delays)
        now = self.clock.now_s()
        if a.lyot_step is not None:
            self.world.apply_scenario_change(now, {"lyot_step": list(a.lyot_step)})
        if a.star_lost_lod is not None:
            jump = a.star_lost_lod * self.world.lod_px
            self.world.apply_scenario_change(now, {"star_jump_px": [jump, jump]})
        log.warning("fault_injected", request_id=req.id, args=req.args)
        return {"armed": req.args}

    async def wait(self, req: ServerRequest) -> dict[str, Any]:
        """Advance the virtual clock by dt_s."""
        a = _parse(WaitArgs, req)
        await self.clock.advance(a.dt_s)
        return self._now()


def _render(world: World, t0: float, settings: Any, cancel: threading.Event,
            request_id: str, hold_s: float = 0.0) -> Any:
    """The render thread's work: one frame, or RenderCancelled once `cancel` is set.

    `hold_s` (fault injection) makes the render take that long, holding the render lock,
    unless it is cancelled first: what a render of unbounded cost would do.
    """
    wall0 = time.monotonic()
    if hold_s > 0:
        log.warning("render_stalling", request_id=request_id, stall_s=hold_s)
        cancel.wait(hold_s)
    try:
        return world.expose(t0, settings, cancel=cancel)
    except RenderCancelled:
        log.info("render_cancelled", request_id=request_id,
                 wall_s=round(time.monotonic() - wall0, 3))
        raise


def _new_world(sim_config: SimConfig, scenario: Scenario, profile: str) -> World:
    """A World for a freshly loaded scenario, its caches built."""
    world = World(sim_config, scenario, profile=profile)
    world.prepare()
    return world


def _json_safe(header: dict[str, Any]) -> dict[str, Any]:
    """JSON-able header values (numpy scalars → Python)."""
    out: dict[str, Any] = {}
    for key, value in header.items():
        if hasattr(value, "item"):
            value = value.item()
        out[str(key)] = value
    return out


# --------------------------------------------------------------------------------------------
# Process


def build_parser() -> argparse.ArgumentParser:
    """Arguments of `qacits-sim serve`."""
    p = argparse.ArgumentParser(
        prog="qacits-sim serve",
        description="Run the simulated camera, telescope and control servers around one World. "
                    "Prints one JSON 'ready' line on stdout once bound; logs JSON on stderr.")
    p.add_argument("--config", help="sim.toml (default <repo>/config/sim.toml)")
    p.add_argument("--scenario", help="scenario name or path (default: the config's); a path "
                                      "is also loadable later by `scenario load`")
    p.add_argument("--scenario-file", action="append", default=[], metavar="PATH",
                   help="a scenario file `scenario load` may read, by its name (the file's "
                        "stem) or this path; repeatable (otherwise: the scenarios directory "
                        "only)")
    p.add_argument("--profile", help="fidelity profile, e.g. fast or full (default: config's)")
    p.add_argument("--time-scale", type=float, default=0.0,
                   help="0 jumps event to event (default), 1 real time, in between scaled")
    p.add_argument("--camera-endpoint", help="override, e.g. tcp://127.0.0.1:* or ipc://PATH")
    p.add_argument("--telescope-endpoint", help="override")
    p.add_argument("--control-endpoint", help="override")
    p.add_argument("--curve-secret-key", metavar="FILE",
                   help="serve every port with CurveZMQ, this server's `.key_secret` file "
                        "(needs --curve-allowed-dir)")
    p.add_argument("--curve-allowed-dir", metavar="DIR",
                   help="directory of the `.key` public keys of the clients allowed in")
    p.add_argument("--log-level", default="info")
    return p


async def serve(args: argparse.Namespace, sim_config: SimConfig, scenario: Scenario,
                scenario_files: Mapping[str, Path] | None = None) -> int:
    """Bind the three servers, print the ready line, serve until SIGTERM/SIGINT."""
    limits = sim_config.limits
    endpoints = {
        "camera": args.camera_endpoint or sim_config.endpoints.camera,
        "telescope": args.telescope_endpoint or sim_config.endpoints.telescope,
        "control": args.control_endpoint or sim_config.endpoints.control,
    }
    # what is unsafe is refused before the World is built (seconds of optics)
    curve = bool(args.curve_secret_key)
    try:
        for name, endpoint in endpoints.items():
            if not curve and not is_local_endpoint(endpoint):
                raise BindRefusedError(
                    f"the {name} endpoint {endpoint!r} can be reached from other machines and "
                    "CURVE is off (--curve-secret-key): anyone could read the truth and move "
                    "the telescope")
            prepare_ipc(endpoint, curve=curve)
        keys = load_keypair(args.curve_secret_key) if curve else None
    except (BindRefusedError, CurveError) as exc:
        sys.stderr.write(f"qacits-sim serve: {exc}\n")
        return 1
    obs = Observatory(sim_config, scenario, profile=args.profile, time_scale=args.time_scale,
                      scenario_files=scenario_files)
    obs.world.prepare()   # "ready" means ready to expose at once
    tables = {"camera": obs.camera_handlers(), "telescope": obs.telescope_handlers(),
              "control": obs.control_handlers()}
    ctx = zmq.asyncio.Context()
    authenticator = None
    if keys is not None:
        # every port a CURVE server; the authenticator first, or nothing binds
        try:
            authenticator = await start_authenticator(ctx, args.curve_allowed_dir,
                                                      server="qacits-sim")
        except CurveError as exc:
            ctx.term()
            sys.stderr.write(f"qacits-sim serve: {exc}\n")
            return 1
    try:
        for name, endpoint in endpoints.items():
            obs.servers[name] = RequestServer.bind(
                ctx, endpoint, tables[name], name=name, hwm=limits.hwm,
                max_message_bytes=limits.max_message_bytes, memory_size=limits.request_memory,
                boot_id=obs.boot_id, curve=keys,
                # a key removed from the allow-list is refused from its next request
                authorize=authenticator.allow.is_allowed if authenticator else None)
    except OSError as exc:
        for server in obs.servers.values():
            server.socket.close(0)
        ctx.term()
        sys.stderr.write(f"qacits-sim serve: {exc}\n")
        return 1

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    tasks = [asyncio.create_task(s.serve(), name=f"serve-{n}") for n, s in obs.servers.items()]
    ready = {"event": "ready", **{n: s.endpoint for n, s in obs.servers.items()},
             "scenario": obs.world.scenario.name, "profile": obs.profile,
             "time_scale": obs.clock.time_scale, "pid": os.getpid(), "boot_id": obs.boot_id,
             "curve": keys is not None}
    sys.stdout.write(json.dumps(ready) + "\n")
    sys.stdout.flush()
    log.info("ready", **{k: v for k, v in ready.items() if k != "event"})
    notifier = Notifier.from_env()   # systemd (Type=notify); a no-op elsewhere
    notifier.ready(status=f"serving {obs.world.scenario.name} ({obs.profile})")
    interval = notifier.watchdog_interval_s()
    pinger = (asyncio.create_task(watchdog_pings(
        notifier, interval, lambda: not any(t.done() for t in tasks)), name="watchdog")
        if interval else None)
    stopper = asyncio.create_task(stop.wait())
    flusher = asyncio.create_task(_flush_logs(), name="log-flush")
    done, _ = await asyncio.wait([stopper, *tasks], return_when=asyncio.FIRST_COMPLETED)
    flusher.cancel()
    notifier.stopping()
    if pinger is not None:
        pinger.cancel()
    code = 0
    for t in done:
        if t is not stopper and t.exception() is not None:
            log.error("server_died", task=t.get_name(), error=repr(t.exception()))
            code = 1
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    for server in obs.servers.values():
        await server.close()
    if authenticator is not None:
        authenticator.stop()
    ctx.term()
    log.info("stopped", code=code)
    return code


async def _flush_logs(every_s: float = 1.0) -> None:
    """Report the counts of rate-limited log lines once their window is over."""
    while True:
        await asyncio.sleep(every_s)
        flush_suppressed()


def main(argv: list[str] | None = None) -> int:
    """Entry point of `qacits-sim serve`; returns the exit status."""
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    raise_fd_limit()
    from sim.config import ConfigError, load_scenario, load_sim_config

    try:
        sim_config = load_sim_config(args.config)
        scenarios_dir = default_scenarios_dir(sim_config)
        scenario = load_scenario(args.scenario or sim_config.default_scenario, scenarios_dir)
        files = [*args.scenario_file]
        if args.scenario is not None and (args.scenario.endswith(".toml")
                                          or Path(args.scenario).is_file()):
            files.append(args.scenario)
        scenario_files = _scenario_files(files)
        if args.profile is not None:
            sim_config.profile(args.profile)
    except (ConfigError, KeyError, ValueError) as exc:
        sys.stderr.write(f"qacits-sim serve: {exc}\n")
        return 2
    if args.time_scale < 0:
        sys.stderr.write("qacits-sim serve: --time-scale must be ≥ 0\n")
        return 2
    if bool(args.curve_secret_key) != bool(args.curve_allowed_dir):
        sys.stderr.write("qacits-sim serve: --curve-secret-key and --curve-allowed-dir go "
                         "together\n")
        return 2
    return asyncio.run(serve(args, sim_config, scenario, scenario_files))


def _scenario_files(paths: list[str]) -> dict[str, Path]:
    """Name (file stem) and path-as-given → file, for scenario files named on the command line."""
    from sim.config import ConfigError, load_scenario

    files: dict[str, Path] = {}
    for text in paths:
        path = Path(text).resolve()
        load_scenario(path)   # fail at start, not at the first `scenario load`
        if not _SCENARIO_NAME.match(path.stem):
            raise ConfigError(f"{text}: the file name {path.stem!r} is not a scenario name "
                              "(letters, digits, '-', '_')")
        files[path.stem] = files[text] = files[str(path)] = path
    return files
