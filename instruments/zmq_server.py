"""The request server (ROUTER): handler table, acks, boot id, and a bounded request memory."""

from __future__ import annotations

import asyncio
import contextvars
import math
import types
from collections import Counter, OrderedDict
from collections.abc import Awaitable, Callable, Coroutine, Generator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq
from pydantic import ValidationError

from instruments.errors import ProtocolError
from instruments.wire import (
    ABORTED,
    BAD_MESSAGE,
    DEFAULT_HWM,
    DEFAULT_ID_MEMORY,
    DEFAULT_MAX_HEADER_BYTES,
    DEFAULT_MAX_MESSAGE_BYTES,
    DEFAULT_MEMORY_BYTES,
    DEFAULT_REQUEST_MEMORY,
    ID_CONFLICT,
    INTERNAL,
    INVALID_ARGUMENT,
    PROTOCOL_VERSION,
    TAG,
    TOO_LARGE,
    UNKNOWN_COMMAND,
    Part,
    RequestHeader,
    configure_socket,
    decode_payload,
    encode_ack,
    encode_error,
    encode_reply,
    guess_id,
    has_input,
    new_request_id,
    parse_tag,
    recv_parts,
    request_digest,
    send_parts,
    validation_summary,
)
from instruments.zmq_curve import KeyPair, curve_server
from instruments.zmq_guard import ConnectionGuard, FdBudget
from qacitsd.runtime.logs import get_logger


class CommandError(Exception):
    """Raised by a handler to send a specific error code."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class ServerRequest:
    """What a handler receives."""

    id: str
    command: str
    args: dict[str, Any]
    array: np.ndarray | None = None
    token: str | None = None
    # who the CURVE handshake proved the peer to be (the ZAP User-Id: the name of its key);
    # None on a socket without CURVE
    user_id: str | None = None


# A request whose peer the `authorize` hook refuses (a CURVE key revoked since its handshake)
UNAUTHORIZED = "unauthorized"


@dataclass
class Result:
    """A handler's return value when it carries an array payload."""

    value: Any = None
    array: np.ndarray | None = None


Handler = Callable[[ServerRequest], Awaitable[Any]]


@dataclass(frozen=True)
class Command:
    """A handler, an optional guess of its wall duration (announced in the ack), and whether
    it is immediate: an immediate command (ping, status, …) answers at once with its final
    reply, which doubles as the ack, saving one message per round trip.

    A handler's first step (up to its first suspension) runs in the server's receive
    callback, outside any task, in a context of its own: `asyncio.current_task()` is None
    there, so `asyncio.timeout()` and TaskGroup belong after a first `await`.
    """

    handler: Handler
    eta_s: Callable[[ServerRequest], float | None] | None = None
    immediate: bool = False


@dataclass
class _Entry:
    command: str
    digest: bytes                       # of command and args: a re-send must repeat them
    waiters: list[list[bytes]]          # reply envelopes to answer when the work ends
    task: asyncio.Task[Any] | None = None
    reply: list[Part] | None = None     # stored final reply (frames after the envelope)
    nbytes: int = 0


class RequestServer:
    """ROUTER socket + handler table + bounded request memory: nothing runs twice.

    The socket is driven from the event loop's reader callback on its ZMQ_FD, with
    non-blocking receives and sends (no zmq.asyncio futures: they cost several loop passes and
    most of the CPU of a request).  A handler's first step runs in that callback; only a
    handler that suspends gets a task (so `asyncio.current_task()` is None until the first
    suspension).

    Every ack and reply carries `boot_id`, drawn once per server object (a process that runs
    several servers passes one, so all its ports report the same boot).  Besides the stored
    replies of recent non-immediate requests, the server remembers up to `id_memory_size`
    more ids with a digest of their command and arguments (immediate commands, and requests
    whose reply was forgotten): an id re-used with another command or other arguments is an
    `id_conflict` as long as it is remembered.
    """

    def __init__(
        self,
        socket: zmq.Socket[Any],
        handlers: Mapping[str, Handler | Command],
        *,
        name: str,
        memory_size: int = DEFAULT_REQUEST_MEMORY,
        memory_bytes: int = DEFAULT_MEMORY_BYTES,
        id_memory_size: int = DEFAULT_ID_MEMORY,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
        boot_id: str | None = None,
        authorize: Callable[[str | None], bool] | None = None,
        guard: bool = True,
        fd_budget: FdBudget | None = None,
    ) -> None:
        self.socket = socket
        # a plain (blocking-API) view on the same libzmq socket: the caller keeps ownership
        # of `socket` (and closes it); we only ever use the view with NOBLOCK
        self._sock: zmq.Socket[Any] = (
            socket if type(socket) is zmq.Socket else zmq.Socket.shadow(socket.underlying))
        self.name = name
        self.commands: dict[str, Command] = {
            k: v if isinstance(v, Command) else Command(v) for k, v in handlers.items()
        }
        self.commands.setdefault("ping", Command(self._ping, immediate=True))
        self.memory_size = memory_size
        self.memory_bytes = memory_bytes
        self.id_memory_size = id_memory_size
        self.boot_id = boot_id or new_request_id()   # a UUID4: never repeats across starts
        self.max_message_bytes = max_message_bytes
        self.max_header_bytes = max_header_bytes
        # re-asked at every request with the peer's User-Id: a key revoked after its handshake
        # is refused from its next request on (its connection stays, its requests do not)
        self.authorize = authorize
        self._guarded = guard
        self._fd_budget = fd_budget
        self.guard: ConnectionGuard | None = None
        self.endpoint = socket.getsockopt_string(zmq.LAST_ENDPOINT) if socket else ""
        self.drop_replies: Counter[str] = Counter()   # fault injection: lose N final replies
        self.runs: Counter[str] = Counter()           # handler invocations per command
        self._memory: OrderedDict[str, _Entry] = OrderedDict()
        self._seen: OrderedDict[str, tuple[str, bytes]] = OrderedDict()   # id → command, digest
        self._stored_bytes = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd = -1
        self._draining = False
        self._drain_scheduled = False
        self.log = get_logger("instruments.wire.server", server=name, endpoint=self.endpoint,
                              boot_id=self.boot_id)

    @classmethod
    def bind(
        cls,
        context: zmq.Context[Any],
        endpoint: str,
        handlers: Mapping[str, Handler | Command],
        *,
        name: str,
        hwm: int = DEFAULT_HWM,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        curve: KeyPair | None = None,
        **kwargs: Any,
    ) -> RequestServer:
        """Create a ROUTER with finite limits (a CURVE server with `curve`), bind, wrap it."""
        sock = context.socket(zmq.ROUTER)
        configure_socket(sock, max_message_bytes=max_message_bytes, hwm=hwm)
        if curve is not None:   # before the bind: no peer ever talks to it in the clear
            curve_server(sock, curve)
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            sock.close(0)
            raise OSError(f"{name}: cannot bind {endpoint}: {exc}") from exc
        return cls(sock, handlers, name=name, max_message_bytes=max_message_bytes, **kwargs)

    async def _ping(self, req: ServerRequest) -> dict[str, Any]:
        return {"server": self.name, "protocol": PROTOCOL_VERSION, "boot_id": self.boot_id}

    def in_progress(self, command: str | None = None) -> list[str]:
        """Ids of requests still running (optionally of one command)."""
        return [
            rid for rid, e in self._memory.items()
            if e.reply is None and (command is None or e.command == command)
        ]

    def cancel(self, request_id: str) -> bool:
        """Cancel a running request; its waiters get an `aborted` error reply."""
        entry = self._memory.get(request_id)
        if entry is None or entry.task is None or entry.task.done():
            return False
        # after the task's first step, which is queued already: a task cancelled before it
        # ever ran would end without the cancellation reaching the handler it drives, and
        # that handler would hang for ever (its finally never run, no reply sent)
        asyncio.get_running_loop().call_soon(entry.task.cancel)
        return True

    async def serve(self) -> None:
        """Receive and dispatch until cancelled; one bad message never stops the loop."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._fd = int(self._sock.getsockopt(zmq.FD))
        loop.add_reader(self._fd, self._drain)
        if self._guarded and self.guard is None:
            try:
                self.guard = ConnectionGuard(self.socket, name=self.name,
                                             budget=self._fd_budget, log=self.log)
                self.guard.start()
            except (zmq.ZMQError, OSError) as exc:   # serve unguarded rather than not at all
                self.log.error("connection_guard_failed", error=str(exc))
        try:
            # messages queued before we watched the FD raise no new edge; drain them from a
            # loop callback, like every other pass, so a handler's first step never runs
            # inside this task
            self._schedule_drain()
            await loop.create_future()   # until cancelled
        finally:
            self._unwatch()
            for entry in list(self._memory.values()):
                if entry.task is not None and not entry.task.done():
                    entry.task.cancel()

    def _unwatch(self) -> None:
        if self._loop is not None and self._fd >= 0 and not self._loop.is_closed():
            self._loop.remove_reader(self._fd)
        self._fd = -1
        if self.guard is not None:
            self.guard.close()
            self.guard = None

    async def close(self) -> None:
        """Cancel running work and close the socket."""
        self._unwatch()
        for entry in list(self._memory.values()):
            if entry.task is not None and not entry.task.done():
                entry.task.cancel()
        tasks = [e.task for e in self._memory.values() if e.task is not None]
        if tasks:
            await asyncio.wait(tasks, timeout=2.0)
        self.socket.close(0)

    def _drain(self) -> None:
        """Receive and dispatch everything queued.

        ZMQ_FD is edge-triggered: it signals once when the socket's state changes, and any
        send or EVENTS query may consume that edge, so we read until the queue is empty.
        A burst is cut after `_BATCH` messages (the rest is picked up on the next loop pass)
        so other tasks keep running.
        """
        self._drain_scheduled = False
        if self._draining or self._fd < 0 or self.socket.closed:
            return
        self._draining = True
        try:
            sock = self._sock
            for _ in range(_BATCH):
                # receive first (no EVENTS query in front of it: it processes the same pending
                # commands the receive would); after a message, ask EVENTS whether another is
                # queued, which costs less than a receive raising zmq.Again (≈ 3 µs) and
                # leaves the FD armed for the next edge
                try:
                    frames = recv_parts(sock)
                except zmq.Again:
                    return
                self._dispatch(frames)
                if not has_input(sock):
                    return
            self._schedule_drain()
        finally:
            self._draining = False

    def _schedule_drain(self) -> None:
        if not self._drain_scheduled and self._loop is not None and self._fd >= 0:
            self._drain_scheduled = True
            self._loop.call_soon(self._drain)

    def _send(self, envelope: list[bytes], frames: list[Part]) -> None:
        if self.socket.closed:
            raise zmq.ZMQError(zmq.ENOTSOCK, "socket closed")
        # a ROUTER never blocks: at a peer's high-water mark it drops the message
        send_parts(self._sock, [*envelope, *frames])
        if not self._draining and self._fd >= 0 and has_input(self._sock):
            # the send may have consumed the FD's edge for a request that arrived meanwhile
            self._schedule_drain()

    def _error(self, envelope: list[bytes], rid: str | None, code: str, message: str) -> None:
        # a peer can send refused messages at will: a burst is logged, the rest counted
        self.log.warning("request_rejected", request_id=rid, code=code, reason=message,
                         rate_limit=True)
        self._send(envelope, encode_error(rid, code, message, boot_id=self.boot_id))

    def _dispatch(self, frames: list[zmq.Frame]) -> None:
        """Handle one received message; whatever it holds, its sender gets an answer."""
        # envelope = routing id (+ an empty delimiter if the peer sent one)
        n_env = 2 if len(frames) > 1 and len(frames[1]) == 0 else 1
        envelope = [f.bytes for f in frames[:n_env]]
        body = frames[n_env:]
        user_id = _user_id(frames[0]) if self.authorize is not None else None
        try:
            if self.authorize is not None and not self.authorize(user_id):
                self._error(envelope, _rid_guess(body), UNAUTHORIZED,
                            f"the key {user_id!r} is no longer allowed on {self.name}")
                return
            total = sum(len(f) for f in body)
            if total > self.max_message_bytes:
                self._error(envelope, _rid_guess(body), TOO_LARGE,
                            f"message is {total} bytes, limit {self.max_message_bytes}")
                return
            if len(body) < 2 or len(body) > 3:
                self._error(envelope, _rid_guess(body), BAD_MESSAGE,
                            f"{len(body)} frames after the envelope, expected 2 or 3 "
                            "([tag/version, JSON header, (payload)])")
                return
            tag = body[0]
            if len(tag) != len(TAG) or tag.bytes != TAG:   # the common case: one comparison
                try:
                    parse_tag(tag.buffer)
                except ProtocolError as exc:
                    self._error(envelope, _rid_guess(body), exc.code, exc.message)
                    return
            if len(body[1]) > self.max_header_bytes:
                self._error(envelope, _rid_guess(body), TOO_LARGE,
                            f"header is {len(body[1])} bytes, limit {self.max_header_bytes}")
                return
            header_raw = body[1].bytes
            try:
                req = RequestHeader.model_validate_json(header_raw)
            except ValidationError as exc:
                self._error(envelope, guess_id(header_raw), BAD_MESSAGE,
                            f"invalid request header: {validation_summary(exc)}")
                return
            try:
                array = decode_payload(req.array, body[2:])
            except ProtocolError as exc:
                self._error(envelope, req.id, exc.code, exc.message)
                return
            self._accept(envelope, req, array, user_id)
        except zmq.ZMQError as exc:
            self.log.warning("send_failed", error=str(exc), rate_limit=True)
        except Exception as exc:  # a bug (or input we did not foresee) must not go unanswered
            self.log.exception("dispatch_failed", rate_limit=True)
            try:
                self._error(envelope, None, INTERNAL,
                            f"the server could not handle this message ({type(exc).__name__})")
            except Exception as reply_exc:   # the client then times out: say why here
                self.log.error("dispatch_error_reply_failed",
                               error=f"{type(reply_exc).__name__}: {reply_exc}")

    def _conflict(self, envelope: list[bytes], req: RequestHeader, digest: bytes,
                  known: tuple[str, bytes]) -> bool:
        """Refuse a remembered id re-used with another command or other arguments."""
        command = req.command
        if known == (command, digest):
            return False
        what = (f"for {known[0]!r}" if known[0] != command
                else f"for {command!r} with other arguments")
        self._error(envelope, req.id, ID_CONFLICT,
                    f"id {req.id} was already used {what}; a re-send must repeat the command "
                    "and its arguments, a new request needs a new id")
        return True

    def _accept(self, envelope: list[bytes], req: RequestHeader,
                array: np.ndarray | None, user_id: str | None = None) -> None:
        # most requests carry no arguments: their digest is the command (request_digest's rule)
        digest = request_digest(req.command, req.args) if req.args else req.command.encode()
        entry = self._memory.get(req.id)
        if entry is not None:
            if self._conflict(envelope, req, digest, (entry.command, entry.digest)):
                return
            self.log.info("request_repeated", request_id=req.id, command=req.command,
                          finished=entry.reply is not None, rate_limit=True)
            if entry.reply is not None:
                self._send(envelope, entry.reply)   # answered from memory
            else:
                entry.waiters.append(envelope)
                self._send(envelope, encode_ack(req.id, req.command, None,
                                                boot_id=self.boot_id))
            return
        seen = self._seen.get(req.id)
        if seen is not None and self._conflict(envelope, req, digest, seen):
            return
        command = self.commands.get(req.command)
        if command is None:
            known = ", ".join(sorted(self.commands))
            self._error(envelope, req.id, UNKNOWN_COMMAND,
                        f"unknown command {req.command!r} for {self.name} (known: {known})")
            return
        sreq = ServerRequest(id=req.id, command=req.command, args=req.args, array=array,
                             token=req.token, user_id=user_id)
        eta = None
        if command.eta_s is not None:
            try:
                eta = _finite_eta(command.eta_s(sreq))
            except Exception as exc:   # a guess only: the ack goes without one
                self.log.error("eta_failed", request_id=req.id, command=req.command,
                               error=f"{type(exc).__name__}: {exc}")
        entry = _Entry(command=req.command, digest=digest, waiters=[envelope])
        if not command.immediate:
            self._memory[req.id] = entry
        elif seen is None:
            # immediate commands (quick, read-only) run again when repeated, so their replies
            # are not stored: only the id and digest, to refuse a re-use with other arguments
            # (inline: _remember_id's work, on the hot path of every ping and status)
            known = self._seen
            known[req.id] = (req.command, digest)
            if len(known) > self.id_memory_size:
                known.popitem(last=False)
        # The handler's first step runs now.  If it finishes without suspending, its final
        # reply is already on the wire and serves as the ack (one message saved); otherwise
        # the ack goes out now, before the reply can.  Immediate commands never send an ack.
        entry.task = _start(self._run(entry, command, sreq))
        if entry.task is not None and not command.immediate and entry.reply is None:
            ack = encode_ack(req.id, req.command, eta, boot_id=self.boot_id)
            try:
                self._send(envelope, ack)
            except zmq.ZMQError as exc:
                self.log.warning("send_failed", error=str(exc), rate_limit=True)

    async def _run(self, entry: _Entry, command: Command, req: ServerRequest) -> None:
        log = self.log
        boot = self.boot_id
        self.runs[req.command] += 1
        try:
            value = await command.handler(req)
            if isinstance(value, Result):
                frames = encode_reply(req.id, value.value, value.array, boot_id=boot)
            else:
                frames = encode_reply(req.id, value, boot_id=boot)
        except asyncio.CancelledError:
            frames = encode_error(req.id, ABORTED, f"{req.command} aborted", boot_id=boot)
            log.info("request_aborted", request_id=req.id, command=req.command)
        except CommandError as exc:
            frames = encode_error(req.id, exc.code, exc.message, boot_id=boot)
            log.warning("request_failed", code=exc.code, reason=exc.message,
                        request_id=req.id, command=req.command, rate_limit=True)
        except (ValueError, TypeError, ValidationError) as exc:
            msg = validation_summary(exc) if isinstance(exc, ValidationError) else str(exc)
            frames = encode_error(req.id, INVALID_ARGUMENT, msg, boot_id=boot)
            log.warning("request_invalid", reason=msg, request_id=req.id, command=req.command,
                        rate_limit=True)
        except Exception as exc:
            frames = encode_error(req.id, INTERNAL, f"{type(exc).__name__}: {exc}",
                                  boot_id=boot)
            log.exception("request_crashed", request_id=req.id, command=req.command)
        entry.reply = frames
        entry.task = None
        waiters, entry.waiters = entry.waiters, []
        if self.drop_replies.get(req.command, 0) > 0:
            self.drop_replies[req.command] -= 1
            log.warning("reply_dropped_by_fault_injection", request_id=req.id,
                        command=req.command)
        else:
            for env in waiters:
                try:
                    self._send(env, frames)
                except zmq.ZMQError as exc:
                    log.warning("send_failed", error=str(exc), request_id=req.id,
                                command=req.command, rate_limit=True)
        # bookkeeping after the send: the reply is what the peer is waiting for
        if self._memory.get(req.id) is entry:
            entry.nbytes = sum(_nbytes(f) for f in frames)
            self._stored_bytes += entry.nbytes
        self._evict()

    def _evict(self) -> None:
        """Forget the oldest finished requests beyond the count and byte budgets.

        A forgotten request keeps its id and digest (in the id memory): re-sent as it was, it
        runs again; re-sent with other arguments, it is still an id_conflict.
        """
        while len(self._memory) > self.memory_size or self._stored_bytes > self.memory_bytes:
            victim = next((k for k, e in self._memory.items() if e.reply is not None), None)
            if victim is None:
                return
            entry = self._memory.pop(victim)
            self._stored_bytes -= entry.nbytes
            self._remember_id(victim, entry.command, entry.digest)

    def _remember_id(self, rid: str, command: str, digest: bytes) -> None:
        """Keep an id and its digest, forgetting the oldest beyond `id_memory_size`."""
        seen = self._seen
        seen[rid] = (command, digest)
        if len(seen) > self.id_memory_size:
            seen.popitem(last=False)


_BATCH = 64   # messages handled per reader callback before yielding to other tasks


def _user_id(frame: zmq.Frame) -> str | None:
    """The ZAP User-Id libzmq attached to a received frame (None without CURVE)."""
    try:
        value = frame.get("User-Id")
    except (zmq.ZMQError, AttributeError, TypeError):
        return None
    return value if isinstance(value, str) and value else None


def _rid_guess(body: list[zmq.Frame]) -> str | None:
    """The id of a message refused before its header was parsed (error paths only)."""
    return guess_id(body[1].buffer) if len(body) > 1 else None


def _start(coro: Coroutine[Any, Any, None]) -> asyncio.Task[None] | None:
    """Run a coroutine's first step now; wrap it in a task only if it suspends."""
    context = contextvars.copy_context()   # like a task: its context changes stay its own
    try:
        waiting_on = context.run(coro.send, None)
    except StopIteration:
        return None
    except BaseException:
        coro.close()
        raise
    return asyncio.get_running_loop().create_task(_resume(coro, waiting_on), context=context)


@types.coroutine
def _resume(coro: Coroutine[Any, Any, None], waiting_on: Any) -> Generator[Any, Any, None]:
    """Hand a coroutine that suspended outside any task over to a task, step by step."""
    while True:
        try:
            sent = yield waiting_on   # the task waits on what the coroutine awaits
        except BaseException as exc:   # e.g. cancellation: deliver it to the coroutine
            try:
                waiting_on = coro.throw(exc)
            except StopIteration:
                return
        else:
            try:
                waiting_on = coro.send(sent)
            except StopIteration:
                return


def _finite_eta(value: Any) -> float | None:
    """An eta guess as the ack schema takes it: a finite float ≥ 0, or None (no guess)."""
    # a guess of `true`, NaN or a negative time would get the whole ack refused by the client
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    eta = float(value)
    return eta if math.isfinite(eta) and eta >= 0.0 else None


def _nbytes(part: Part) -> int:
    if isinstance(part, np.ndarray):
        return int(part.nbytes)
    if isinstance(part, zmq.Frame):
        return len(part)
    return memoryview(part).nbytes
