"""Message framing, schemas and versioning shared by every ZeroMQ socket of the project.

A message is ``[topic (PUB only)] [tag/version] [JSON header] [optional raw array payload]``,
ROUTER envelopes aside.  Headers are pydantic models; the payload is C-order array data whose
dtype (with byte order), shape and length the header states.  Never pickle.

Requests (DEALER → ROUTER) carry a random UUID4 id, a command and arguments.  The server
acknowledges at once, then sends one final reply (`ok` + result, or an error {code, message}).
`instruments.zmq_server.RequestServer` remembers recent ids so a re-sent request never runs
twice; `instruments.zmq_client.RequestClient` times out, rebuilds its socket (lazy pirate) and
re-sends under the same id.  This module holds what both ends share: schemas, encoding and
decoding, and the non-blocking socket calls.

Every ack and reply a server sends carries its `boot_id`, a UUID drawn when the server process
started: a client that sees it change knows the server restarted and forgot its state.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

import numpy as np
import pydantic_core
import zmq
import zmq.backend
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from instruments.errors import ProtocolError

PROTOCOL_TAG = "QACITS"
PROTOCOL_VERSION = 1

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
DEFAULT_MAX_HEADER_BYTES = 1024 * 1024
DEFAULT_HWM = 100
DEFAULT_REQUEST_MEMORY = 1024
DEFAULT_MEMORY_BYTES = 64 * 1024 * 1024   # 16 full frames
# ids (with a digest of command and arguments) remembered beyond the stored replies: immediate
# commands and forgotten requests, so a re-used id with other arguments is still refused
DEFAULT_ID_MEMORY = 16 * DEFAULT_REQUEST_MEMORY
# pydantic-core's JSON parser refuses documents nested deeper than this (json_invalid:
# "recursion limit exceeded"); it is not configurable, so tests pin it
JSON_DEPTH_LIMIT = 200
# how much of a rejected header the id guess looks at (the id comes first in sane encoders)
GUESS_ID_BYTES = 16384
# An array header may announce at most this many elements (zero-length dimensions count as
# one): numpy refuses shapes past ~2**63 bytes, even for an empty payload, with a ValueError
# that is not a protocol error.  2**40 elements is 4 TiB of float32, far beyond any frame.
MAX_ARRAY_ELEMENTS = 2**40
# An error reply's message is cut to this many characters: messages echo what they refuse
# (a repr doubles every backslash), and a reply must stay well inside the 1 MiB header limit
# of every client, or the client drops it and never learns why it was refused.
MAX_ERROR_MESSAGE_CHARS = 8192
# A peer must finish the ZMTP greeting (and the CURVE handshake) within this, or be dropped:
# an anonymous client can hold an accepted connection, and its file descriptor, this long.
HANDSHAKE_IVL_MS = 2000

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
        with warnings.catch_warnings():   # e.g. "a" is a deprecated alias: refused below
            warnings.simplefilter("ignore")
            dt = np.dtype(value)
    except Exception as exc:   # numpy's string parser raises TypeError, ValueError and even
        # SyntaxError (", " goes to ast.literal_eval): each must be a validation error, never
        # an exception that escapes the decoder
        raise ValueError(f"unknown dtype {value!r}") from exc
    if dt.kind not in _ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise ValueError(f"dtype {value!r} not allowed (plain bool/int/uint/float/complex)")
    return dt.str


class ArraySpec(BaseModel):
    """Describes the raw payload frame: numpy dtype string (byte order explicit) and shape."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dtype: str = Field(max_length=16)
    shape: tuple[StrictInt, ...]   # strict: `true` and "2" are not dimensions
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
        if math.prod(max(n, 1) for n in value) > MAX_ARRAY_ELEMENTS:
            raise ValueError(f"shape {value} not allowed (more than 2**40 elements)")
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
    """Sent at once on receipt; `eta_s` is the server's guess of the wall time the work takes.

    `boot_id` (here and in every reply) is the server's start-up UUID.
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["ack"] = "ack"
    id: str
    command: str = ""
    # strict and finite: `true` is not a duration, and an infinite one would make a client
    # wait for ever
    eta_s: StrictFloat | None = Field(default=None, allow_inf_nan=False)
    boot_id: str | None = Field(default=None, max_length=64, pattern=UUID_PATTERN)


class ReplyHeader(BaseModel):
    """The final reply: ok with a result (and optional array), or an error."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["reply"] = "reply"
    id: str | None = None
    ok: StrictBool   # `1` or "true" is not a verdict
    result: Any = None
    error: ErrorInfo | None = None
    array: ArraySpec | None = None
    boot_id: str | None = Field(default=None, max_length=64, pattern=UUID_PATTERN)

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
    seq: StrictInt = 0
    data: dict[str, Any] = Field(default_factory=dict)
    array: ArraySpec | None = None


ServerMessage = Annotated[AckHeader | ReplyHeader, Field(discriminator="kind")]
_SERVER_MESSAGE: TypeAdapter[AckHeader | ReplyHeader] = TypeAdapter(ServerMessage)


# --------------------------------------------------------------------------------------------
# Framing helpers


# The transports every socket of the project may use (ZeroMQ endpoint schemes).
ENDPOINT_SCHEMES = ("tcp://", "ipc://", "inproc://")


def is_endpoint(value: object) -> bool:
    """Whether `value` is a string naming one of ENDPOINT_SCHEMES' transports."""
    return isinstance(value, str) and value.startswith(ENDPOINT_SCHEMES)


_LOOPBACK_HOSTS = frozenset({"localhost", "lo", "[::1]", "::1"})


def is_local_endpoint(endpoint: str) -> bool:
    """Whether only this machine can reach `endpoint`: tcp on a loopback address (127.x,
    ::1, localhost, the `lo` interface), ipc on a path (the filesystem's permissions decide
    who connects; an abstract `ipc://@name` has none) or inproc."""
    if endpoint.startswith("inproc://"):
        return True
    if endpoint.startswith("ipc://"):
        return not endpoint[len("ipc://"):].startswith("@")
    if not endpoint.startswith("tcp://"):
        return False
    where = endpoint[len("tcp://"):]
    # a connect endpoint may name a source ("tcp://src;dst"): the bound side is what counts
    where = where.rsplit(";", 1)[-1]
    host = where.rsplit(":", 1)[0] if ":" in where else where
    if host in _LOOPBACK_HOSTS:
        return True
    return re.fullmatch(r"127(\.\d{1,3}){3}", host) is not None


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


TAG = tag_frame()


def parse_tag(frame: bytes | memoryview) -> int:
    """Check the tag frame; return the version, or raise ProtocolError naming both versions."""
    raw = bytes(frame[:32])
    if raw == TAG:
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


def frame_bytes(frame: zmq.Frame | bytes | memoryview) -> bytes:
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
    try:
        return np.frombuffer(buf, dtype=np.dtype(spec.dtype)).reshape(spec.shape)
    except ValueError as exc:   # a spec built without validation (model_construct) only
        raise ProtocolError(BAD_MESSAGE, f"payload cannot take shape {spec.shape}: {exc}") \
            from None


Part = bytes | memoryview | np.ndarray | zmq.Frame


def encode(header: BaseModel, array: np.ndarray | None = None) -> list[Part]:
    """Frames [tag, header JSON, (payload)] of one message; the payload is not copied."""
    if array is None:
        return [TAG, header.model_dump_json(exclude_none=True).encode()]
    spec, arr = array_spec(array)
    header.array = spec  # type: ignore[attr-defined]  # every header kind has `array`
    return [TAG, header.model_dump_json(exclude_none=True).encode(), arr]


def _to_json(obj: Any) -> bytes:
    # the same rules as model_dump_json: NaN and infinities become null
    return pydantic_core.to_json(obj, inf_nan_mode="null")


def encode_reply(rid: str, result: Any, array: np.ndarray | None = None, *,
                 boot_id: str | None = None) -> list[Part]:
    """Frames of an ok final reply, serialized like `encode(ReplyHeader(...))` would."""
    # trusted outbound: a plain dict through pydantic's serializer skips building the model
    header: dict[str, Any] = {"kind": "reply", "id": rid, "ok": True}
    if result is not None:
        header["result"] = result
    if array is None:
        if boot_id is not None:
            header["boot_id"] = boot_id
        return [TAG, _to_json(header)]
    header["array"], arr = _wire_array(array)
    if boot_id is not None:
        header["boot_id"] = boot_id
    return [TAG, _to_json(header), arr]


def encode_error(rid: str | None, code: str, message: str, *,
                 boot_id: str | None = None) -> list[Part]:
    """Frames of an error final reply (`ok: false`, `error: {code, message}`).

    The message is cut to MAX_ERROR_MESSAGE_CHARS, so the reply always fits a client's limit.
    """
    header: dict[str, Any] = {"kind": "reply"}
    if rid is not None:
        header["id"] = rid
    header["ok"] = False
    header["error"] = {"code": code, "message": bounded_message(message)}
    if boot_id is not None:
        header["boot_id"] = boot_id
    return [TAG, _to_json(header)]


def bounded_message(message: str, limit: int = MAX_ERROR_MESSAGE_CHARS) -> str:
    """`message`, cut to `limit` characters with a note of how long it was."""
    if len(message) <= limit:
        return message
    return f"{message[:limit]}… (cut; {len(message)} characters in all)"


def encode_ack(rid: str, command: str, eta_s: float | None, *,
               boot_id: str | None = None) -> list[Part]:
    """Frames of an ack, serialized like `encode(AckHeader(...))` would."""
    header: dict[str, Any] = {"kind": "ack", "id": rid, "command": command}
    if eta_s is not None:
        header["eta_s"] = eta_s
    if boot_id is not None:
        header["boot_id"] = boot_id
    return [TAG, _to_json(header)]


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
        return rid, [TAG, _to_json(fields)]
    fields["array"], arr = _wire_array(array)
    if token is not None:
        fields["token"] = token
    return rid, [TAG, _to_json(fields), arr]


_COMMAND = re.compile(r"[a-z][a-z0-9_.]{0,63}")   # RequestHeader.command's pattern


_UUID = re.compile(UUID_PATTERN)


def _is_uuid(value: str) -> bool:
    return _UUID.fullmatch(value) is not None   # fullmatch: "$" alone allows a final "\n"


def encode_event(topic: str, data: Mapping[str, Any], *, seq: int = 0,
                 array: np.ndarray | None = None) -> list[Part]:
    """A PUB message: [topic, tag, header, (payload)]."""
    return [topic.encode(), *encode(EventHeader(topic=topic, seq=seq, data=dict(data)), array)]


def _check_header_size(frame: zmq.Frame | bytes, max_header_bytes: int) -> None:
    n = len(frame)
    if n > max_header_bytes:
        raise ProtocolError(TOO_LARGE, f"header is {n} bytes, limit {max_header_bytes}")


def decode_event(
    frames: Sequence[zmq.Frame | bytes], *, max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
) -> tuple[EventHeader, np.ndarray | None]:
    """Parse a SUB-received message [topic, tag, header, (payload)]."""
    if len(frames) not in (3, 4):
        raise ProtocolError(BAD_MESSAGE, f"event has {len(frames)} frames, expected 3 or 4")
    parse_tag(_buffer(frames[1]))
    _check_header_size(frames[2], max_header_bytes)
    try:
        header = EventHeader.model_validate_json(bytes(_buffer(frames[2])))
    except ValidationError as exc:
        raise ProtocolError(BAD_MESSAGE, f"bad event header: {validation_summary(exc)}") from None
    return header, decode_payload(header.array, frames[3:])


def decode_payload(spec: ArraySpec | None, rest: Sequence[zmq.Frame | bytes]) -> np.ndarray | None:
    if spec is None:
        if rest:
            raise ProtocolError(BAD_MESSAGE, "payload frame without an array spec in the header")
        return None
    if not rest:
        raise ProtocolError(BAD_MESSAGE, "header announces an array but no payload frame came")
    return decode_array(spec, rest[0])


def decode_server_message(
    frames: Sequence[zmq.Frame | bytes], *, max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
) -> tuple[AckHeader | ReplyHeader, np.ndarray | None]:
    """Parse what a DEALER receives: [tag, header, (payload)] → (ack or reply, array).

    The header is bounded in size (`max_header_bytes`) and, by pydantic's parser, in nesting
    depth (JSON_DEPTH_LIMIT): anything else is a ProtocolError, never a crash.
    """
    if len(frames) not in (2, 3):
        raise ProtocolError(BAD_MESSAGE, f"reply has {len(frames)} frames, expected 2 or 3")
    if frame_bytes(frames[0]) != TAG:   # the common case costs one comparison
        parse_tag(_buffer(frames[0]))
    _check_header_size(frames[1], max_header_bytes)
    try:
        header = _SERVER_MESSAGE.validate_json(frame_bytes(frames[1]))
    except ValidationError as exc:
        raise ProtocolError(BAD_MESSAGE, f"bad reply header: {validation_summary(exc)}") from None
    if isinstance(header, AckHeader):
        return header, None
    return header, decode_payload(header.array, frames[2:])


def validation_summary(exc: ValidationError) -> str:
    """The first three problems of a ValidationError, as `field: message; …`."""
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(x) for x in err.get("loc", ())) or "header"
        parts.append(f"{loc}: {err.get('msg')}")
    return "; ".join(parts)


def guess_id(raw: bytes | memoryview) -> str | None:
    """Best-effort id of a message we reject, so the error reply can be matched.

    Looks at the first GUESS_ID_BYTES bytes only (the cost is bounded whatever the header),
    never raises and never recurses: valid JSON goes through pydantic-core's parser (Rust,
    depth-limited); anything else (invalid, truncated or too deeply nested JSON) through a
    flat scan for a top-level `"id": "<string>"`.
    """
    head = bytes(raw[:GUESS_ID_BYTES])
    try:
        obj = pydantic_core.from_json(head)
    except Exception:  # invalid JSON of any kind (or too deep, or cut): fall back to the scan
        return _scan_top_level_id(head)
    rid = obj.get("id") if isinstance(obj, dict) else None
    return rid if isinstance(rid, str) and len(rid) <= 64 else None


# JSON strings (possessive: no backtracking on unterminated ones), structural characters, and
# a lone quote: the start of a string that never ends.  Without that last one, finditer would
# retry the failed string at every later quote (`"\"\"\"…`: each try runs to the end), which
# is quadratic: a second of CPU for 16 KiB.
_JSON_TOKEN = re.compile(rb'"(?:[^"\\]++|\\.)*+"|["{}\[\]:,]')


def _scan_top_level_id(raw: bytes) -> str | None:
    """The string value of key "id" in the outermost JSON object, by a flat token scan."""
    depth = 0
    expect_key = False   # at depth 1, right after "{" or ","
    key: bytes | None = None
    for match in _JSON_TOKEN.finditer(raw):
        tok = match.group()
        if tok == b'"':   # an unterminated string: everything after it is inside it
            return None
        c = tok[:1]
        if c in (b"{", b"["):
            if depth == 0 and c != b"{":
                return None
            depth += 1
            expect_key = depth == 1
            key = None
        elif c in (b"}", b"]"):
            depth -= 1
            if depth <= 0:
                return None
            key = None
        elif depth != 1:
            continue
        elif c == b",":
            expect_key, key = True, None
        elif c == b":":
            expect_key = False
        elif expect_key:
            key = tok
        elif key == b'"id"':
            value = tok[1:-1]
            if len(value) > 64 or b"\\" in value:
                return None
            try:
                return value.decode("ascii")
            except UnicodeDecodeError:
                return None
        else:
            key = None
    return None


def request_digest(command: str, args: Mapping[str, Any]) -> bytes:
    """What a re-send under the same id must repeat: a digest of command and arguments.

    Arguments are compared as canonical JSON (keys sorted, JSON types kept: `1`, `1.0` and
    `true` differ), so key order does not matter.
    """
    if not args:   # most requests (expose, ping, status) carry none: no serialization
        return command.encode()
    canon = json.dumps(args, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.blake2b(f"{command}\0{canon}".encode(), digest_size=16).digest()


# Plain ints and the backend's send/recv: pyzmq's IntFlag arithmetic and its sugar wrappers
# cost a few µs per call, and the hot path makes a dozen such calls per request.
EVENTS, POLLIN, POLLOUT = int(zmq.EVENTS), int(zmq.POLLIN), int(zmq.POLLOUT)
_NOBLOCK, _SNDMORE = int(zmq.NOBLOCK), int(zmq.SNDMORE)
_COPY_THRESHOLD = zmq.COPY_THRESHOLD
_backend_send: Any = zmq.backend.Socket.send
_backend_recv: Any = zmq.backend.Socket.recv
backend_get: Any = zmq.backend.Socket.get


def send_parts(sock: zmq.Socket[Any], parts: Sequence[Part]) -> None:
    """Non-blocking multipart send; arrays, frames and large parts go without a copy."""
    last = len(parts) - 1
    for i, part in enumerate(parts):
        # small bytes are copied anyway (pyzmq's copy threshold); saying so skips the check
        copy = type(part) is bytes and len(part) < _COPY_THRESHOLD
        _backend_send(sock, part, _NOBLOCK | _SNDMORE if i < last else _NOBLOCK, copy, False)


def recv_parts(sock: zmq.Socket[Any]) -> list[zmq.Frame]:
    """Non-blocking multipart receive as zmq.Frames (no copy); raises zmq.Again if empty."""
    frame = _backend_recv(sock, _NOBLOCK, False, False)
    frames = [frame]
    while frame.more:   # the frame knows; a RCVMORE getsockopt costs an enum lookup
        frame = _backend_recv(sock, _NOBLOCK, False, False)
        frames.append(frame)
    return frames


def has_input(sock: zmq.Socket[Any]) -> bool:
    return bool(backend_get(sock, EVENTS) & POLLIN)


def configure_socket(sock: zmq.Socket[Any], *, max_message_bytes: int, hwm: int) -> None:
    """Finite limits on every socket: max inbound frame size, high-water marks, no linger, and
    a short handshake: a peer that has not completed the ZMTP (and CURVE) handshake within
    HANDSHAKE_IVL_MS is dropped, so a connection that never speaks holds its file descriptor
    for 2 s, not libzmq's default 30 s."""
    sock.setsockopt(zmq.MAXMSGSIZE, int(max_message_bytes))
    sock.setsockopt(zmq.SNDHWM, int(hwm))
    sock.setsockopt(zmq.RCVHWM, int(hwm))
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.HANDSHAKE_IVL, HANDSHAKE_IVL_MS)
