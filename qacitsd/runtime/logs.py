"""Structured logging (structlog) shared by every process: JSON lines, or a console when a TTY.

Every line is bounded: strings (values and keys, nested too) are cut to `MAX_STRING_CHARS`, so
a client that sends a megabyte of text cannot make a megabyte of log.  Events that a peer can
repeat at will (refused requests, denied handshakes, malformed messages) are marked by their
emitter with ``rate_limit=True`` (or a string key grouping several events); the `RateLimiter`
processor lets a burst of each through per window and counts the rest, which a
`log_suppressed` line reports once the window is over.  The marker is a plain field, so the
emitters (`instruments` among them) need nothing from this module.
"""

from __future__ import annotations

import logging
import re
import sys
import threading
import time
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass
from typing import Any, TextIO

import structlog

_configured = False

# Values under these keys never reach a log line (client tokens stand for a user's control of
# the telescope; CURVE secret keys for a server's identity).
_SECRET_KEY = re.compile(r"(secret|token|password|private)", re.IGNORECASE)
REDACTED = "<redacted>"

# A logged string (value or key) is cut to this many characters; a traceback gets more room.
MAX_STRING_CHARS = 512
MAX_EXCEPTION_CHARS = 8192
MAX_ITEMS = 64          # a logged list or mapping keeps this many items
MAX_DEPTH = 6           # and this much nesting

# Rate limiting: per key, a burst of RATE_BURST events per RATE_WINDOW_S passes; the rest is
# counted.  At most RATE_MAX_KEYS keys are tracked (beyond that, one shared key).
RATE_LIMIT_FIELD = "rate_limit"
RATE_WINDOW_S = 10.0
RATE_BURST = 10
RATE_MAX_KEYS = 256


def redact_secrets(_logger: Any, _method: str, event: MutableMapping[str, Any]
                   ) -> MutableMapping[str, Any]:
    """structlog processor: replace the value of any secret-looking key."""
    for key in list(event):
        if _SECRET_KEY.search(key):
            event[key] = REDACTED
    return event


def cut(text: str, limit: int = MAX_STRING_CHARS) -> str:
    """`text` if short enough, else its first `limit` characters and how many were cut."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}…(+{len(text) - limit} chars)"


def _bounded(value: Any, depth: int) -> Any:
    if isinstance(value, str):
        return cut(value)
    if isinstance(value, bytes | bytearray | memoryview):
        raw = bytes(value[:MAX_STRING_CHARS])
        return cut(raw.decode("ascii", "backslashreplace")) + (
            f"…(+{len(value) - MAX_STRING_CHARS} bytes)" if len(value) > MAX_STRING_CHARS
            else "")
    if isinstance(value, dict):
        if depth >= MAX_DEPTH:
            return cut(repr(value))
        items = list(value.items())
        out = {cut(str(k)): _bounded(v, depth + 1) for k, v in items[:MAX_ITEMS]}
        if len(items) > MAX_ITEMS:
            out["…"] = f"+{len(items) - MAX_ITEMS} items"
        return out
    if isinstance(value, list | tuple | set | frozenset):
        if depth >= MAX_DEPTH:
            return cut(repr(value))
        seq = list(value)
        bounded = [_bounded(v, depth + 1) for v in seq[:MAX_ITEMS]]
        if len(seq) > MAX_ITEMS:
            bounded.append(f"…+{len(seq) - MAX_ITEMS} items")
        return bounded
    return value


def bound_strings(_logger: Any, _method: str, event: MutableMapping[str, Any]
                  ) -> MutableMapping[str, Any]:
    """structlog processor: every string, key and collection of the event cut to size."""
    for key in list(event):
        value = event[key]
        if key == "exception" and isinstance(value, str):
            event[key] = cut(value, MAX_EXCEPTION_CHARS)
            continue
        short = cut(key) if len(key) > MAX_STRING_CHARS else key
        if short != key:
            del event[key]
        event[short] = _bounded(value, 0)
    return event


@dataclass
class _Window:
    started_s: float
    passed: int = 0
    suppressed: int = 0
    logger: str = ""
    event: str = ""
    level: str = "warning"


class RateLimiter:
    """structlog processor: marked events pass `burst` times per `window_s` and key; the rest
    are dropped and counted, and reported by one `log_suppressed` line per key and window.

    The report goes out when the window is over: at the next log line of any kind, or when
    `flush()` is called (the daemon's heartbeat and the simulator's loop call it), so a burst
    that simply stops is reported too.
    """

    def __init__(self, *, window_s: float = RATE_WINDOW_S, burst: int = RATE_BURST,
                 max_keys: int = RATE_MAX_KEYS,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.window_s = window_s
        self.burst = burst
        self.max_keys = max_keys
        self.clock = clock
        self.suppressed_total = 0
        self._windows: dict[tuple[str, str], _Window] = {}
        self._lock = threading.Lock()      # archive and estimator threads log too
        self._reporting = threading.local()
        self._report: Callable[[dict[str, Any]], None] | None = None
        self._next_check_s = 0.0

    def bind_reporter(self, report: Callable[[dict[str, Any]], None]) -> None:
        """Where `log_suppressed` lines go (configure_logging wires a logger here)."""
        self._report = report

    def __call__(self, logger: Any, method: str, event: MutableMapping[str, Any]
                 ) -> MutableMapping[str, Any]:
        marker = event.pop(RATE_LIMIT_FIELD, None)
        if getattr(self._reporting, "active", False):
            return event
        now = self.clock()
        if now >= self._next_check_s:
            self.flush(now)
        if not marker:
            return event
        name = str(event.get("logger", ""))
        what = marker if isinstance(marker, str) else str(event.get("event", ""))
        key = (name, what)
        with self._lock:
            window = self._windows.get(key)
            if window is None:
                if len(self._windows) >= self.max_keys:
                    key = ("", "other")
                    window = self._windows.get(key)
                if window is None:
                    window = _Window(now, logger=key[0], event=key[1], level=method)
                    self._windows[key] = window
            if window.passed < self.burst:
                window.passed += 1
                return event
            window.suppressed += 1
            self.suppressed_total += 1
        raise structlog.DropEvent

    def flush(self, now: float | None = None) -> int:
        """Report and forget every window that is over; returns how many were reported."""
        now = self.clock() if now is None else now
        self._next_check_s = now + min(1.0, self.window_s)
        with self._lock:
            done = [(k, w) for k, w in self._windows.items() if now - w.started_s >= self.window_s]
            for key, _ in done:
                del self._windows[key]
        reports = [w for _, w in done if w.suppressed]
        if reports and self._report is not None:
            self._reporting.active = True
            try:
                for w in reports:
                    self._report({"suppressed_event": w.event, "suppressed_logger": w.logger,
                                  "suppressed": w.suppressed, "passed": w.passed,
                                  "window_s": round(now - w.started_s, 3),
                                  "level_of_suppressed": w.level})
            finally:
                self._reporting.active = False
        return len(reports)


_limiter = RateLimiter()


def rate_limiter() -> RateLimiter:
    """The process's rate limiter (for `flush()`, and tests)."""
    return _limiter


def flush_suppressed() -> int:
    """Report the counts of rate-limited events whose window is over (call it periodically)."""
    return _limiter.flush()


def configure_logging(level: str = "info", stream: TextIO | None = None, *,
                      console: bool | None = None,
                      limiter: RateLimiter | None = None) -> None:
    """structlog events to `stream` (stderr): one JSON object per line (journald keeps it),
    or a human-readable console rendering when `console` (default: the stream is a TTY).
    Strings are bounded and marked events rate-limited (`limiter`, default the process's)."""
    global _configured, _limiter
    numeric = logging.getLevelName(level.upper())
    if not isinstance(numeric, int):
        raise ValueError(f"unknown log level {level!r}")
    out = stream or sys.stderr
    if console is None:
        console = bool(getattr(out, "isatty", lambda: False)())
    renderer: Any = (structlog.dev.ConsoleRenderer(colors=False) if console
                     else structlog.processors.JSONRenderer())
    if limiter is not None:
        _limiter = limiter
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            _limiter,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            redact_secrets,
            structlog.processors.format_exc_info,
            bound_strings,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(numeric),
        logger_factory=structlog.PrintLoggerFactory(out),
        cache_logger_on_first_use=False,
    )
    reporter = structlog.get_logger("qacitsd.runtime.logs").bind(logger="qacitsd.runtime.logs")
    _limiter.bind_reporter(lambda fields: reporter.warning("log_suppressed", **fields))
    _configured = True


def bind(**context: Any) -> None:
    """Bind context (sequence, frame, request ids) to every log line of this task from now."""
    structlog.contextvars.bind_contextvars(**context)


def get_logger(name: str, **bound: Any) -> structlog.typing.FilteringBoundLogger:
    """A logger with `name` and any context (sequence, frame, request ids) bound."""
    if not _configured:
        configure_logging()
    return structlog.get_logger(name).bind(logger=name, **bound)
