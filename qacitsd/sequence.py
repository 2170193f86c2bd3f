"""The engine: runs core/states.py's table, owns pause/stop/abort, runs the phases, emits events.

The engine hands the phases the camera and the telescope behind their guards: every move is
recorded in the sequence's ledger (qacitsd.moves) and every exposure timed for the health
monitor (qacitsd.health).  However a sequence ends (completed, stopped, aborted, a fault,
SIGTERM), it ends through one wind-down: no move but the return is sent from then on, the star
is brought back from an excursion the sequence began (unless the telescope restarted or the
operator said `abort --leave`), and the state follows.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

from instruments.camera import Camera
from instruments.errors import InstrumentError, InstrumentRestarted
from instruments.telescope import Telescope
from qacitsd import events, phases
from qacitsd.core.control import CommandMatrix
from qacitsd.core.model import QacitsModel
from qacitsd.core.states import IllegalTransition, State, Trigger, next_state
from qacitsd.ending import ABORT_CAMERA_TIMEOUT_S, CameraAbort, Ending, ending_of
from qacitsd.health import HealthMonitor, WatchedCamera
from qacitsd.moves import (
    RETURN,
    GuardedTelescope,
    MoveLedger,
    MoveRefused,
    ReturnRefused,
    move_to,
    undo_excursion,
)
from qacitsd.runtime.logs import bind, get_logger
from qacitsd.settings import Settings, SettingsError, flatten, with_overrides

SHUTDOWN_CAMERA_WAIT_S = 2.0
QUICK_PING_S = 0.5             # start/resume: the ping of an instrument known down


class EngineError(Exception):
    """A command the engine refuses: a stable `code` and a message for the operator."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


StateListener = Callable[[State, Mapping[str, Any]], None]


class Engine:
    """One daemon's observing sequences over a Camera and a Telescope, one at a time."""

    def __init__(self, *, camera: Camera, telescope: Telescope, settings: Settings,
                 model: QacitsModel, subscribers: Sequence[events.Subscriber] = (),
                 version: str = "") -> None:
        d = settings.daemon
        self.raw_camera = camera          # the camera abort goes straight to it, always
        self.telescope = GuardedTelescope(telescope, gate=self._move_gate,
                                          answered=lambda: self.health.answered("telescope"))
        self.health = HealthMonitor({"camera": camera, "telescope": self.telescope},
                                    interval_s=d.health_interval_s,
                                    timeout_s=d.health_timeout_s, margin_s=d.instrument_margin_s)
        self.camera = WatchedCamera(camera, self.health, gate=self._exposure_gate)
        self.health.on_change.append(self._health_changed)
        self.health.on_round.append(self._health_round)
        self.settings = settings
        self.model = model
        self.subscribers = list(subscribers)
        self.version = version
        self.plate = settings.plate.plate()
        self.params = settings.sequence
        self.state = State.IDLE
        self.calibration: phases.Calibration | None = None
        self.matrix: CommandMatrix | None = None
        self.matrix_fit: dict[str, Any] | None = None
        self.state_listeners: list[StateListener] = []
        self.data_dir_source: Callable[[], str | None] = lambda: None
        self._run: phases.Run | None = None
        self._task: asyncio.Task[None] | None = None    # the sequence: its work, then its end
        self._work: asyncio.Task[None] | None = None    # the work alone: what an abort cancels
        self._kind = ""
        self._previous: State | None = None
        self._resume = asyncio.Event()
        self._stop = False
        self._ending: Ending | None = None      # set: the sequence is winding down
        self._leave = False                     # abort --leave: the star stays where it is
        self._abort: dict[str, Any] | None = None
        self._fault: dict[str, Any] | None = None
        self._last_outcome: dict[str, Any] | None = None
        # the net of the manual offsets since the last sequence began (safety.max_manual_sum_px)
        self.manual_net_px: tuple[float, float] = (0.0, 0.0)
        self._started_mono = time.monotonic()
        self._log = get_logger("qacitsd.sequence")
        self.camera_abort = CameraAbort(camera, self._log)

    # ------------------------------------------------------------------ events and states
    async def emit(self, event: events.Event) -> None:
        """Hand an event to every subscriber in order (an archive failure propagates)."""
        if event.topic == events.FRAME:
            self._note_converged(event.data)
        for sub in self.subscribers:
            await sub.handle(event)

    async def _emit_quietly(self, event: events.Event) -> None:
        try:
            await self.emit(event)
        except Exception as exc:   # a report about a failure must not fail in turn
            self._log.error("emit_failed", topic=event.topic, error=str(exc))

    def _can(self, trigger: Trigger) -> bool:
        try:
            self._check(trigger)
        except EngineError:
            return False
        return True

    async def _trigger(self, trigger: Trigger, reason: str = "",
                       extra: Mapping[str, Any] | None = None) -> State:
        before = self.state
        after = next_state(before, trigger, previous=self._previous)
        self.state = after
        if trigger in (Trigger.RESUME, Trigger.FINISHED, Trigger.ABORT, Trigger.STOP):
            self._previous = None
        data = {"state": after.value, "previous": before.value, "trigger": trigger.value,
                "reason": reason, "sequence_id": self._run.sequence_id if self._run else None,
                **(extra or {})}
        self._log.info("state", **data)
        for listener in self.state_listeners:
            try:
                listener(after, data)
            except Exception as exc:   # a listener (systemd's STATUS=) must not stop the state
                self._log.error("state_listener_failed", state=after.value,
                                listener=getattr(listener, "__qualname__", repr(listener)),
                                error=f"{type(exc).__name__}: {exc}", exc_info=True)
        await self._emit_quietly(events.Event(events.STATE, data))
        return after

    def _check(self, trigger: Trigger) -> None:
        try:
            next_state(self.state, trigger, previous=self._previous or State.SCIENCE)
        except IllegalTransition as exc:
            raise EngineError("illegal_transition", str(exc)) from None

    def _running(self) -> bool:
        return self._task is not None and not self._task.done()

    # ------------------------------------------------------------------ the guards
    def _move_gate(self, kind: str) -> str | None:
        """Why a move of `kind` may not be sent now (None: it may)."""
        if kind == RETURN:
            return None
        if self._ending is not None:
            return f"the sequence is ending ({self._ending[0]}): no move but the return"
        if self.state is State.ABORTING:
            return "aborting: no move but the return"
        if self._running() and (self._stop or self.state is State.STOPPING):
            return "stopping: no move but the return"
        return None

    def _exposure_gate(self) -> str | None:
        if self._ending is not None or self.state is State.ABORTING:
            return "the sequence is ending: no new exposure"
        return None

    # ------------------------------------------------------------------ commands
    async def start(self, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Begin a whole sequence: calibration, optimisation, science."""
        return await self._begin("sequence", Trigger.START, overrides)

    async def calibrate(self, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Run the calibration step alone (skies, glow fit, PSF, first offset)."""
        return await self._begin("calibrate", Trigger.CALIBRATE, overrides)

    async def calibrate_matrix(self, overrides: Mapping[str, Any] | None = None
                               ) -> dict[str, Any]:
        """Measure the command matrix (calibrating and centring first when needed)."""
        return await self._begin("calibrate_matrix", Trigger.CALIBRATE_MATRIX, overrides)

    async def _instruments_answer(self, what: str) -> None:
        """Ping both instruments now; refuse `what` at once when one does not answer.  A
        camera that answers but is still busy with the last abort (sent, not answered yet)
        is given the time the abort is given: a configure before it ends would be refused."""
        # a fresh round of pings says whether both answer now; one known down is given
        # a short ping only (it may just have come back): the refusal comes at once
        down = await self.health.unanswered(down_timeout_s=QUICK_PING_S)
        if down:
            raise EngineError("instrument", f"not {what}: {'; '.join(down)}")
        if self.camera_abort.pending:
            self._log.info("waiting_for_camera_abort", before=what)
            await self.camera_abort.wait(ABORT_CAMERA_TIMEOUT_S)

    async def _begin(self, kind: str, trigger: Trigger,
                     overrides: Mapping[str, Any] | None) -> dict[str, Any]:
        self._check(trigger)
        try:
            params = with_overrides(self.params, overrides or {}, self.settings.safety)
        except SettingsError as exc:
            raise EngineError("invalid_argument", str(exc)) from None
        await self._instruments_answer("started")
        self._check(trigger)   # the pings took a moment: another start may have won
        sequence_id = str(uuid.uuid4())
        self.manual_net_px = (0.0, 0.0)   # safety.max_manual_sum_px counts from each start
        self._run = phases.Run(
            camera=self.camera, telescope=self.telescope, params=params,
            safety=self.settings.safety, plate=self.plate, model=self.model,
            nominal_center_px=self.settings.plate.nominal_vortex_center_px,
            sequence_id=sequence_id, emit=self.emit, checkpoint=self._checkpoint,
            state=lambda: self.state.value, stopping=self._stopping,
            calibration=self.calibration if params.reuse_calibration else None,
            matrix=self.matrix)
        self.telescope.ledger = None   # the body opens this sequence's ledger
        self._kind = kind
        self._stop = False
        self._fault = None
        self._ending = None
        self._leave = False
        self._abort = None
        await self._emit_quietly(events.Event(events.SEQUENCE, {
            "event": "start", "sequence_id": sequence_id, "kind": kind,
            "params": flatten(params), "started_wall_utc": datetime.now(UTC).isoformat()}))
        await self._trigger(trigger, f"{kind} requested")
        self._launch(kind, resumed=False)
        return {"sequence_id": sequence_id, "kind": kind, "state": self.state.value}

    async def pause(self) -> dict[str, Any]:
        """Pause at the next frame boundary."""
        self._check(Trigger.PAUSE)
        self._previous = self.state
        await self._trigger(Trigger.PAUSE, "operator")
        return {"state": self.state.value}

    async def resume(self) -> dict[str, Any]:
        """Go on after a pause; after a fault, re-converge (optimisation) then science."""
        self._check(Trigger.RESUME)
        if self.state is State.FAULT:
            run = self._run
            if run is None or run.calibration is None or self._kind != "sequence":
                raise EngineError("no_calibration", (
                    "resume after this fault needs a sequence with a calibration; abort it "
                    "and start a new one"))
            ledger = self.telescope.ledger
            if ledger is not None and ledger.excursion is not None:
                exc = ledger.excursion
                raise EngineError("star_away", (
                    f"the star is still away from the vortex since the {exc.opened_by} "
                    f"(it could not be brought back): `qacits return` first, or abort"))
            await self._instruments_answer("resumed")
            await self._trigger(Trigger.RESUME, "operator, after a fault")
            self._fault = None
            self._stop = False
            self._ending = None
            self._launch(self._kind, resumed=True)
        else:
            await self._trigger(Trigger.RESUME, "operator")
            self._resume.set()
        return {"state": self.state.value}

    async def stop(self) -> dict[str, Any]:
        """Finish the current frame, then end the sequence cleanly."""
        self._check(Trigger.STOP)
        await self._trigger(Trigger.STOP, "operator")
        self._stop = True
        self._resume.set()
        if not self._running():
            await self._end("stopped", "operator")
        return {"state": self.state.value}

    async def abort(self, reason: str = "", *, operator: str = "", host: str = "",
                    leave: bool = False) -> dict[str, Any]:
        """End the sequence now: answered at once; the camera abort is sent and the task
        cancelled without waiting for either; nothing moves but the star's return."""
        self._check(Trigger.ABORT)
        reason = reason or "operator"
        info = {"operator": operator or "unknown", "host": host, "reason": reason,
                "leave": leave, "requested_utc": datetime.now(UTC).isoformat()}
        self._abort = info
        self._log.warning("abort", **info)
        await self._trigger(Trigger.ABORT, reason, extra={
            "operator": info["operator"], "host": host, "leave": leave})
        ledger = self.telescope.ledger
        away = ledger.excursion.as_dict(ledger.position_px) if (
            ledger is not None and ledger.excursion is not None) else None
        if self._running():
            self._leave = self._leave or leave
            if self._ending is None:   # not already winding down (a fault, SIGTERM)
                self._ending = ("aborted", reason, None)
                self.camera_abort.send()
                self._cancel_work()
            return {"state": self.state.value, "away": away,
                    "star": ("left where it is" if leave else
                             "returning" if away is not None else "not away")}
        await self._end("aborted", reason)
        return {"state": self.state.value, "away": away}

    async def offset(self, dx_px: float, dy_px: float) -> dict[str, Any]:
        """A manual telescope offset (detector px), allowed when no sequence is moving it."""
        if self.state not in (State.IDLE, State.PAUSED, State.FAULT):
            raise EngineError("busy", f"no manual offset while {self.state.value}: pause first")
        limit = self.settings.safety.max_offset_px
        if not (math.isfinite(dx_px) and math.isfinite(dy_px)):
            raise EngineError("invalid_argument", "offset must be finite")
        if max(abs(dx_px), abs(dy_px)) > limit:
            raise EngineError("offset_refused", (
                f"offset ({dx_px:+.2f}, {dy_px:+.2f}) px beyond safety.max_offset_px {limit:g}"
                "; `qacits return` takes the star back to the last converged position"))
        # a run of offsets, each within the limit, must not walk the star off either
        total = self.settings.safety.max_manual_sum_px
        nx, ny = self.manual_net_px[0] + dx_px, self.manual_net_px[1] + dy_px
        if max(abs(nx), abs(ny)) > total:
            raise EngineError("offset_refused", (
                f"the manual offsets since the sequence began would add up to ({nx:+.2f}, "
                f"{ny:+.2f}) px, beyond safety.max_manual_sum_px {total:g} (now "
                f"({self.manual_net_px[0]:+.2f}, {self.manual_net_px[1]:+.2f}) px; the next "
                "sequence starts the count afresh)"))
        try:
            result = await self.telescope.move(dx_px, dy_px, kind="manual", why="manual offset")
        except MoveRefused as exc:
            raise EngineError("busy", str(exc)) from None
        except InstrumentError as exc:
            raise EngineError("instrument", str(exc)) from exc
        self.manual_net_px = (nx, ny)
        data = {"why": "manual", "kind": "manual", "offset_px": [dx_px, dy_px],
                "position_px": list(result.position_px), "manual_net_px": [nx, ny],
                "sequence_id": self._run.sequence_id if self._run else None}
        await self._emit_quietly(events.Event(events.OFFSET, data))
        return data

    async def return_star(self) -> dict[str, Any]:
        """`qacits return`: the star back to the last sequence's converged position (or where
        it was before that sequence's first move), within safety.max_nod_px."""
        if self.state not in (State.IDLE, State.FAULT):
            raise EngineError("busy", (
                f"no return while {self.state.value}: a paused sequence would go on from "
                "wherever the star is; abort it (its nods are undone) or resume it"))
        ledger = self.telescope.ledger
        if ledger is None:
            raise EngineError("no_sequence", "no sequence has moved the telescope since the "
                                             "daemon started: there is nowhere to return to")
        restarted = ("the telescope restarted since sequence "
                     f"{ledger.sequence_id}: the positions it held are lost; point by hand")
        if ledger.restarted:
            raise EngineError("instrument", restarted)
        target, what = ledger.return_target()
        try:
            (dx, dy), result = await move_to(self.telescope, target,
                                             limit_px=self.settings.safety.max_nod_px,
                                             why=f"qacits return: to {what}",
                                             bound_s=self.settings.daemon.shutdown_s)
        except InstrumentRestarted:
            raise EngineError("instrument", restarted) from None
        except ReturnRefused as exc:
            raise EngineError("offset_refused", f"to {what}: {exc}") from None
        except (InstrumentError, TimeoutError) as exc:
            raise EngineError("instrument", f"{type(exc).__name__}: {exc}") from exc
        position = result.position_px if result is not None else target
        data = {"why": f"return to {what}", "kind": RETURN, "offset_px": [dx, dy],
                "target_px": list(target), "position_px": list(position),
                "target": what, "sequence_id": ledger.sequence_id}
        ledger.returned = {"outcome": "done", "by": "qacits return", **data}
        self._log.warning("star_returned", **data)
        await self._emit_quietly(events.Event(events.OFFSET, data))
        return data

    def get(self, key: str | None = None) -> dict[str, Any]:
        """The default parameters of the next sequence (one dotted key, or all)."""
        params = flatten(self.params)
        if key is None:
            return {"params": params}
        if key not in params:
            raise EngineError("invalid_argument", f"{key!r}: unknown parameter")
        return {"params": {key: params[key]}}

    def set(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """Change default parameters (dotted keys), validated; they apply from the next start."""
        try:
            self.params = with_overrides(self.params, values, self.settings.safety)
        except SettingsError as exc:
            raise EngineError("invalid_argument", str(exc)) from None
        new = flatten(self.params)
        return {"params": {k: new[k] for k in values},
                "applies": "from the next sequence" if self._running() else
                           "to the next sequence"}

    # ------------------------------------------------------------------ the sequence task
    def _stopping(self) -> bool:
        return (self._stop or self._ending is not None
                or self.state in (State.STOPPING, State.ABORTING))

    async def _checkpoint(self) -> None:
        """The frame boundary: stop and pause act here."""
        if self._ending is not None or self.state is State.ABORTING:
            self._cancel_work()   # the abort's cancellation may not have landed yet: meet it
            await asyncio.sleep(0)
        if self._stop:
            raise phases.StopRequested
        if self.state is State.PAUSING:
            self._resume.clear()
            await self._trigger(Trigger.PAUSED, "frame boundary reached")
            await self._resume.wait()
            if self._stop:
                raise phases.StopRequested

    def _launch(self, kind: str, *, resumed: bool) -> None:
        """The sequence's two tasks: the work, and the one that ends it however the work ends
        (a work cancelled before its first step has run included)."""
        work = asyncio.create_task(self._body(kind, resumed=resumed), name=f"qacitsd-{kind}")
        self._work = work
        self._task = asyncio.create_task(self._finish(work), name=f"qacitsd-{kind}-end")

    def _cancel_work(self) -> None:
        if self._work is not None and not self._work.done():
            self._work.cancel()

    async def _finish(self, work: asyncio.Task[None]) -> None:
        run = self._run
        assert run is not None
        bind(sequence_id=run.sequence_id, kind=self._kind)
        error: BaseException | None = None
        try:
            await work
        except asyncio.CancelledError as exc:
            if not work.cancelled():   # this task itself is being cancelled: go with it
                raise
            error = exc
        except Exception as exc:
            error = exc
        # a cause found outside the work (an abort, a lost instrument) is what ended it
        ending = self._ending or ending_of(error, stopping=self._stop, log=self._log)
        await self._wind_down(run, ending)

    async def _body(self, kind: str, *, resumed: bool) -> None:
        run = self._run
        assert run is not None
        bind(sequence_id=run.sequence_id, kind=kind)   # every log line of this task
        await self._open_ledger(run, resumed=resumed)
        if kind == "sequence":
            if not resumed:
                if run.calibration is None:
                    self.calibration = await phases.calibrate(run)
                await self._checkpoint()
                await self._trigger(Trigger.CALIBRATED, "calibration done")
            await phases.optimize(run)
            await self._checkpoint()
            await self._trigger(Trigger.CONVERGED, "optimisation converged")
            await phases.science(run)
        elif kind == "calibrate":
            self.calibration = await phases.calibrate(run)
        else:   # calibrate_matrix: the star must sit on a calibrated centre first
            if run.calibration is None:
                self.calibration = await phases.calibrate(run, measure_geometry=True)
            await phases.optimize(run)
            self.matrix = await phases.measure_matrix(run)
            self.matrix_fit = run.matrix_fit

    async def _open_ledger(self, run: phases.Run, *, resumed: bool) -> None:
        """Where the telescope is before the work (new or resumed); a telescope that
        restarted since it was last heard from says so once: noted, and the work goes on
        from where it is now (nothing of this run was built on the lost state)."""
        restarted = False
        try:
            here = await self.telescope.position()
        except InstrumentRestarted as exc:
            restarted = True
            here = exc.position_px or (0.0, 0.0)
            self._log.warning("telescope_restarted", position_px=list(here), error=str(exc))
            await self._emit_quietly(events.Event(events.OFFSET, {
                "why": "telescope restarted; accumulated offsets reset",
                "position_px": list(here)}))
        ledger = self.telescope.ledger
        if resumed and ledger is not None and ledger.sequence_id == run.sequence_id:
            if restarted:
                ledger.note_restart()
                ledger.boot_id = self.telescope.boot_id
            ledger.position_px = here
            return
        self.telescope.ledger = MoveLedger(run.sequence_id, start_px=here,
                                           boot_id=self.telescope.boot_id)

    def _note_converged(self, data: Mapping[str, Any]) -> None:
        """A frame whose valid estimate is inside the convergence threshold: the telescope's
        position now is where the star sat on the vortex (`qacits return` goes back there)."""
        run, ledger = self._run, self.telescope.ledger
        est = data.get("estimate")
        if (run is None or ledger is None or ledger.position_px is None
                or data.get("phase") not in ("optimizing", "science")
                or not isinstance(est, Mapping) or not est.get("valid")):
            return
        tt = est.get("tt_lod") or (math.nan, math.nan)
        if math.hypot(float(tt[0]), float(tt[1])) < run.params.optimization.threshold_lod:
            ledger.mark_converged(ledger.position_px)

    # ------------------------------------------------------------------ the wind-down
    async def _wind_down(self, run: phases.Run, ending: Ending) -> None:
        """However the sequence ended: the gate closed, the star brought back, then the state."""
        outcome, reason, fault = ending
        self._ending = ending
        try:
            if fault is not None:
                await self._declare_fault(*fault)
            await self._bring_back(outcome)
            if fault is not None and self.state is not State.ABORTING:
                if self._can(Trigger.FAULT):
                    await self._trigger(Trigger.FAULT, fault[1])
            else:
                await self._end(outcome, reason)
        finally:
            if self._ending is ending:   # not a next sequence's (started as this one ended)
                self._ending = None

    async def _declare_fault(self, code: str, reason: str) -> None:
        """Corrections have stopped (the task ends now); the operator is told."""
        self._log.error("fault", code=code, reason=reason)
        self._fault = {"code": code, "reason": reason, "state": self.state.value}
        await self._emit_quietly(events.Event(events.FAULT, {
            "sequence_id": self._run.sequence_id if self._run else None, **self._fault}))

    async def _bring_back(self, outcome: str) -> None:
        """The star back to where it was before the nods of an excursion left open."""
        down = self.health.state("telescope") == "down"
        result = await undo_excursion(
            self.telescope, outcome, leave=self._leave,
            unreachable=(self.health.instrument_dict("telescope").get("error") or "no answer")
            if down else None,
            limit_px=self.settings.safety.max_nod_px, bound_s=self.settings.daemon.shutdown_s)
        if result is None:
            return
        done = result["outcome"] == "done"
        (self._log.warning if done else self._log.error)(
            "star_returned" if done else "star_not_returned", **result)
        ledger = self.telescope.ledger
        await self._emit_quietly(events.Event(events.OFFSET, {
            "sequence_id": ledger.sequence_id if ledger else None, "kind": RETURN,
            "return": result, "why": result["why"], "offset_px": result.get("offset_px"),
            "position_px": result.get("position_px")}))

    async def _end(self, outcome: str, reason: str) -> None:
        run = self._run
        if outcome == "aborted" and self._fault is not None:
            outcome = "fault"
        end: dict[str, Any] | None = None
        if run is not None:   # built before the state changes: a new start may follow at once
            ledger = self.telescope.ledger
            end = {"event": "end", "sequence_id": run.sequence_id, "kind": self._kind,
                   "outcome": outcome, "reason": reason, "abort": self._abort,
                   "moves": ledger.as_dict() if ledger is not None else None,
                   "stats": {"frames": run.frame_number, "science_frames": run.science_done,
                             "fault": self._fault,
                             "psf_refresh_sky_s": run.psf_refresh_sky_s}}
        if self._can(Trigger.FINISHED):
            await self._trigger(Trigger.FINISHED, reason or outcome)
        if end is not None:
            end["final_state"] = State.IDLE.value
            self._last_outcome = end
            await self._emit_quietly(events.Event(events.SEQUENCE, end))

    # ------------------------------------------------------------------ instruments, status
    async def check_instruments(self) -> dict[str, dict[str, Any]]:
        """Ping both instruments now (a missing one is reported, not fatal)."""
        return await self.health.check()

    async def _health_changed(self, name: str, info: dict[str, Any]) -> None:
        await self._emit_quietly(events.Event(events.HEALTH, {
            "sequence_id": self._run.sequence_id if self._run and self._running() else None,
            **info}))
        if (name == "telescope" and info.get("restarted") and self._running()
                and self._ending is None):
            # its accumulated offsets are gone: nothing the sequence built on them holds
            self._fail_work("instrument_restarted", (
                f"the telescope ({info.get('endpoint')}) restarted during the sequence "
                f"(boot id now {info.get('boot_id')}): the offsets it held are lost"))

    def _fail_work(self, code: str, reason: str) -> None:
        """A fault found outside the work (the health pings): the work is cancelled now."""
        self._ending = ("fault", reason, (code, reason))
        self.camera_abort.send()
        self._cancel_work()

    async def _health_round(self) -> None:
        """After every round of pings: a sequence whose instrument is lost faults now."""
        if not self._running() or self._ending is not None:
            return
        lost = self.health.lost()
        if lost:
            self._fail_work("instrument_lost", "; ".join(why for _, why in lost))

    def status(self) -> dict[str, Any]:
        """Everything an observer or a late telemetry subscriber needs, at once."""
        run = self._run
        frame = None
        if run is not None:
            frame = {"number": run.frame_number, "in_phase": run.phase_index,
                     "of": run.phase_total}
        s = self.params.science if run is None else run.params.science
        ledger = self.telescope.ledger
        return {
            "state": self.state.value,
            "sequence_id": run.sequence_id if run else None,
            "kind": self._kind or None,
            "phase": (self._previous or self.state).value,
            "frame": frame,
            "science_frames": run.science_done if run else 0,
            "last_estimate": run.last_estimate if run else None,
            "last_correction": run.last_correction if run else None,
            "calibration": self.calibration.as_dict() if self.calibration else None,
            "command_matrix_px_per_lod": ([list(r) for r in self.matrix.px_per_lod]
                                          if self.matrix else None),
            "command_matrix_fit": self.matrix_fit,
            "fault": self._fault,
            "last_outcome": self._last_outcome,
            "data_dir": self.data_dir_source(),
            "instruments": self.health.as_dict(),
            "moves": ledger.as_dict() if ledger is not None else None,
            "transparency": run.transparency if run else None,
            "controller": {"name": (run.params if run else self.params).controller,
                           "gain_p": s.gain_p, "gain_i": s.gain_i,
                           "deadband_lod": s.deadband_lod},
            "version": self.version,
            "uptime_s": time.monotonic() - self._started_mono,
        }

    async def close(self) -> None:
        """SIGTERM: abort any running sequence (the exposure in flight, the task), let it wind
        down (the frame being written is finished, the star brought back) within
        daemon.shutdown_s.  A sequence left in fault is ended (its summary written)."""
        reason = "daemon shutting down (SIGTERM)"
        task = self._task
        if task is not None and not task.done():
            if self._ending is None:
                self._abort = {"operator": "qacitsd", "host": socket.gethostname(),
                               "reason": reason, "leave": False,
                               "requested_utc": datetime.now(UTC).isoformat()}
                if self.state is not State.ABORTING and self._can(Trigger.ABORT):
                    await self._trigger(Trigger.ABORT, reason,
                                        extra={"operator": "qacitsd", "host": self._abort["host"]})
                self._ending = ("aborted", reason, None)
                self.camera_abort.send()
                self._cancel_work()
            bound_s = self.settings.daemon.shutdown_s
            done, _ = await asyncio.wait([task], timeout=bound_s)
            if not done:
                self._log.error("shutdown_wind_down_timed_out", bound_s=bound_s,
                                state=self.state.value)
                task.cancel()
                await asyncio.wait([task], timeout=1.0)
        elif self.state is State.FAULT:
            await self.abort(reason, operator="qacitsd", host=socket.gethostname())
        # it was sent at once; its answer is only logged, so a dead camera costs little
        await self.camera_abort.wait(SHUTDOWN_CAMERA_WAIT_S)
