"""The daemon's sockets: the command ROUTER (the wire protocol) and the telemetry PUB."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import zmq
import zmq.asyncio
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictStr,
    ValidationError,
)

from instruments.wire import INVALID_ARGUMENT, configure_socket, encode_event, send_parts
from instruments.zmq_curve import KeyPair, curve_server
from instruments.zmq_server import Command, CommandError, RequestServer, ServerRequest
from qacitsd import events
from qacitsd.core.lock import ControlLock, LockedError, identity
from qacitsd.runtime.logs import get_logger
from qacitsd.runtime.validation import problems
from qacitsd.sequence import Engine, EngineError
from qacitsd.settings import Float

TELEMETRY_HWM = 1000


# --------------------------------------------------------------------------------------------
# Arguments of each command: strict, unknown keys refused


class _Args(BaseModel):
    model_config = ConfigDict(extra="forbid")


class NoArgs(_Args):
    """Commands without arguments."""


class ParamsArgs(_Args):
    """start, calibrate, calibrate_matrix: per-sequence overrides as dotted keys."""

    params: dict[StrictStr, Any] = Field(default_factory=dict, max_length=64)


class SetArgs(_Args):
    """set: default parameters (dotted keys) for the next sequences."""

    params: dict[StrictStr, Any] = Field(min_length=1, max_length=64)


class GetArgs(_Args):
    """get: one dotted key, or all."""

    key: StrictStr | None = Field(None, max_length=128)


class AbortArgs(_Args):
    """abort: why (logged, published, in summary.json); `leave`: the star stays where it is."""

    reason: StrictStr = Field("", max_length=events.MAX_REASON_CHARS)
    leave: StrictBool = False


class UnlockArgs(_Args):
    """unlock: free the control lock; `force` to take it from another observer."""

    force: StrictBool = False


class OffsetArgs(_Args):
    """offset: a manual relative telescope offset (detector px)."""

    dx_px: Float   # strict and finite: NaN is refused before the lock is looked at
    dy_px: Float


A = TypeVar("A", bound=_Args)


def _parse(model: type[A], req: ServerRequest) -> A:
    try:
        return model.model_validate(req.args)
    except ValidationError as exc:
        raise CommandError(INVALID_ARGUMENT, "; ".join(problems(exc, model))) from None


async def _engine_call(coro: Awaitable[dict[str, Any]]) -> dict[str, Any]:
    try:
        return await coro
    except EngineError as exc:
        raise CommandError(exc.code, exc.message) from None


def _sync_call(fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    try:
        return fn()
    except EngineError as exc:
        raise CommandError(exc.code, exc.message) from None


# --------------------------------------------------------------------------------------------
# The server


class DaemonServer:
    """Command ROUTER + telemetry PUB around one Engine; an event subscriber itself."""

    def __init__(self, engine: Engine, *, command_endpoint: str, telemetry_endpoint: str,
                 heartbeat_s: float = 1.0, context: zmq.asyncio.Context | None = None,
                 max_message_bytes: int = 1 << 20, hwm: int = 100,
                 lock_lease_s: float = 600.0, curve: KeyPair | None = None) -> None:
        self.engine = engine
        self.lock = ControlLock(lease_s=lock_lease_s)
        self.curve = curve
        self.command_endpoint = command_endpoint
        self.telemetry_endpoint = telemetry_endpoint
        self.heartbeat_s = heartbeat_s
        self.context = context or zmq.asyncio.Context.instance()
        self.max_message_bytes = max_message_bytes
        self.hwm = hwm
        self.requests: RequestServer | None = None
        self.pub: zmq.Socket[Any] | None = None
        self.pid = os.getpid()
        self.dropped_events = 0
        self._seq = 0
        self._tasks: list[asyncio.Task[Any]] = []
        self._log = get_logger("qacitsd.server")

    # ------------------------------------------------------------------ handlers
    def _control(self, req: ServerRequest) -> None:
        """A control command: the caller takes (or renews) the lock, or is refused."""
        try:
            self.lock.acquire(req.token, time.monotonic())
        except LockedError as exc:
            self._log.warning("control_refused", command=req.command, request_id=req.id,
                              client=identity(req.token), holder=exc.holder)
            raise CommandError("locked", str(exc)) from None
        self._log.info("command", command=req.command, request_id=req.id,
                       client=identity(req.token))

    def handlers(self) -> dict[str, Command]:
        """The command table."""
        e = self.engine

        async def ping(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            return {"server": "qacitsd", "version": e.version, "pid": self.pid,
                    "state": e.state.value}

        async def status(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            return {**e.status(), "telemetry": self.bound_telemetry,
                    "lock": self.lock.as_dict(time.monotonic())}

        async def get(req: ServerRequest) -> dict[str, Any]:
            key = _parse(GetArgs, req).key
            return _sync_call(lambda: e.get(key))

        async def set_(req: ServerRequest) -> dict[str, Any]:
            values = _parse(SetArgs, req).params
            self._control(req)
            return _sync_call(lambda: e.set(values))

        async def begin(req: ServerRequest, what: Callable[[dict[str, Any]],
                                                           Awaitable[dict[str, Any]]]
                        ) -> dict[str, Any]:
            params = _parse(ParamsArgs, req).params
            self._control(req)
            result = await _engine_call(what(params))
            self.lock.sequence_started(req.token or "", time.monotonic())
            return result

        async def start(req: ServerRequest) -> dict[str, Any]:
            return await begin(req, e.start)

        async def calibrate(req: ServerRequest) -> dict[str, Any]:
            return await begin(req, e.calibrate)

        async def calibrate_matrix(req: ServerRequest) -> dict[str, Any]:
            return await begin(req, e.calibrate_matrix)

        async def pause(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            self._control(req)
            return await _engine_call(e.pause())

        async def resume(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            self._control(req)
            result = await _engine_call(e.resume())
            if e.state.value == "optimizing":   # resumed after a fault: a sequence again
                self.lock.sequence_started(req.token or "", time.monotonic())
            return result

        async def stop(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            self._control(req)
            return await _engine_call(e.stop())

        async def abort(req: ServerRequest) -> dict[str, Any]:
            a = _parse(AbortArgs, req)
            who = identity(req.token)
            # always accepted, whoever holds control: it only ever stops things (answered at
            # once: the engine waits for neither the camera nor the telescope)
            self._log.warning("abort_requested", request_id=req.id, client=who,
                              holder=identity(self.lock.holder(time.monotonic())),
                              reason=a.reason, leave=a.leave)
            operator, _, host = who.partition("@")
            return await _engine_call(e.abort(a.reason or f"aborted by {who}",
                                              operator=operator, host=host, leave=a.leave))

        async def return_(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            self._control(req)
            return await _engine_call(e.return_star())

        async def offset(req: ServerRequest) -> dict[str, Any]:
            a = _parse(OffsetArgs, req)
            self._control(req)
            return await _engine_call(e.offset(a.dx_px, a.dy_px))

        async def unlock(req: ServerRequest) -> dict[str, Any]:
            force = _parse(UnlockArgs, req).force
            now = time.monotonic()
            holder = self.lock.holder(now)
            if holder not in (None, req.token) and not force:
                raise CommandError("locked", f"locked by {identity(holder)}; unlock --force "
                                             "takes control from them (it is logged)")
            previous = self.lock.release()
            self._log.warning("unlock", request_id=req.id, client=identity(req.token),
                              previous=identity(previous) if previous else None, force=force)
            return {"released": identity(previous) if previous else None}

        return {
            "ping": Command(ping, immediate=True),
            "status": Command(status, immediate=True),
            "get": Command(get, immediate=True),
            "set": Command(set_),
            "start": Command(start),
            "calibrate": Command(calibrate),
            "calibrate_matrix": Command(calibrate_matrix),
            "pause": Command(pause),
            "resume": Command(resume),
            "stop": Command(stop),
            "abort": Command(abort),
            "offset": Command(offset),
            "return": Command(return_),
            "unlock": Command(unlock),
        }

    # ------------------------------------------------------------------ sockets
    def _socket(self, kind: int, endpoint: str, what: str, hwm: int) -> zmq.Socket[Any]:
        sock: zmq.Socket[Any] = zmq.Socket(self.context, kind)
        configure_socket(sock, max_message_bytes=self.max_message_bytes, hwm=hwm)
        if self.curve is not None:   # before the bind: no peer ever sees it in the clear
            curve_server(sock, self.curve)
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            sock.close(0)
            raise OSError(f"qacitsd {what}: cannot bind {endpoint}: {exc}") from exc
        return sock

    def bind(self) -> None:
        """Bind both sockets (OSError naming the endpoint if one is taken)."""
        router = self._socket(zmq.ROUTER, self.command_endpoint, "commands", self.hwm)
        self.requests = RequestServer(router, self.handlers(), name="qacitsd",
                                      max_message_bytes=self.max_message_bytes)
        try:
            self.pub = self._socket(zmq.PUB, self.telemetry_endpoint, "telemetry",
                                    TELEMETRY_HWM)
        except OSError:
            router.close(0)
            raise

    @property
    def bound_command(self) -> str:
        """The command endpoint as bound (real port number)."""
        return self.requests.endpoint if self.requests else ""

    @property
    def bound_telemetry(self) -> str:
        """The telemetry endpoint as bound (real port number)."""
        return self.pub.getsockopt_string(zmq.LAST_ENDPOINT) if self.pub else ""

    async def serve(self) -> None:
        """Serve commands and the heartbeat until cancelled."""
        assert self.requests is not None
        self._tasks = [asyncio.create_task(self.requests.serve(), name="qacitsd-commands"),
                       asyncio.create_task(self._heartbeat(), name="qacitsd-heartbeat")]
        try:
            await asyncio.gather(*self._tasks)
        finally:
            for t in self._tasks:
                t.cancel()

    async def close(self) -> None:
        """Close both sockets."""
        for t in self._tasks:
            t.cancel()
        if self.requests is not None:
            await self.requests.close()
        if self.pub is not None:
            self.pub.close(0)
            self.pub = None

    # ------------------------------------------------------------------ telemetry
    async def handle(self, event: events.Event) -> None:
        """Publish an event as telemetry (the frame's pixels stay with the archive)."""
        if event.topic == events.SEQUENCE and event.data.get("event") == "end":
            self.lock.sequence_ended(time.monotonic())
        self.publish(event.topic, event.data)

    def publish(self, topic: str, data: Any) -> None:
        """Send one telemetry message now; a slow subscriber loses messages, never blocks us."""
        if self.pub is None:
            return
        self._seq += 1
        name = f"{events.TELEMETRY_PREFIX}{topic}."
        try:
            send_parts(self.pub, encode_event(name, dict(data), seq=self._seq))
        except zmq.Again:
            self.dropped_events += 1
        except (zmq.ZMQError, ValueError, TypeError) as exc:
            self._log.warning("publish_failed", topic=topic, error=str(exc))

    async def _heartbeat(self) -> None:
        while True:
            self.publish(events.HEARTBEAT, {"state": self.engine.state.value,
                                            "t_wall_s": time.time(), "pid": self.pid,
                                            "instruments": self.engine.health.brief()})
            await asyncio.sleep(self.heartbeat_s)
