"""The request client (DEALER): a timeout on every call, lazy-pirate rebuilds, re-sends by id."""

from __future__ import annotations

import asyncio
import contextlib
import errno
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq
import zmq.asyncio

from instruments.errors import InstrumentAborted, InstrumentTimeout, ProtocolError, RemoteError
from instruments.wire import (
    ABORTED,
    DEFAULT_HWM,
    DEFAULT_MAX_HEADER_BYTES,
    DEFAULT_MAX_MESSAGE_BYTES,
    EVENTS,
    POLLIN,
    POLLOUT,
    AckHeader,
    Part,
    ReplyHeader,
    backend_get,
    configure_socket,
    decode_server_message,
    encode_request,
    recv_parts,
    send_parts,
)
from instruments.zmq_curve import CurveClient
from qacitsd.runtime.logs import get_logger

# Out of descriptors for a new socket: the send is tried again after this pause.
_NO_SOCKET_PAUSE_S = 0.05
# An ack's eta_s pushes the reply's deadline back by at most this much: a server's guess of a
# day or more (a bug, or a hostile peer) must not make a call wait for ever.
MAX_ETA_S = 86_400.0


@dataclass
class Reply:
    """A successful final reply; `boot_id` is the answering server's start-up UUID."""

    id: str
    result: Any
    array: np.ndarray | None = None
    attempts: int = 1
    boot_id: str | None = None


@dataclass
class _Pending:
    reply: asyncio.Future[tuple[ReplyHeader, np.ndarray | None] | None]   # None: timed out
    deadline: float               # loop time; an ack pushes it to ack + eta + timeout
    timeout_s: float
    frames: list[Part]
    acked_ever: bool = False
    timer: asyncio.TimerHandle | None = None


class RequestClient:
    """DEALER client: timeout on every call, lazy-pirate rebuild, re-send under the same id.

    The socket is driven from the event loop's reader callback on its ZMQ_FD with
    non-blocking calls: a reply is decoded in that callback and wakes its caller directly (one
    task switch per reply, no zmq.asyncio futures, no reader task).
    """

    def __init__(
        self,
        endpoint: str,
        *,
        name: str,
        timeout_s: float = 5.0,
        retries: int = 2,
        context: zmq.Context[Any] | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
        hwm: int = DEFAULT_HWM,
        token: str | None = None,
        curve: CurveClient | None = None,
    ) -> None:
        self.endpoint = endpoint
        self.name = name
        self.timeout_s = timeout_s
        self.retries = retries
        self.context = context or zmq.asyncio.Context.instance()
        self.max_message_bytes = max_message_bytes
        self.max_header_bytes = max_header_bytes
        self.hwm = hwm
        self.token = token
        self.curve = curve   # CurveZMQ: every socket, rebuilt ones too, is a CURVE client
        self.rebuilds = 0
        self._socket: zmq.Socket[Any] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd = -1
        self._pending: dict[str, _Pending] = {}
        self._writable: list[asyncio.Future[None]] = []   # senders waiting below the HWM
        self.log = get_logger("instruments.wire.client", driver=name, endpoint=endpoint)

    def _ensure(self) -> zmq.Socket[Any]:
        if self._socket is None:
            loop = asyncio.get_running_loop()
            # a plain socket even from a zmq.asyncio context: we drive it without futures
            sock: zmq.Socket[Any] = zmq.Socket(self.context, zmq.DEALER)
            try:
                configure_socket(sock, max_message_bytes=self.max_message_bytes, hwm=self.hwm)
                if self.curve is not None:
                    self.curve.apply(sock)
                sock.connect(self.endpoint)
            except BaseException:
                sock.close(0)
                raise
            self._socket, self._loop = sock, loop
            self._fd = int(sock.getsockopt(zmq.FD))
            loop.add_reader(self._fd, self._on_events)
        return self._socket

    def _on_events(self) -> None:
        """Route every queued ack and reply, and wake senders if there is room.

        ZMQ_FD is edge-triggered (any send or EVENTS query may consume the edge), so this
        runs after each send too, and reads until EVENTS shows no input.
        """
        sock = self._socket
        if sock is None:
            return
        while True:
            events = backend_get(sock, EVENTS)
            if events & POLLOUT and self._writable:
                for fut in self._writable:
                    if not fut.done():
                        fut.set_result(None)
                self._writable.clear()
            if not events & POLLIN:
                return
            try:
                frames = recv_parts(sock)
            except zmq.Again:
                return
            self._route(frames)

    def _route(self, frames: list[zmq.Frame]) -> None:
        try:
            header, array = decode_server_message(frames,
                                                  max_header_bytes=self.max_header_bytes)
        except ProtocolError as exc:
            self.log.warning("bad_reply", code=exc.code, reason=exc.message)
            return
        except Exception as exc:   # a decoder bug must not escape the reader callback:
            # the FD is edge-triggered, and the messages queued behind would wait unread
            self.log.exception("bad_reply", code="undecodable", reason=str(exc)[:200])
            return
        pending = self._pending.get(header.id) if header.id else None
        if pending is None:
            # a late answer to an attempt we gave up on, or an unmatched error reply
            self.log.debug("unmatched_reply", request_id=header.id, kind=header.kind)
            return
        if isinstance(header, AckHeader):
            if not pending.acked_ever:
                # extend the deadline without waking the caller: one wake-up per request
                pending.acked_ever = True
                assert self._loop is not None
                eta = min(max(header.eta_s or 0.0, 0.0), MAX_ETA_S)
                pending.deadline = max(pending.deadline,
                                       self._loop.time() + eta + pending.timeout_s)
        elif not pending.reply.done():
            pending.acked_ever = True
            pending.reply.set_result((header, array))

    def _send(self, frames: list[Part]) -> bool:
        """One non-blocking send; False at the high-water mark, or while the process is out of
        file descriptors for a new socket (a passing state: the caller waits and tries again)."""
        try:
            sock = self._ensure()
        except zmq.ZMQError as exc:
            if exc.errno not in (errno.EMFILE, errno.ENFILE):
                raise
            self.log.warning("socket_out_of_descriptors", error=str(exc), rate_limit=True)
            return False
        try:
            send_parts(sock, frames)
        except zmq.Again:
            return False
        finally:
            self._on_events()   # the send may have consumed the FD's edge
        return True

    async def _send_within(self, frames: list[Part], timeout_s: float) -> bool:
        """Send, waiting at most `timeout_s` for room below the high-water mark."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not self._send(frames):
            remaining = deadline - loop.time()
            if remaining <= 0:
                return False
            if self._socket is None:   # no socket could be made: try again shortly
                await asyncio.sleep(min(_NO_SOCKET_PAUSE_S, remaining))
                continue
            room = loop.create_future()
            self._writable.append(room)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(room, remaining)
        return True

    def _drop_socket(self) -> None:
        if self._socket is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._fd)
            self._socket.close(0)
            self._socket = None
            self._fd = -1
            self.rebuilds += 1
        for fut in self._writable:   # let waiting senders retry on the next socket
            if not fut.done():
                fut.set_result(None)
        self._writable.clear()

    def rebuild(self, *, keep_id: str | None = None) -> None:
        """Drop the socket (and anything queued in it) and connect afresh.

        Other calls still in flight on this client (e.g. an `expose` while a `status` timed
        out) are re-sent on the new socket under their own ids: the server's request memory
        answers them, so their work is neither lost nor repeated.  `keep_id` (the caller's
        own request) is left to the caller's retry policy.
        """
        self._drop_socket()
        others = [p for rid, p in self._pending.items() if rid != keep_id and not p.reply.done()]
        for p in others:
            if not self._send(p.frames):   # a fresh socket has room; if not, they time out
                self.log.warning("resend_dropped_at_hwm")

    def close(self) -> None:
        """Close the socket; calls still in flight time out."""
        self._drop_socket()

    async def request(
        self,
        command: str,
        args: Mapping[str, Any] | None = None,
        *,
        array: np.ndarray | None = None,
        request_id: str | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> Reply:
        """Send one request and await its final reply, re-sending under the same id on timeout.

        Each attempt waits `timeout_s` for the ack and then `eta_s + timeout_s` for the reply.
        Raises InstrumentTimeout, RemoteError (InstrumentAborted for `aborted`) or
        ProtocolError.  The Reply (or RemoteError) carries the server's boot id.
        """
        timeout = self.timeout_s if timeout_s is None else timeout_s
        attempts = 1 + (self.retries if retries is None else retries)
        rid, frames = encode_request(command, args, request_id=request_id, array=array,
                                     token=self.token)
        loop = asyncio.get_running_loop()
        acked = False
        pending: _Pending | None = None
        try:
            for attempt in range(1, attempts + 1):
                pending = _Pending(reply=loop.create_future(), deadline=loop.time() + timeout,
                                   timeout_s=timeout, frames=frames)
                self._pending[rid] = pending
                got = None
                if self._send(frames) or await self._send_within(frames, timeout):
                    got = await self._await_reply(pending)
                acked = acked or pending.acked_ever
                if got is not None:
                    header, payload = got
                    if header.ok:
                        return Reply(id=rid, result=header.result, array=payload,
                                     attempts=attempt, boot_id=header.boot_id)
                    assert header.error is not None
                    cls = InstrumentAborted if header.error.code == ABORTED else RemoteError
                    raise cls(self.name, self.endpoint, command, header.error.code,
                              header.error.message, boot_id=header.boot_id)
                self.log.warning("request_timeout", request_id=rid, command=command,
                                 attempt=attempt, attempts=attempts, acked=pending.acked_ever)
                self.rebuild(keep_id=rid)   # lazy pirate: a stuck socket never wedges us
            raise InstrumentTimeout(self.name, self.endpoint, command, timeout,
                                    attempts=attempts, acked=acked)
        finally:
            if pending is not None and pending.timer is not None:
                pending.timer.cancel()
            self._pending.pop(rid, None)

    async def _await_reply(
        self, pending: _Pending
    ) -> tuple[ReplyHeader, np.ndarray | None] | None:
        """The final reply, or None once the deadline (pushed back by an ack) has passed."""
        if not pending.reply.done():
            # one timer per attempt, re-armed when an ack has moved the deadline
            pending.timer = asyncio.get_running_loop().call_at(
                pending.deadline, self._expire, pending)
        return await pending.reply

    def _expire(self, pending: _Pending) -> None:
        if pending.reply.done():
            return
        loop = asyncio.get_running_loop()
        if loop.time() < pending.deadline:
            pending.timer = loop.call_at(pending.deadline, self._expire, pending)
        else:
            pending.reply.set_result(None)
