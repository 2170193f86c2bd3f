"""Asyncio client of the daemon's command protocol and telemetry, and the observer's client token.

Requests go through `instruments.zmq_client.RequestClient` (the one DEALER client of the house:
timeouts, acks, lazy pirate).  What it reports is sorted into the three cases a caller must tell
apart: no ack (`DaemonUnreachable`: the daemon is down or wedged), an ack but no final reply in
time (`DaemonTimeout`: the work is in progress), and an error reply (`DaemonError`).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import pwd
import re
import socket
import stat
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import zmq
import zmq.asyncio

from instruments.errors import InstrumentTimeout, ProtocolError, RemoteError
from instruments.wire import (
    DEFAULT_HWM,
    DEFAULT_MAX_MESSAGE_BYTES,
    configure_socket,
    decode_event,
    is_endpoint,
)
from instruments.zmq_client import RequestClient
from instruments.zmq_curve import SECRET_SUFFIX, CurveClient
from qacitsd.events import TELEMETRY_PREFIX
from qacitsd.runtime.logs import get_logger
from qacitsd.runtime.paths import RuntimeDirError, private_dir, runtime_dir

DEFAULT_TIMEOUT_S = 5.0


# Re-sent under the same id after a timeout: asking twice changes nothing, and a live daemon's
# request memory answers a repeat from memory anyway.  The rest (start, calibrate, set,
# offset, …) is sent once: a daemon restarted in between has forgotten the id and would run
# the work a second time (an offset would move the telescope twice).
RETRYABLE = frozenset({"ping", "status", "get", "pause", "resume", "stop", "abort"})

_TOPIC_KEY = re.compile(r"[a-z][a-z0-9_]{0,63}")


# --------------------------------------------------------------------------------------------
# Errors


class DaemonClientError(Exception):
    """A request to qacitsd that did not succeed; names the endpoint and the command."""

    def __init__(self, message: str, *, endpoint: str = "", command: str = "") -> None:
        super().__init__(message)
        self.message = message
        self.endpoint = endpoint
        self.command = command


class DaemonUnreachable(DaemonClientError):  # noqa: N818 (the protocol's word for it)
    """No acknowledgement in time: the daemon is down, wedged, or not at that endpoint."""


class DaemonTimeout(DaemonClientError):  # noqa: N818
    """The daemon acknowledged the request but sent no final reply in time: work in progress."""


class DaemonError(DaemonClientError):
    """The daemon answered with an error reply `{code, message}`."""

    def __init__(self, code: str, message: str, *, endpoint: str = "",
                 command: str = "") -> None:
        super().__init__(message, endpoint=endpoint, command=command)
        self.code = code

    def __str__(self) -> str:
        return f"[{self.code}] {self.message}"


class TokenError(OSError):
    """The client token's runtime directory or file cannot be used safely."""


# --------------------------------------------------------------------------------------------
# Requests and telemetry


def _checked_endpoint(endpoint: str) -> str:
    if not is_endpoint(endpoint):
        raise ValueError(f"endpoint {endpoint!r} must start with tcp://, ipc:// or inproc://")
    return endpoint


def topic_prefix(topic: str) -> str:
    """The SUB prefix of a telemetry topic: `state` or `qacits.state.` → `qacits.state.`."""
    key = topic_key(topic)
    if _TOPIC_KEY.fullmatch(key) is None:
        raise ValueError(f"telemetry topic {topic!r} is not a topic key like 'state' or 'frame'")
    return f"{TELEMETRY_PREFIX}{key}."


def topic_key(topic: str) -> str:
    """The short key of a telemetry topic: `qacits.frame.` → `frame` (others unchanged)."""
    if topic.startswith(TELEMETRY_PREFIX):
        topic = topic[len(TELEMETRY_PREFIX):]
    return topic[:-1] if topic.endswith(".") else topic


class Subscription:
    """A SUB socket on the daemon's telemetry; an async iterator of (topic key, data).

    The socket connects and subscribes when the object is made, so a caller can subscribe
    first and then ask `status` for the snapshot without missing what happens in between.
    Malformed messages are counted in `bad_messages` and skipped.  Payloads (a frame's pixels)
    are dropped: telemetry consumers get the JSON data only.
    """

    def __init__(self, endpoint: str, topics: Iterable[str] | None = None, *,
                 context: zmq.Context[Any] | None = None, hwm: int = DEFAULT_HWM,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 curve: CurveClient | None = None) -> None:
        self.endpoint = _checked_endpoint(endpoint)
        wanted = list(topics or [])
        self.prefixes = sorted({topic_prefix(t) for t in wanted}) or [TELEMETRY_PREFIX]
        self.bad_messages = 0
        self.log = get_logger("qacitsd.client.telemetry", endpoint=endpoint)
        self._socket = zmq.asyncio.Socket(context or zmq.asyncio.Context.instance(), zmq.SUB)
        try:
            # bounded: a slow consumer loses the oldest telemetry, never the daemon's memory
            configure_socket(self._socket, max_message_bytes=max_message_bytes, hwm=hwm)
            if curve is not None:
                curve.apply(self._socket)
            for prefix in self.prefixes:
                self._socket.setsockopt(zmq.SUBSCRIBE, prefix.encode())
            self._socket.connect(endpoint)
        except zmq.ZMQError as exc:
            self._socket.close(0)
            raise ValueError(f"cannot connect to telemetry endpoint {endpoint!r}: {exc}") from exc

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> tuple[str, dict[str, Any]]:
        """The next well-formed event as (topic key, data)."""
        while True:
            if self._socket.closed:
                raise StopAsyncIteration
            try:
                frames = await self._socket.recv_multipart(copy=False)
            except zmq.ZMQError as exc:
                if self._socket.closed:
                    raise StopAsyncIteration from None
                raise DaemonUnreachable(f"telemetry socket failed: {exc}",
                                        endpoint=self.endpoint) from exc
            try:
                header, _pixels = decode_event(frames)
            except ProtocolError as exc:
                self.bad_messages += 1
                self.log.warning("bad_event", code=exc.code, reason=exc.message)
                continue
            return topic_key(header.topic), header.data

    async def next(self, timeout_s: float | None = None) -> tuple[str, dict[str, Any]] | None:
        """The next event, or None when nothing arrived within `timeout_s` (None: wait)."""
        if timeout_s is None:
            return await self.__anext__()
        try:
            # a cancelled receive leaves the message queued: nothing is lost by timing out
            return await asyncio.wait_for(self.__anext__(), timeout_s)
        except TimeoutError:
            return None

    def close(self) -> None:
        """Close the socket; iteration stops."""
        if not self._socket.closed:
            self._socket.close(0)

    async def __aenter__(self) -> Subscription:
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        self.close()


class DaemonClient:
    """The daemon's command client: one request at a time or many, each with a timeout."""

    def __init__(
        self,
        endpoint: str,
        *,
        token: str,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retries: int = 1,
        telemetry_endpoint: str | None = None,
        context: zmq.Context[Any] | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        hwm: int = DEFAULT_HWM,
        curve: CurveClient | None = None,
    ) -> None:
        if not (timeout_s > 0):
            raise ValueError(f"timeout_s must be positive, got {timeout_s!r}")
        self.endpoint = _checked_endpoint(endpoint)
        self.telemetry_endpoint = telemetry_endpoint
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.context = context or zmq.asyncio.Context.instance()
        self.max_message_bytes = max_message_bytes
        self.hwm = hwm
        # a daemon with [auth] curve: a wrong or unknown key is never refused with a reply
        # (the handshake fails silently), so it reads as DaemonUnreachable
        self.curve = curve
        self._requests = RequestClient(endpoint, name="qacitsd", timeout_s=self.timeout_s,
                                       retries=self.retries, context=self.context,
                                       max_message_bytes=max_message_bytes, hwm=hwm,
                                       token=token, curve=curve)

    async def request(self, command: str, args: Mapping[str, Any] | None = None, *,
                      timeout_s: float | None = None) -> dict[str, Any]:
        """Send one command and return its result; raises DaemonUnreachable, DaemonTimeout or
        DaemonError (ValueError for a command name or arguments that cannot be encoded)."""
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        retries = self.retries if command in RETRYABLE else 0
        try:
            reply = await self._requests.request(command, args, timeout_s=timeout,
                                                 retries=retries)
        except InstrumentTimeout as exc:
            # the ack is the daemon's proof of life: without one it is down, with one it works
            cls = DaemonTimeout if exc.acked else DaemonUnreachable
            what = ("acknowledged but no final reply (work in progress)" if exc.acked
                    else "no acknowledgement (daemon down or unreachable)")
            raise cls(f"qacitsd ({self.endpoint}): {command!r} timed out after {timeout:g} s "
                      f"x {exc.attempts} attempt(s): {what}",
                      endpoint=self.endpoint, command=command) from exc
        except RemoteError as exc:
            raise DaemonError(exc.code, exc.message, endpoint=self.endpoint,
                              command=command) from exc
        except ProtocolError as exc:
            raise DaemonError(exc.code, exc.message, endpoint=self.endpoint,
                              command=command) from exc
        except zmq.ZMQError as exc:
            # e.g. an endpoint libzmq cannot parse: the request never left
            raise ValueError(f"cannot connect to {self.endpoint!r}: {exc}") from exc
        result = reply.result
        if result is None:
            return {}
        return result if isinstance(result, dict) else {"result": result}

    def subscribe(self, topics: Iterable[str] | None = None, *,
                  endpoint: str | None = None) -> Subscription:
        """Telemetry as an async iterator of (topic key, data); `topics` are keys like
        'state' or 'frame' (default: all); `endpoint` defaults to `telemetry_endpoint`."""
        where = endpoint or self.telemetry_endpoint
        if where is None:
            raise ValueError("no telemetry endpoint given")
        return Subscription(where, topics, context=self.context, hwm=self.hwm,
                            max_message_bytes=self.max_message_bytes, curve=self.curve)

    def close(self) -> None:
        """Close the command socket; requests still in flight time out."""
        self._requests.close()

    async def __aenter__(self) -> DaemonClient:
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# The client token: one per observer@host, shared by every command of one observer
#
# Without CURVE the daemon names a caller by what its token claims: `observer@host`, the
# observer from $QACITS_OBSERVER (two people on one instrument account set it each), else
# $USER, else the login name.  With CURVE it names the caller by its key, whatever the token
# says.  The token lives in runtime_dir(): $XDG_RUNTIME_DIR/qacits/token, else
# /tmp/qacits-<uid>/token (mode 0600 in a 0700 directory); an observer named by
# $QACITS_OBSERVER has its own file, token.<observer>.

_SAFE = re.compile(r"[^A-Za-z0-9._-]")
_TOKEN = re.compile(r"[\x21-\x7e]{1,256}")   # printable ASCII, no spaces; the wire's 256 limit
TOKEN_FILE = "token"
OBSERVER_ENV = "QACITS_OBSERVER"
# the daemon's identity pattern (qacitsd.core.lock.IDENTITY), for the observer's part
_OBSERVER = re.compile(r"[A-Za-z0-9._-]{1,64}")


def client_identity(environ: Mapping[str, str] | None = None) -> str:
    """Who this client is, as the daemon's lock reports it without CURVE: "observer@host"."""
    host = socket.gethostname() or "localhost"
    return f"{observer_name(environ)}@{_SAFE.sub('_', host)[:63] or 'localhost'}"


def observer_name(environ: Mapping[str, str] | None = None) -> str:
    """$QACITS_OBSERVER, else $USER, else the login name; TokenError when $QACITS_OBSERVER
    holds anything but letters, digits and . _ - (a login name is made safe instead)."""
    env = os.environ if environ is None else environ
    named = env.get(OBSERVER_ENV, "")
    if named:
        if _OBSERVER.fullmatch(named) is None:
            raise TokenError(f"${OBSERVER_ENV}={named[:64]!r}: an observer's name holds only "
                             "letters, digits and . _ - (at most 64)")
        return named
    return user_name(env)


def user_name(environ: Mapping[str, str] | None = None) -> str:
    """This user's name: $USER, else the login name (made file-name-safe)."""
    env = os.environ if environ is None else environ
    user = env.get("USER", "")
    if not user:
        try:
            user = pwd.getpwuid(os.getuid()).pw_name
        except KeyError:   # a uid without a passwd entry (containers)
            user = f"uid{os.getuid()}"
    return _SAFE.sub("_", user)[:64] or f"uid{os.getuid()}"


def curve_key_dir() -> Path:
    """Where `qacits keys` writes this user's CURVE key pair: ~/.config/qacits/curve."""
    config = os.environ.get("XDG_CONFIG_HOME", "")
    base = Path(config) if config and os.path.isabs(config) else Path.home() / ".config"
    return base / "qacits" / "curve"


def curve_key_path(environ: Mapping[str, str] | None = None) -> Path:
    """This client's CURVE secret key file: $QACITS_CURVE_KEY, else the one `qacits keys`
    writes (~/.config/qacits/curve/<user>.key_secret)."""
    env = os.environ if environ is None else environ
    named = env.get("QACITS_CURVE_KEY", "")
    return Path(named).expanduser() if named else curve_key_dir() / f"{user_name()}{SECRET_SUFFIX}"


def token_dir(environ: Mapping[str, str] | None = None) -> Path:
    """$XDG_RUNTIME_DIR/qacits when that is an absolute existing directory, else
    /tmp/qacits-<uid> (runtime_dir(): the daemon's default ipc sockets are there too)."""
    return runtime_dir(environ)


def token_path(environ: Mapping[str, str] | None = None) -> Path:
    """Where the client token is kept: `token`, or `token.<observer>` for $QACITS_OBSERVER."""
    env = os.environ if environ is None else environ
    name = TOKEN_FILE if not env.get(OBSERVER_ENV) else f"{TOKEN_FILE}.{observer_name(env)}"
    return token_dir(env) / name


def client_token(environ: Mapping[str, str] | None = None) -> str:
    """This observer@host's client token, created once (random) and kept in the runtime
    directory (file mode 0600 in a 0700 directory); raises TokenError when that cannot be
    done safely or the observer's name is not a valid one."""
    path = token_path(environ)
    directory = path.parent
    try:
        private_dir(directory)
    except RuntimeDirError as exc:
        raise TokenError(f"token directory {exc}") from None
    prefix = client_identity(environ) + "/"
    existing = _read_token(path)
    if existing is not None and existing.startswith(prefix):
        return existing
    # none yet, unreadable, or another identity's (the host was renamed): make a fresh one
    _publish(path, f"{prefix}{uuid.uuid4()}", replace=existing is not None or path.exists())
    token = _read_token(path)   # a concurrent first run may have won the race: use its token
    if token is None:
        raise TokenError(f"client token {path} could not be written")
    return token


def _read_token(path: Path) -> str | None:
    """The token in `path`, or None when there is none or it is not a valid token."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise TokenError(f"client token {path}: {exc.strerror}") from exc
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid():
            raise TokenError(f"client token {path} is not a regular file of this user")
        if stat.S_IMODE(st.st_mode) != 0o600:
            os.fchmod(fd, 0o600)
        raw = os.read(fd, 1024)
    finally:
        os.close(fd)
    try:
        token = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        return None
    return token if _TOKEN.fullmatch(token) else None


def _publish(path: Path, token: str, *, replace: bool) -> None:
    """Write `token` to `path` atomically: readers see the whole token or none."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC,
                 0o600)
    try:
        os.fchmod(fd, 0o600)   # exact, whatever the umask
        os.write(fd, (token + "\n").encode("ascii"))
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        if replace:
            os.replace(tmp, path)
        else:
            # link, not rename: of two first runs at once, exactly one token wins
            with contextlib.suppress(FileExistsError):
                os.link(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
