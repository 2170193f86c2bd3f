"""Instrument health that is never wrong: pings idle and running, each last answer and its age.

`HealthMonitor` pings every instrument every `interval_s` (each ping bounded by `timeout_s`),
whatever the daemon is doing, and also counts every other call that an instrument answered.
An instrument is `ok` only while its latest answer is recent and its latest ping answered;
otherwise it is `down` (or `unknown` before anything was tried).  `WatchedCamera` is the
camera as the sequence uses it: it times each exposure against its expected duration (so an
overdue one is reported) and refuses a new exposure once the sequence winds down.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Protocol

import numpy as np

from instruments.camera import Camera, CameraLimits, CameraSettings
from instruments.errors import InstrumentRestarted
from instruments.frame import Frame
from qacitsd.runtime.logs import get_logger

OK, DOWN, UNKNOWN = "ok", "down", "unknown"


class _Pingable(Protocol):
    async def ping(self) -> dict[str, Any]: ...


@dataclass
class InstrumentHealth:
    """What is known of one instrument: its last answer, its last failure, its boot id."""

    name: str
    endpoint: str
    last_answer_mono: float | None = None
    last_answer_utc: str | None = None
    last_ping_ok: bool | None = None        # None: never pinged
    failing_since_mono: float | None = None  # the first failure since the last answer
    error: str = ""
    boot_id: str | None = None
    boot_changes: int = 0
    rtt_s: float | None = None

    def silent_s(self, now: float) -> float | None:
        """Seconds since it last answered (since it began failing if it never did)."""
        if self.last_answer_mono is not None:
            return now - self.last_answer_mono
        if self.failing_since_mono is not None:
            return now - self.failing_since_mono
        return None

    def state(self, now: float, fresh_s: float) -> str:
        """ok (answered within fresh_s, latest ping answered), down, or unknown."""
        if self.last_ping_ok is None and self.last_answer_mono is None:
            return UNKNOWN
        if self.last_ping_ok is False:
            return DOWN
        age = self.silent_s(now)
        return OK if age is not None and age <= fresh_s else DOWN


@dataclass
class Exposure:
    """The exposure in flight: when it began (monotonic) and how long it should take."""

    started_mono: float
    expected_s: float | None


ChangeHook = Callable[[str, dict[str, Any]], Awaitable[None]]


class HealthMonitor:
    """Pings the instruments, keeps what they answered, says which are down or lost."""

    def __init__(self, instruments: Mapping[str, _Pingable], *, interval_s: float = 2.0,
                 timeout_s: float = 3.0, margin_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.instruments = dict(instruments)
        self.interval_s = interval_s
        self.timeout_s = timeout_s
        self.margin_s = margin_s
        self.clock = clock
        self.records = {name: InstrumentHealth(name, str(getattr(inst, "endpoint",
                                                                  "in-process")))
                        for name, inst in self.instruments.items()}
        self.exposure: Exposure | None = None
        self.on_change: list[ChangeHook] = []     # state or boot-id changes
        self.on_round: list[Callable[[], Awaitable[None]]] = []   # after every round
        self.rounds = 0
        self._states = {name: UNKNOWN for name in self.instruments}
        self._reported_boots = {name: 0 for name in self.instruments}
        self._log = get_logger("qacitsd.health")

    @property
    def fresh_s(self) -> float:
        """How old the latest answer may be for an instrument to be `ok`: one ping period
        and its timeout, so the pinger's own cadence never reads as a failure."""
        return self.interval_s + self.timeout_s

    # ------------------------------------------------------------------ what was heard
    def answered(self, name: str) -> None:
        """An instrument answered a call (any call: an exposure, a move, a ping)."""
        rec = self.records.get(name)
        if rec is None:
            return
        rec.last_answer_mono = self.clock()
        rec.last_answer_utc = datetime.now(UTC).isoformat(timespec="milliseconds")
        rec.failing_since_mono = None

    async def _ping_one(self, name: str, timeout_s: float) -> None:
        rec = self.records[name]
        t0 = self.clock()
        try:
            answer = await asyncio.wait_for(self.instruments[name].ping(), timeout_s)
        except InstrumentRestarted as exc:
            # it answered, with a new boot id: alive, and what it held before is lost
            self._ok(rec, t0, exc.new_boot_id, restarted=True)
            rec.error = f"restarted (boot id {exc.old_boot_id} -> {exc.new_boot_id})"
        except TimeoutError:
            self._failed(rec, t0, f"no answer to ping within {timeout_s:g} s")
        except Exception as exc:   # the instrument's own error reply, or a transport error
            self._failed(rec, t0, f"{type(exc).__name__}: {exc}")
        else:
            boot = answer.get("boot_id") if isinstance(answer, dict) else None
            self._ok(rec, t0, boot if isinstance(boot, str) else None)
            rec.error = ""

    def _ok(self, rec: InstrumentHealth, t0: float, boot_id: str | None, *,
            restarted: bool = False) -> None:
        self.answered(rec.name)
        rec.last_ping_ok = True
        rec.rtt_s = self.clock() - t0
        # a restart is a new boot id, counted once: two pings at once may both see it (one
        # as the driver's InstrumentRestarted, the other as a plain answer), in either order
        if boot_id is not None and boot_id != rec.boot_id:
            if rec.boot_id is not None or restarted:
                rec.boot_changes += 1
            rec.boot_id = boot_id

    def _failed(self, rec: InstrumentHealth, t0: float, error: str) -> None:
        rec.last_ping_ok = False
        rec.error = error
        if rec.failing_since_mono is None:
            rec.failing_since_mono = t0

    async def check(self, *, down_timeout_s: float | None = None) -> dict[str, dict[str, Any]]:
        """One round now: every instrument pinged at once; the status of each.

        `down_timeout_s` bounds the pings of instruments known down (a caller that must answer
        at once: a live one answers in milliseconds, a dead one costs no more than this).
        """
        now = self.clock()
        bounds = {n: (min(self.timeout_s, down_timeout_s)
                      if down_timeout_s is not None and r.state(now, self.fresh_s) == DOWN
                      else self.timeout_s) for n, r in self.records.items()}
        await asyncio.gather(*(self._ping_one(n, bounds[n]) for n in self.instruments))
        self.rounds += 1
        now = self.clock()
        for name, rec in self.records.items():
            # what was reported is kept per instrument, not per round: two rounds at once
            # (the pinger's and a start's) report a change once
            state = rec.state(now, self.fresh_s)
            changed_boot = rec.boot_changes != self._reported_boots[name]
            if state != self._states[name] or changed_boot:
                before, self._states[name] = self._states[name], state
                self._reported_boots[name] = rec.boot_changes
                info = {"instrument": name, "state": state, "previous": before,
                        "restarted": changed_boot, **self.instrument_dict(name, now)}
                log = (self._log.error if state == DOWN else
                       self._log.warning if changed_boot else self._log.info)
                log("instrument_health", **info)
                for hook in self.on_change:
                    await hook(name, info)
        for round_hook in self.on_round:
            await round_hook()
        return self.as_dict()

    async def unanswered(self, *, down_timeout_s: float) -> list[str]:
        """A round now (those known down pinged briefly): what does not answer, and why."""
        health = await self.check(down_timeout_s=down_timeout_s)
        return [f"{name} ({h['endpoint']}) does not answer: {h.get('error') or 'no answer'}"
                + (f" (for {h['down_for_s']:.0f} s)" if h.get("down_for_s") else "")
                for name, h in health.items() if not h["ok"]]

    async def run(self) -> None:
        """Ping forever, every interval_s (a round that took longer starts the next at once)."""
        while True:
            t0 = self.clock()
            await self.check()
            await asyncio.sleep(max(0.0, self.interval_s - (self.clock() - t0)))

    # ------------------------------------------------------------------ what it means
    def state(self, name: str) -> str:
        """ok, down or unknown, now."""
        return self.records[name].state(self.clock(), self.fresh_s)

    def lost(self) -> list[tuple[str, str]]:
        """Instruments that have not answered for longer than the margin: (name, why)."""
        now = self.clock()
        out = []
        for name, rec in self.records.items():
            silent = rec.silent_s(now)
            if rec.last_ping_ok is False and silent is not None and silent > self.margin_s:
                out.append((name, f"{name} ({rec.endpoint}) lost: no answer for {silent:.1f} s "
                                  f"(more than daemon.instrument_margin_s {self.margin_s:g}); "
                                  f"{rec.error}"))
        return out

    def exposure_started(self, expected_s: float | None) -> None:
        """An exposure began; `expected_s` is how long the camera said it would take."""
        self.exposure = Exposure(self.clock(), expected_s)

    def exposure_ended(self) -> None:
        """The exposure in flight ended (read out, failed or aborted)."""
        self.exposure = None

    def exposure_dict(self, now: float | None = None) -> dict[str, Any] | None:
        """The exposure in flight: elapsed, expected, and how overdue once beyond the margin."""
        exp = self.exposure
        if exp is None:
            return None
        now = self.clock() if now is None else now
        elapsed = now - exp.started_mono
        overdue = None
        if exp.expected_s is not None and elapsed > exp.expected_s + self.margin_s:
            overdue = elapsed - exp.expected_s
        return {"elapsed_s": elapsed, "expected_s": exp.expected_s, "overdue_s": overdue}

    def instrument_dict(self, name: str, now: float | None = None) -> dict[str, Any]:
        """JSON-ready health of one instrument."""
        now = self.clock() if now is None else now
        rec = self.records[name]
        state = rec.state(now, self.fresh_s)
        silent = rec.silent_s(now)
        out: dict[str, Any] = {
            "state": state, "ok": state == OK, "endpoint": rec.endpoint,
            "last_answer_utc": rec.last_answer_utc,
            "last_answer_age_s": (now - rec.last_answer_mono
                                  if rec.last_answer_mono is not None else None),
            "down_for_s": silent if state == DOWN else None,
            "error": rec.error or None, "boot_id": rec.boot_id,
            "restarts": rec.boot_changes,
            "rtt_ms": None if rec.rtt_s is None else rec.rtt_s * 1e3,
        }
        if name == "camera":
            out["exposure"] = self.exposure_dict(now)
        return out

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """Every instrument's health (status)."""
        now = self.clock()
        return {name: self.instrument_dict(name, now) for name in self.records}

    def brief(self) -> dict[str, Any]:
        """What the heartbeat carries: each state and the age of its last answer."""
        now = self.clock()
        out: dict[str, Any] = {}
        for name, rec in self.records.items():
            age = None if rec.last_answer_mono is None else round(now - rec.last_answer_mono, 2)
            out[name] = {"state": rec.state(now, self.fresh_s), "age_s": age}
        exp = self.exposure_dict(now)
        if exp is not None and exp["overdue_s"] is not None:
            out["camera"]["exposure_overdue_s"] = round(exp["overdue_s"], 1)
        return out


class ExposureRefused(Exception):  # noqa: N818 - what the gate says, not a camera error
    """No new exposure: the sequence is winding down."""


class WatchedCamera(Camera):
    """The camera as the sequence uses it: exposures timed for health, gated when winding down."""

    def __init__(self, inner: Camera, health: HealthMonitor, *,
                 gate: Callable[[], str | None] | None = None) -> None:
        self.inner = inner
        self.name = inner.name
        self.health = health
        self.gate = gate or (lambda: None)
        self._expected_s: float | None = None

    @property
    def endpoint(self) -> str:
        """Where the camera is (for messages)."""
        return str(getattr(self.inner, "endpoint", "in-process"))

    async def configure(self, itime_s: float, coadds: int, subarray: int, sampmode: int,
                        subarray_center: tuple[float, float] | None = None) -> CameraSettings:
        """Set the camera; remember how long a frame at these settings takes."""
        settings = await self.inner.configure(itime_s, coadds, subarray, sampmode,
                                              subarray_center=subarray_center)
        self.health.answered("camera")
        duration = settings.duration_s
        self._expected_s = (duration if duration is not None and math.isfinite(duration)
                            else float(itime_s) * int(coadds))
        return settings

    async def expose(self) -> Frame:
        """One exposure (refused once the sequence winds down), timed against its duration."""
        refusal = self.gate()
        if refusal is not None:
            raise ExposureRefused(refusal)
        self.health.exposure_started(self._expected_s)
        try:
            frame = await self.inner.expose()
        finally:
            self.health.exposure_ended()
        self.health.answered("camera")
        return frame

    async def abort(self) -> None:
        """Abort the exposure in flight."""
        await self.inner.abort()

    async def limits(self) -> CameraLimits:
        """What the camera can take."""
        limits = await self.inner.limits()
        self.health.answered("camera")
        return limits

    async def bad_pixels(self) -> np.ndarray:
        """The full-frame bad-pixel mask."""
        return await self.inner.bad_pixels()

    async def ping(self) -> dict[str, Any]:
        """The camera's ping."""
        return await self.inner.ping()

    async def close(self) -> None:
        """Close the driver."""
        await self.inner.close()
