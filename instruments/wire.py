"""Message framing, schemas and versioning shared by every ZeroMQ socket of the project.

A message is ``[topic (PUB only)] [tag/version] [JSON header] [optional raw array payload]``,
ROUTER envelopes aside.  Headers are pydantic models; the payload is C-order array data whose
dtype (with byte order), shape and length the header states.  Never pickle.

Requests (DEALER → ROUTER) carry a random UUID4 id, a command and arguments.  The server
acknowledges at once, then sends one final reply (`ok` + result, or an error {code, message}).
`RequestServer` remembers recent ids so a re-sent request never runs twice; `RequestClient`
times out, rebuilds its socket (lazy pirate) and re-sends under the same id.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import functools
import json
import math
import os
import re
import types
from collections import Counter, OrderedDict
from collections.abc import Awaitable, Callable, Coroutine, Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
import pydantic_core
import zmq
import zmq.asyncio
import zmq.backend
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from instruments.errors import (
    InstrumentAborted,
    InstrumentTimeout,
    ProtocolError,
    RemoteError,
)
from qacitsd.logs import get_logger

PROTOCOL_TAG = "QACITS"
PROTOCOL_VERSION = 1

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
DEFAULT_MAX_HEADER_BYTES = 1024 * 1024
DEFAULT_HWM = 100
DEFAULT_REQUEST_MEMORY = 1024
DEFAULT_MEMORY_BYTES = 64 * 1024 * 1024   # 16 full frames

# error codes of final replies (docs/protocol.md lists them)
BAD_MESSAGE = "bad_message"
BAD_PROTOCOL = "bad_protocol"
VERSION_MISMATCH = "version_mismatch"
TOO_LARGE = "too_large"
UNKNOWN_COMMAND = "unknown_command"
INVALID_ARGUMENT = "invalid_argument"
ID_CONFLICT = "id_conflict"
ABORTED = "aborted"
BUSY = "busy"
INTERNAL = "internal"

_ALLOWED_KINDS = frozenset("biufc")


# --------------------------------------------------------------------------------------------
# Schemas


@functools.lru_cache(maxsize=64)
def _checked_dtype(value: str) -> str:
    """numpy's canonical str of a plain dtype; cached: every array header names one."""
    try:
        dt = np.dtype(value)
    except TypeError as exc:
        raise ValueError(f"unknown dtype {value!r}") from exc
    if dt.kind not in _ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise ValueError(f"dtype {value!r} not allowed (plain bool/int/uint/float/complex)")
    return dt.str


class ArraySpec(BaseModel):
    """Describes the raw payload frame: numpy dtype string (byte order explicit) and shape."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dtype: str = Field(max_length=16)
    shape: tuple[int, ...]
    order: Literal["C"] = "C"

    @field_validator("dtype")
    @classmethod
    def _plain_dtype(cls, value: str) -> str:
        return _checked_dtype(value)

    @field_validator("shape")
    @classmethod
    def _sane_shape(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if len(value) > 8 or any(n < 0 for n in value):
            raise ValueError(f"shape {value} not allowed (≤ 8 non-negative dimensions)")
        return value

    @property
    def nbytes(self) -> int:
        """Length the payload frame must have."""
        return math.prod(self.shape) * np.dtype(self.dtype).itemsize


class ErrorInfo(BaseModel):
    """Error of a failed request: a stable machine code and a message for humans."""

    model_config = ConfigDict(extra="forbid")

    code: str = Field(max_length=64)
    message: str


# A request id is a UUID in its canonical text form (8-4-4-4-12 hex digits, either case).
# Checked by pydantic's Rust regex rather than a Python validator: 3.7 instead of 4.4 µs per
# request header warm, 18 instead of 22 µs right after a cache flush.
UUID_PATTERN = (r"^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}"
                r"-[0-9a-fA-F]{12}$")


class RequestHeader(BaseModel):
    """A request: id (random UUID4, never reused), command, JSON arguments, optional array."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["request"] = "request"
    id: str = Field(max_length=64, pattern=UUID_PATTERN)
    command: str = Field(pattern=r"^[a-z][a-z0-9_.]{0,63}$")
    args: dict[str, Any] = Field(default_factory=dict)
    array: ArraySpec | None = None
    token: str | None = Field(default=None, max_length=256)  # client token (daemon lock)


class AckHeader(BaseModel):
    """Sent at once on receipt; `eta_s` is the server's guess of the wall time the work takes."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["ack"] = "ack"
    id: str
    command: str = ""
    eta_s: float | None = None


class ReplyHeader(BaseModel):
    """The final reply: ok with a result (and optional array), or an error."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["reply"] = "reply"
    id: str | None = None
    ok: bool
    result: Any = None
    error: ErrorInfo | None = None
    array: ArraySpec | None = None

    @model_validator(mode="after")
    def _ok_xor_error(self) -> ReplyHeader:
        if self.ok == (self.error is not None):
            raise ValueError("a reply has ok=true and no error, or ok=false and an error")
        return self


class EventHeader(BaseModel):
    """A PUB message: topic, sequence number, data, optional array."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["event"] = "event"
    topic: str
    seq: int = 0
    data: dict[str, Any] = Field(default_factory=dict)
    array: ArraySpec | None = None


ServerMessage = Annotated[AckHeader | ReplyHeader, Field(discriminator="kind")]
_SERVER_MESSAGE: TypeAdapter[AckHeader | ReplyHeader] = TypeAdapter(ServerMessage)


# --------------------------------------------------------------------------------------------
# Framing helpers


def new_request_id() -> str:
    """A fresh random request id (UUID4): never repeats, even across restarts."""
    # what uuid.uuid4() does, without building a UUID object (a quarter of the cost)
    raw = bytearray(os.urandom(16))
    raw[6] = (raw[6] & 0x0F) | 0x40   # version 4
    raw[8] = (raw[8] & 0x3F) | 0x80   # RFC 4122 variant
    h = raw.hex()
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


def tag_frame(version: int = PROTOCOL_VERSION) -> bytes:
    """The protocol tag + version frame, e.g. b"QACITS/1"."""
    return f"{PROTOCOL_TAG}/{version}".encode()


_TAG = tag_frame()


def parse_tag(frame: bytes | memoryview) -> int:
    """Check the tag frame; return the version, or raise ProtocolError naming both versions."""
    raw = bytes(frame[:32])
    if raw == _TAG:
        return PROTOCOL_VERSION
    tag, sep, version = raw.partition(b"/")
    if tag != PROTOCOL_TAG.encode() or not sep:
        raise ProtocolError(BAD_PROTOCOL, f"not a {PROTOCOL_TAG} message (tag frame {raw[:16]!r})")
    try:
        peer_version = int(version)
    except ValueError:
        raise ProtocolError(BAD_PROTOCOL, f"bad protocol version in tag frame {raw!r}") from None
    raise ProtocolError(
        VERSION_MISMATCH,
        f"protocol version mismatch: message speaks {PROTOCOL_TAG} version {peer_version}, "
        f"this end speaks version {PROTOCOL_VERSION}",
    )


def array_spec(array: np.ndarray) -> tuple[ArraySpec, np.ndarray]:
    """Describe `array` for the wire; returns the spec and the C-contiguous array to send."""
    arr = np.ascontiguousarray(array)
    if arr.dtype.kind not in _ALLOWED_KINDS or arr.dtype.fields is not None:
        raise ValueError(f"dtype {arr.dtype} cannot go on the wire")
    # trusted outbound: skip re-validation (inbound headers are always validated)
    return ArraySpec.model_construct(dtype=arr.dtype.str, shape=tuple(arr.shape)), arr


def _frame_bytes(frame: zmq.Frame | bytes | memoryview) -> bytes:
    return frame.bytes if isinstance(frame, zmq.Frame) else bytes(frame)


def _wire_array(array: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
    """array_spec as the dict the header serializes to, without building the model."""
    arr = np.ascontiguousarray(array)   # free when already C-contiguous: no copy
    dt = arr.dtype
    if dt.kind not in _ALLOWED_KINDS or dt.fields is not None:
        raise ValueError(f"dtype {dt} cannot go on the wire")
    return {"dtype": dt.str, "shape": arr.shape, "order": "C"}, arr


def _buffer(frame: zmq.Frame | bytes | memoryview) -> memoryview:
    return frame.buffer if isinstance(frame, zmq.Frame) else memoryview(frame)


def decode_array(spec: ArraySpec, frame: zmq.Frame | bytes | memoryview) -> np.ndarray:
    """The payload as a numpy array viewing the received buffer (zero copy, no allocation)."""
    buf = _buffer(frame)
    if buf.nbytes != spec.nbytes:
        raise ProtocolError(
            BAD_MESSAGE, f"payload is {buf.nbytes} bytes, header says {spec.nbytes} {spec}"
        )
    return np.frombuffer(buf, dtype=np.dtype(spec.dtype)).reshape(spec.shape)


Part = bytes | memoryview | np.ndarray | zmq.Frame


def encode(header: BaseModel, array: np.ndarray | None = None) -> list[Part]:
    """Frames [tag, header JSON, (payload)] of one message; the payload is not copied."""
    if array is None:
        return [_TAG, header.model_dump_json(exclude_none=True).encode()]
    spec, arr = array_spec(array)
    header.array = spec  # type: ignore[attr-defined]  # every header kind has `array`
    return [_TAG, header.model_dump_json(exclude_none=True).encode(), arr]


def _to_json(obj: Any) -> bytes:
    # the same rules as model_dump_json: NaN and infinities become null
    return pydantic_core.to_json(obj, inf_nan_mode="null")


def _encode_reply(rid: str, result: Any, array: np.ndarray | None = None) -> list[Part]:
    """Frames of an ok final reply, serialized like `encode(ReplyHeader(...))` would."""
    # trusted outbound: a plain dict through pydantic's serializer skips building the model
    header: dict[str, Any] = {"kind": "reply", "id": rid, "ok": True}
    if result is not None:
        header["result"] = result
    if array is None:
        return [_TAG, _to_json(header)]
    header["array"], arr = _wire_array(array)
    return [_TAG, _to_json(header), arr]


def _encode_ack(rid: str, command: str, eta_s: float | None) -> list[Part]:
    header: dict[str, Any] = {"kind": "ack", "id": rid, "command": command}
    if eta_s is not None:
        header["eta_s"] = eta_s
    return [_TAG, _to_json(header)]


def encode_request(
    command: str,
    args: Mapping[str, Any] | None = None,
    *,
    request_id: str | None = None,
    array: np.ndarray | None = None,
    token: str | None = None,
) -> tuple[str, list[Part]]:
    """Build a request; returns (id, frames)."""
    rid = request_id or new_request_id()
    arg_dict = dict(args or {})
    if (_COMMAND.fullmatch(command) is None or len(rid) > 64
            or (request_id is not None and not _is_uuid(request_id))
            or (token is not None and len(token) > 256)
            or not all(type(k) is str for k in arg_dict)):
        # the model says what is wrong (a ValidationError naming the field)
        header = RequestHeader(id=rid, command=command, args=arg_dict, token=token)
        return rid, encode(header, array)
    # valid: serialize the dict the model would dump (same keys, order and JSON rules)
    fields: dict[str, Any] = {"kind": "request", "id": rid, "command": command, "args": arg_dict}
    if array is None:
        if token is not None:
            fields["token"] = token
        return rid, [_TAG, _to_json(fields)]
    fields["array"], arr = _wire_array(array)
    if token is not None:
        fields["token"] = token
    return rid, [_TAG, _to_json(fields), arr]


_COMMAND = re.compile(r"[a-z][a-z0-9_.]{0,63}")   # RequestHeader.command's pattern


_UUID = re.compile(UUID_PATTERN)


def _is_uuid(value: str) -> bool:
    return _UUID.fullmatch(value) is not None   # fullmatch: "$" alone allows a final "\n"


def encode_event(topic: str, data: Mapping[str, Any], *, seq: int = 0,
                 array: np.ndarray | None = None) -> list[Part]:
    """A PUB message: [topic, tag, header, (payload)]."""
    return [topic.encode(), *encode(EventHeader(topic=topic, seq=seq, data=dict(data)), array)]


def decode_event(frames: Sequence[zmq.Frame | bytes]) -> tuple[EventHeader, np.ndarray | None]:
    """Parse a SUB-received message [topic, tag, header, (payload)]."""
    if len(frames) not in (3, 4):
        raise ProtocolError(BAD_MESSAGE, f"event has {len(frames)} frames, expected 3 or 4")
    parse_tag(_buffer(frames[1]))
    try:
        header = EventHeader.model_validate_json(bytes(_buffer(frames[2])))
    except ValidationError as exc:
        raise ProtocolError(BAD_MESSAGE, f"bad event header: {_summary(exc)}") from None
    return header, _payload(header.array, frames[3:])


def _payload(spec: ArraySpec | None, rest: Sequence[zmq.Frame | bytes]) -> np.ndarray | None:
    if spec is None:
        if rest:
            raise ProtocolError(BAD_MESSAGE, "payload frame without an array spec in the header")
        return None
    if not rest:
        raise ProtocolError(BAD_MESSAGE, "header announces an array but no payload frame came")
    return decode_array(spec, rest[0])


def decode_server_message(
    frames: Sequence[zmq.Frame | bytes],
) -> tuple[AckHeader | ReplyHeader, np.ndarray | None]:
    """Parse what a DEALER receives: [tag, header, (payload)] → (ack or reply, array)."""
    if len(frames) not in (2, 3):
        raise ProtocolError(BAD_MESSAGE, f"reply has {len(frames)} frames, expected 2 or 3")
    if _frame_bytes(frames[0]) != _TAG:   # the common case costs one comparison
        parse_tag(_buffer(frames[0]))
    try:
        header = _SERVER_MESSAGE.validate_json(_frame_bytes(frames[1]))
    except ValidationError as exc:
        raise ProtocolError(BAD_MESSAGE, f"bad reply header: {_summary(exc)}") from None
    if isinstance(header, AckHeader):
        return header, None
    return header, _payload(header.array, frames[2:])


def _summary(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(x) for x in err.get("loc", ())) or "header"
        parts.append(f"{loc}: {err.get('msg')}")
    return "; ".join(parts)


def _guess_id(raw: bytes) -> str | None:
    """Best-effort id of a message we reject, so the error reply can be matched."""
    try:
        obj = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        return None
    rid = obj.get("id") if isinstance(obj, dict) else None
    return rid if isinstance(rid, str) and len(rid) <= 64 else None


# Plain ints and the backend's send/recv: pyzmq's IntFlag arithmetic and its sugar wrappers
# cost a few µs per call, and the hot path makes a dozen such calls per request.
_EVENTS, _POLLIN, _POLLOUT = int(zmq.EVENTS), int(zmq.POLLIN), int(zmq.POLLOUT)
_NOBLOCK, _SNDMORE = int(zmq.NOBLOCK), int(zmq.SNDMORE)
_COPY_THRESHOLD = zmq.COPY_THRESHOLD
_backend_send: Any = zmq.backend.Socket.send
_backend_recv: Any = zmq.backend.Socket.recv
_backend_get: Any = zmq.backend.Socket.get


def _send_parts(sock: zmq.Socket[Any], parts: Sequence[Part]) -> None:
    """Non-blocking multipart send; arrays, frames and large parts go without a copy."""
    last = len(parts) - 1
    for i, part in enumerate(parts):
        # small bytes are copied anyway (pyzmq's copy threshold); saying so skips the check
        copy = type(part) is bytes and len(part) < _COPY_THRESHOLD
        _backend_send(sock, part, _NOBLOCK | _SNDMORE if i < last else _NOBLOCK, copy, False)


def _recv_parts(sock: zmq.Socket[Any]) -> list[zmq.Frame]:
    """Non-blocking multipart receive as zmq.Frames (no copy); raises zmq.Again if empty."""
    frame = _backend_recv(sock, _NOBLOCK, False, False)
    frames = [frame]
    while frame.more:   # the frame knows; a RCVMORE getsockopt costs an enum lookup
        frame = _backend_recv(sock, _NOBLOCK, False, False)
        frames.append(frame)
    return frames


def _has_input(sock: zmq.Socket[Any]) -> bool:
    return bool(_backend_get(sock, _EVENTS) & _POLLIN)


def configure_socket(sock: zmq.Socket[Any], *, max_message_bytes: int, hwm: int) -> None:
    """Finite limits on every socket: max inbound frame size, high-water marks, no linger."""
    sock.setsockopt(zmq.MAXMSGSIZE, int(max_message_bytes))
    sock.setsockopt(zmq.SNDHWM, int(hwm))
    sock.setsockopt(zmq.RCVHWM, int(hwm))
    sock.setsockopt(zmq.LINGER, 0)


# --------------------------------------------------------------------------------------------
# Server side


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
    """

    def __init__(
        self,
        socket: zmq.Socket[Any],
        handlers: Mapping[str, Handler | Command],
        *,
        name: str,
        memory_size: int = DEFAULT_REQUEST_MEMORY,
        memory_bytes: int = DEFAULT_MEMORY_BYTES,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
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
        self.max_message_bytes = max_message_bytes
        self.max_header_bytes = max_header_bytes
        self.endpoint = socket.getsockopt_string(zmq.LAST_ENDPOINT) if socket else ""
        self.drop_replies: Counter[str] = Counter()   # fault injection: lose N final replies
        self.runs: Counter[str] = Counter()           # handler invocations per command
        self._memory: OrderedDict[str, _Entry] = OrderedDict()
        self._stored_bytes = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd = -1
        self._draining = False
        self._drain_scheduled = False
        self.log = get_logger("instruments.wire.server", server=name, endpoint=self.endpoint)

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
        **kwargs: Any,
    ) -> RequestServer:
        """Create a ROUTER with finite limits, bind it, and wrap it."""
        sock = context.socket(zmq.ROUTER)
        configure_socket(sock, max_message_bytes=max_message_bytes, hwm=hwm)
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            sock.close(0)
            raise OSError(f"{name}: cannot bind {endpoint}: {exc}") from exc
        return cls(sock, handlers, name=name, max_message_bytes=max_message_bytes, **kwargs)

    async def _ping(self, req: ServerRequest) -> dict[str, Any]:
        return {"server": self.name, "protocol": PROTOCOL_VERSION}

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
        entry.task.cancel()
        return True

    async def serve(self) -> None:
        """Receive and dispatch until cancelled; one bad message never stops the loop."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._fd = int(self._sock.getsockopt(zmq.FD))
        loop.add_reader(self._fd, self._drain)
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
            for _ in range(_BATCH):
                # receive first and let an empty queue raise: no EVENTS query in front of the
                # receive (it processes the same pending commands the receive would)
                try:
                    frames = _recv_parts(self._sock)
                except zmq.Again:
                    return
                try:
                    self._dispatch(frames)
                except zmq.ZMQError as exc:
                    self.log.warning("send_failed", error=str(exc))
                except Exception:  # a bug in dispatch must not take the server down
                    self.log.exception("dispatch_failed")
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
        _send_parts(self._sock, [*envelope, *frames])
        if not self._draining and self._fd >= 0 and _has_input(self._sock):
            # the send may have consumed the FD's edge for a request that arrived meanwhile
            self._schedule_drain()

    def _error(self, envelope: list[bytes], rid: str | None, code: str, message: str) -> None:
        self.log.warning("request_rejected", request_id=rid, code=code, reason=message)
        header = ReplyHeader(id=rid, ok=False, error=ErrorInfo(code=code, message=message))
        self._send(envelope, encode(header))

    def _dispatch(self, frames: list[zmq.Frame]) -> None:
        # envelope = routing id (+ an empty delimiter if the peer sent one)
        n_env = 2 if len(frames) > 1 and len(frames[1]) == 0 else 1
        envelope = [f.bytes for f in frames[:n_env]]
        body = frames[n_env:]
        total = sum(len(f) for f in body)

        def rid_guess() -> str | None:   # only on the error paths: it parses the JSON
            ok = len(body) > 1 and len(body[1]) <= 65536
            return _guess_id(body[1].bytes) if ok else None

        if total > self.max_message_bytes:
            self._error(envelope, rid_guess(), TOO_LARGE,
                        f"message is {total} bytes, limit {self.max_message_bytes}")
            return
        if len(body) < 2 or len(body) > 3:
            self._error(envelope, rid_guess(), BAD_MESSAGE,
                        f"{len(body)} frames after the envelope, expected 2 or 3 "
                        "([tag/version, JSON header, (payload)])")
            return
        tag = body[0]
        if len(tag) != len(_TAG) or tag.bytes != _TAG:   # the common case: one comparison
            try:
                parse_tag(tag.buffer)
            except ProtocolError as exc:
                self._error(envelope, rid_guess(), exc.code, exc.message)
                return
        if len(body[1]) > self.max_header_bytes:
            self._error(envelope, None, TOO_LARGE,
                        f"header is {len(body[1])} bytes, limit {self.max_header_bytes}")
            return
        header_raw = body[1].bytes
        try:
            req = RequestHeader.model_validate_json(header_raw)
        except ValidationError as exc:
            self._error(envelope, _guess_id(header_raw), BAD_MESSAGE,
                        f"invalid request header: {_summary(exc)}")
            return
        try:
            array = _payload(req.array, body[2:])
        except ProtocolError as exc:
            self._error(envelope, req.id, exc.code, exc.message)
            return
        self._accept(envelope, req, array)

    def _accept(self, envelope: list[bytes], req: RequestHeader,
                array: np.ndarray | None) -> None:
        entry = self._memory.get(req.id)
        if entry is not None:
            if entry.command != req.command:
                self._error(envelope, req.id, ID_CONFLICT,
                            f"id {req.id} was already used for {entry.command!r}")
                return
            self.log.info("request_repeated", request_id=req.id, command=req.command,
                          finished=entry.reply is not None)
            if entry.reply is not None:
                self._send(envelope, entry.reply)   # answered from memory
            else:
                entry.waiters.append(envelope)
                self._send(envelope, encode(AckHeader(id=req.id, command=req.command)))
            return
        command = self.commands.get(req.command)
        if command is None:
            known = ", ".join(sorted(self.commands))
            self._error(envelope, req.id, UNKNOWN_COMMAND,
                        f"unknown command {req.command!r} for {self.name} (known: {known})")
            return
        sreq = ServerRequest(id=req.id, command=req.command, args=req.args, array=array,
                             token=req.token)
        eta = None
        if command.eta_s is not None:
            with contextlib.suppress(Exception):
                eta = command.eta_s(sreq)
        entry = _Entry(command=req.command, waiters=[envelope])
        if not command.immediate:
            # immediate commands (quick and idempotent) are not remembered: the memory's
            # budget is kept for work that must not run twice
            self._memory[req.id] = entry
        # The handler's first step runs now.  If it finishes without suspending, its final
        # reply is already on the wire and serves as the ack (one message saved); otherwise
        # the ack goes out now, before the reply can.  Immediate commands never send an ack.
        entry.task = _start(self._run(entry, command, sreq))
        if entry.task is not None and not command.immediate and entry.reply is None:
            ack = _encode_ack(req.id, req.command, eta)
            try:
                self._send(envelope, ack)
            except zmq.ZMQError as exc:
                self.log.warning("send_failed", error=str(exc))

    async def _run(self, entry: _Entry, command: Command, req: ServerRequest) -> None:
        log = self.log
        ids = {"request_id": req.id, "command": req.command}   # bound per line: cheap path
        self.runs[req.command] += 1
        try:
            value = await command.handler(req)
            if isinstance(value, Result):
                frames = _encode_reply(req.id, value.value, value.array)
            else:
                frames = _encode_reply(req.id, value)
        except asyncio.CancelledError:
            frames = encode(ReplyHeader(id=req.id, ok=False, error=ErrorInfo(
                code=ABORTED, message=f"{req.command} aborted")))
            log.info("request_aborted", **ids)
        except CommandError as exc:
            frames = encode(ReplyHeader(id=req.id, ok=False,
                                        error=ErrorInfo(code=exc.code, message=exc.message)))
            log.warning("request_failed", code=exc.code, reason=exc.message, **ids)
        except (ValueError, TypeError, ValidationError) as exc:
            msg = _summary(exc) if isinstance(exc, ValidationError) else str(exc)
            frames = encode(ReplyHeader(id=req.id, ok=False,
                                        error=ErrorInfo(code=INVALID_ARGUMENT, message=msg)))
            log.warning("request_invalid", reason=msg, **ids)
        except Exception as exc:
            frames = encode(ReplyHeader(id=req.id, ok=False, error=ErrorInfo(
                code=INTERNAL, message=f"{type(exc).__name__}: {exc}")))
            log.exception("request_crashed", **ids)
        entry.reply = frames
        entry.task = None
        waiters, entry.waiters = entry.waiters, []
        if self.drop_replies.get(req.command, 0) > 0:
            self.drop_replies[req.command] -= 1
            log.warning("reply_dropped_by_fault_injection", **ids)
        else:
            for env in waiters:
                try:
                    self._send(env, frames)
                except zmq.ZMQError as exc:
                    log.warning("send_failed", error=str(exc), **ids)
        # bookkeeping after the send: the reply is what the peer is waiting for
        if self._memory.get(req.id) is entry:
            entry.nbytes = sum(_nbytes(f) for f in frames)
            self._stored_bytes += entry.nbytes
        self._evict()

    def _evict(self) -> None:
        """Forget the oldest finished requests beyond the count and byte budgets."""
        while len(self._memory) > self.memory_size or self._stored_bytes > self.memory_bytes:
            victim = next((k for k, e in self._memory.items() if e.reply is not None), None)
            if victim is None:
                return
            self._stored_bytes -= self._memory.pop(victim).nbytes


_BATCH = 64   # messages handled per reader callback before yielding to other tasks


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


def _nbytes(part: Part) -> int:
    if isinstance(part, np.ndarray):
        return int(part.nbytes)
    if isinstance(part, zmq.Frame):
        return len(part)
    return memoryview(part).nbytes


# --------------------------------------------------------------------------------------------
# Client side


@dataclass
class Reply:
    """A successful final reply."""

    id: str
    result: Any
    array: np.ndarray | None = None
    attempts: int = 1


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
        hwm: int = DEFAULT_HWM,
        token: str | None = None,
    ) -> None:
        self.endpoint = endpoint
        self.name = name
        self.timeout_s = timeout_s
        self.retries = retries
        self.context = context or zmq.asyncio.Context.instance()
        self.max_message_bytes = max_message_bytes
        self.hwm = hwm
        self.token = token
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
            configure_socket(sock, max_message_bytes=self.max_message_bytes, hwm=self.hwm)
            sock.connect(self.endpoint)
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
            events = _backend_get(sock, _EVENTS)
            if events & _POLLOUT and self._writable:
                for fut in self._writable:
                    if not fut.done():
                        fut.set_result(None)
                self._writable.clear()
            if not events & _POLLIN:
                return
            try:
                frames = _recv_parts(sock)
            except zmq.Again:
                return
            self._route(frames)

    def _route(self, frames: list[zmq.Frame]) -> None:
        try:
            header, array = decode_server_message(frames)
        except ProtocolError as exc:
            self.log.warning("bad_reply", code=exc.code, reason=exc.message)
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
                pending.deadline = max(pending.deadline, self._loop.time()
                                       + (header.eta_s or 0.0) + pending.timeout_s)
        elif not pending.reply.done():
            pending.acked_ever = True
            pending.reply.set_result((header, array))

    def _send(self, frames: list[Part]) -> bool:
        """One non-blocking send; False at the high-water mark."""
        sock = self._ensure()
        try:
            _send_parts(sock, frames)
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
        ProtocolError.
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
                                     attempts=attempt)
                    assert header.error is not None
                    cls = InstrumentAborted if header.error.code == ABORTED else RemoteError
                    raise cls(self.name, self.endpoint, command, header.error.code,
                              header.error.message)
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
