"""qacitsd.runtime.logs: one JSON event per line, a console on a TTY, no secrets, bound ids."""

from __future__ import annotations

import io
import json

from qacitsd.runtime import logs


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_json_lines_with_level_event_and_bound_ids() -> None:
    out = io.StringIO()
    logs.configure_logging("info", out)
    logs.get_logger("t", request_id="r-1").bind(sequence_id="s-1").info("frame_done", frame=3)
    logs.get_logger("t").debug("hidden")
    lines = out.getvalue().splitlines()
    assert len(lines) == 1
    event = json.loads(lines[0])
    assert event["event"] == "frame_done" and event["level"] == "info"
    assert event["request_id"] == "r-1" and event["sequence_id"] == "s-1" and event["frame"] == 3


def test_secrets_never_reach_a_line() -> None:
    out = io.StringIO()
    logs.configure_logging("info", out)
    logs.get_logger("t").info("command", token="alice@host/0d5c", curve_secret_key="s3cr3t",
                              client="alice@host")
    text = out.getvalue()
    assert "0d5c" not in text and "s3cr3t" not in text and "alice@host" in text
    assert json.loads(text)["token"] == logs.REDACTED


def test_a_tty_gets_a_console_rendering() -> None:
    out = _Tty()
    logs.configure_logging("info", out)
    logs.get_logger("t").info("ready", port=5570)
    text = out.getvalue()
    assert "ready" in text and "port=5570" in text
    assert not text.lstrip().startswith("{")
    logs.configure_logging("info")   # back to JSON on stderr for the other tests


def test_every_string_of_a_line_is_cut_to_512_characters() -> None:
    out = io.StringIO()
    logs.configure_logging("info", out)
    big = "x" * 1_000_000
    logs.get_logger("t").warning("abort_requested", reason=big, params={big: [big, {"k": big}]},
                                 **{big: 1})
    line = out.getvalue()
    assert len(line) < 4 * logs.MAX_STRING_CHARS + 1000, len(line)
    event = json.loads(line)
    assert event["reason"].startswith("x" * logs.MAX_STRING_CHARS)
    assert event["reason"].endswith(f"(+{1_000_000 - logs.MAX_STRING_CHARS} chars)")


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_marked_events_pass_a_burst_then_are_counted_and_reported() -> None:
    out, clock = io.StringIO(), _Clock()
    limiter = logs.RateLimiter(window_s=10.0, burst=10, clock=clock)
    logs.configure_logging("info", out, limiter=limiter)
    log = logs.get_logger("t")
    for i in range(1000):
        log.warning("curve_denied", n=i, rate_limit=True)
        log.info("unmarked", n=i)      # never limited
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    denied = [e for e in lines if e["event"] == "curve_denied"]
    assert [e["n"] for e in denied] == list(range(10))
    assert sum(e["event"] == "unmarked" for e in lines) == 1000
    assert all("rate_limit" not in e for e in lines)
    clock.now = 10.5
    assert limiter.flush() == 1
    report = json.loads(out.getvalue().splitlines()[-1])
    assert report["event"] == "log_suppressed"
    assert report["suppressed_event"] == "curve_denied" and report["suppressed"] == 990
    assert report["passed"] == 10
    # a new window lets a burst through again
    log.warning("curve_denied", n=1000, rate_limit=True)
    assert json.loads(out.getvalue().splitlines()[-1])["n"] == 1000
    logs.configure_logging("info", limiter=logs.RateLimiter())


def test_the_limiter_tracks_a_bounded_number_of_keys() -> None:
    out, clock = io.StringIO(), _Clock()
    limiter = logs.RateLimiter(window_s=10.0, burst=1, max_keys=4, clock=clock)
    logs.configure_logging("info", out, limiter=limiter)
    for i in range(1000):   # a peer that picks a new key each time shares one window
        logs.get_logger("t").warning("refused", rate_limit=f"key-{i}")
    assert len(out.getvalue().splitlines()) == 4 + 1
    assert len(limiter._windows) == 5
    logs.configure_logging("info", limiter=logs.RateLimiter())
