"""The daemon's sockets: the command ROUTER (the wire protocol) and the telemetry PUB."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import time
from collections.abc import Awaitable, Callable, Iterable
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
from instruments.zmq_curve import AllowList, KeyPair, curve_server
from instruments.zmq_guard import ConnectionGuard, FdBudget
from instruments.zmq_server import Command, CommandError, RequestServer, ServerRequest
from qacitsd import events
from qacitsd.core.lock import (
    Caller,
    ControlLock,
    Grant,
    IdentityError,
    LockedError,
    caller,
    identity,
)
from qacitsd.runtime.logs import flush_suppressed, get_logger
from qacitsd.runtime.validation import problems
from qacitsd.sequence import Engine, EngineError
from qacitsd.settings import Float

TELEMETRY_HWM = 1000
REBIND_PAUSE_S = 0.01   # between tries of the telemetry bind after a revocation
# error codes of this server beyond the wire's and the engine's (docs/protocol.md)
LOCKED = "locked"
FORBIDDEN = "forbidden"
UNIDENTIFIED = "<unidentified>"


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
                 lock_lease_s: float = 600.0, curve: KeyPair | None = None,
                 allow: AllowList | None = None, operators: Iterable[str] = (),
                 fd_budget: FdBudget | None = None) -> None:
        self.engine = engine
        self.lock = ControlLock(lease_s=lock_lease_s)
        self.curve = curve
        # CURVE's allow-list: every request's key is checked against it again (a key removed
        # from the directory is refused from its next request), and a revocation drops the
        # telemetry subscribers so that they handshake again
        self.allow = allow
        self.operators = frozenset(operators)   # who may `unlock --force` (identities)
        self.fd_budget = fd_budget
        self._pub_guard: ConnectionGuard | None = None
        self._known_keys: frozenset[str] = frozenset()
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
    def _caller(self, req: ServerRequest) -> Caller:
        """Who sent `req`: its CURVE key's name, else its token's identity (invalid_argument
        for a token that breaks the identity pattern)."""
        try:
            return caller(req.token, req.user_id)
        except IdentityError as exc:
            self._log.warning("identity_refused", command=req.command, request_id=req.id,
                              reason=str(exc), rate_limit=True)
            raise CommandError(INVALID_ARGUMENT, str(exc)) from None

    def _name(self, req: ServerRequest) -> str:
        """The caller's name for a log line or a reason, even when it is not a valid one."""
        try:
            return caller(req.token, req.user_id).name
        except IdentityError:
            return UNIDENTIFIED

    def _control(self, req: ServerRequest) -> tuple[Caller, Grant]:
        """A control command: the caller takes (or renews) the lock, or is refused.  The grant
        goes back (`_undo`) when the command then fails: only success holds the lock."""
        who = self._caller(req)
        try:
            grant = self.lock.acquire(who, time.monotonic())
        except LockedError as exc:
            self._log.warning("control_refused", command=req.command, request_id=req.id,
                              client=who.name, holder=exc.holder, rate_limit=True)
            raise CommandError(LOCKED, str(exc)) from None
        self._log.info("command", command=req.command, request_id=req.id, client=who.name,
                       authenticated=who.authenticated, rate_limit="command")
        return who, grant

    async def _locked_call(self, req: ServerRequest,
                           call: Callable[[Caller], Awaitable[dict[str, Any]]]
                           ) -> dict[str, Any]:
        """Run a control command under the lock; a failure gives the lock back as it was."""
        who, grant = self._control(req)
        try:
            return await call(who)
        except BaseException:
            self.lock.rollback(grant)
            raise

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

            async def run(_who: Caller) -> dict[str, Any]:
                return _sync_call(lambda: e.set(values))
            return await self._locked_call(req, run)

        async def begin(req: ServerRequest, what: Callable[[dict[str, Any]],
                                                           Awaitable[dict[str, Any]]]
                        ) -> dict[str, Any]:
            params = _parse(ParamsArgs, req).params

            async def run(who: Caller) -> dict[str, Any]:
                result = await _engine_call(what(params))
                self.lock.sequence_started(who, time.monotonic())
                return result
            return await self._locked_call(req, run)

        async def start(req: ServerRequest) -> dict[str, Any]:
            return await begin(req, e.start)

        async def calibrate(req: ServerRequest) -> dict[str, Any]:
            return await begin(req, e.calibrate)

        async def calibrate_matrix(req: ServerRequest) -> dict[str, Any]:
            return await begin(req, e.calibrate_matrix)

        async def pause(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            return await self._locked_call(req, lambda _who: _engine_call(e.pause()))

        async def resume(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)

            async def run(who: Caller) -> dict[str, Any]:
                result = await _engine_call(e.resume())
                if e.state.value == "optimizing":   # resumed after a fault: a sequence again
                    self.lock.sequence_started(who, time.monotonic())
                return result
            return await self._locked_call(req, run)

        async def stop(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            return await self._locked_call(req, lambda _who: _engine_call(e.stop()))

        async def abort(req: ServerRequest) -> dict[str, Any]:
            a = _parse(AbortArgs, req)
            # always accepted, whoever holds control: it only ever stops things (answered at
            # once: the engine waits for neither the camera nor the telescope)
            name = self._name(req)
            holder = self.lock.holder(time.monotonic())
            self._log.warning("abort_requested", request_id=req.id, client=name,
                              holder=holder.name if holder else None, reason=a.reason,
                              leave=a.leave, rate_limit=True)
            # the operator is who the key (or token) says; the host only the token can tell
            operator = name.partition("@")[0]
            host = identity(req.token).partition("@")[2].partition("/")[0]
            return await _engine_call(e.abort(a.reason or f"aborted by {name}",
                                              operator=operator, host=host, leave=a.leave))

        async def return_(req: ServerRequest) -> dict[str, Any]:
            _parse(NoArgs, req)
            return await self._locked_call(req, lambda _who: _engine_call(e.return_star()))

        async def offset(req: ServerRequest) -> dict[str, Any]:
            a = _parse(OffsetArgs, req)

            return await self._locked_call(
                req, lambda _who: _engine_call(e.offset(a.dx_px, a.dy_px)))

        async def unlock(req: ServerRequest) -> dict[str, Any]:
            force = _parse(UnlockArgs, req).force
            who = self._caller(req)
            now = time.monotonic()
            holder = self.lock.holder(now)
            if holder is None or holder.principal == who.principal:
                previous = self.lock.release()
                self._log.info("unlock", request_id=req.id, client=who.name,
                               previous=previous.name if previous else None)
                return {"released": previous.name if previous else None, "holder": None}
            if not force:
                raise CommandError(LOCKED, f"locked by {holder.name}; an operator's unlock "
                                           "--force takes control from them (it is logged)")
            if who.name not in self.operators:
                self._log.warning("unlock_force_refused", request_id=req.id, client=who.name,
                                  holder=holder.name, rate_limit=True)
                raise CommandError(FORBIDDEN, (
                    f"locked by {holder.name}; unlock --force is for the operators listed in "
                    f"[auth] operators, and {who.name} is not one (abort is always accepted, "
                    "and the lock ends with its holder's sequence or lease)"))
            previous = self.lock.hand_over(who, now)
            self._log.warning("lock_forced", request_id=req.id, operator=who.name,
                              operator_authenticated=who.authenticated,
                              previous=previous.name if previous else None,
                              previous_authenticated=(previous.authenticated if previous
                                                      else None),
                              sequence=self.lock.sequence_running)
            return {"released": previous.name if previous else None, "holder": who.name}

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
        authorize = self.allow.is_allowed if self.allow is not None else None
        self.requests = RequestServer(router, self.handlers(), name="qacitsd",
                                      max_message_bytes=self.max_message_bytes,
                                      authorize=authorize, fd_budget=self.fd_budget)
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
        if self.pub is not None and self._pub_guard is None:
            try:
                self._pub_guard = ConnectionGuard(self.pub, name="telemetry",
                                                  budget=self.fd_budget, log=self._log)
                self._pub_guard.start()
            except (zmq.ZMQError, OSError) as exc:
                self._log.error("connection_guard_failed", socket="telemetry", error=str(exc))
        if self.allow is not None:
            self._known_keys = frozenset(self.allow.allowed_keys().values())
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
        if self._pub_guard is not None:
            self._pub_guard.close()
            self._pub_guard = None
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
            flush_suppressed()   # the counts of rate-limited log lines, once their window ends
            await self._check_revoked()
            await asyncio.sleep(self.heartbeat_s)

    async def _check_revoked(self) -> None:
        """A key gone from the allow-list: its telemetry subscription ends (the socket is bound
        again, so every subscriber handshakes afresh and only allowed keys come back), and the
        lock it held is released.  Its command requests are refused by `authorize` already."""
        if self.allow is None:
            return
        keys = frozenset(self.allow.allowed_keys().values())
        revoked, self._known_keys = self._known_keys - keys, keys
        if not revoked:
            return
        holder = self.lock.holder(time.monotonic())
        if holder is not None and holder.authenticated and holder.name in revoked:
            self.lock.release()
            self._log.warning("lock_released_revoked", client=holder.name)
        if self.pub is not None:
            await self._rebind_telemetry()
        self._log.warning("curve_sessions_dropped", clients=sorted(revoked))

    async def _rebind_telemetry(self) -> None:
        """Unbind the PUB (its sessions end) and bind it again at the same address; libzmq
        closes the old listener in its own thread, so the bind is tried until the address is
        free (it never stays unbound: the heartbeat depends on it)."""
        assert self.pub is not None
        where = self.bound_telemetry
        with contextlib.suppress(zmq.ZMQError):
            self.pub.unbind(where)
        for attempt in itertools.count():
            try:
                self.pub.bind(where)
                return
            except zmq.ZMQError as exc:
                if attempt % 100 == 99:
                    self._log.error("telemetry_rebind_failed", endpoint=where, error=str(exc),
                                    attempts=attempt + 1, rate_limit=True)
                await asyncio.sleep(REBIND_PAUSE_S)
