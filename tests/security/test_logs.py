"""Issue 19 item 6 (and issue 15 item 5's log half): logs an attacker cannot flood — every
logged string cut to ≈ 512 characters, repeated events rate-limited with the count of what was
suppressed."""

from __future__ import annotations

import asyncio
import statistics
import time

import pytest
import zmq

from instruments import wire
from qacitsd.client import DaemonError
from tests.security.conftest import SecRig, exchange_batches, log_events, log_lines

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

MB = 1_000_000


async def test_a_megabyte_of_text_makes_no_megabyte_of_log(rig: SecRig) -> None:
    start = len(log_lines(rig.daemon))
    big = "x" * MB
    for command, args in (("abort", {"reason": big}),
                          ("set", {"params": {big: 1}}),
                          ("set", {"params": {"science.frames": big}}),
                          ("get", {"key": big})):
        with pytest.raises(DaemonError) as refused:
            await rig.client.request(command, args)
        assert refused.value.code in ("invalid_argument", "too_large")
    longest = max(len(line) for line in log_lines(rig.daemon)[start:])
    print(f"\nfour 1 MB strings: the longest log line since is {longest} characters")
    assert longest < 8 * 1024


def _since(rig: SecRig, start: int, event: str, suppressed_event: str | None = None
           ) -> list[dict]:
    """Daemon log events named `event` from index `start` on (log_suppressed ones for
    `suppressed_event`)."""
    return [e for e in log_events(rig.daemon)[start:] if e.get("event") == event
            and (suppressed_event is None or e.get("suppressed_event") == suppressed_event)]


async def _status_ms(rig: SecRig) -> float:
    t0 = time.perf_counter()
    await rig.client.request("status")
    return (time.perf_counter() - t0) * 1000.0


async def test_floods_of_refusals_are_counted_not_logged(rig: SecRig) -> None:
    """2 000 refused commands, 2 000 malformed messages and 2 000 handshakes with a key nobody
    allowed, at once: each kind logs a burst and counts the rest, and status keeps answering."""
    start = len(log_events(rig.daemon))
    quiet = [await _status_ms(rig) for _ in range(30)]
    n = 2000
    ctx = zmq.Context()
    loud: list[float] = []
    try:
        for _ in range(n):   # `stop` while idle: refused, each one a warning before
            with pytest.raises(DaemonError):
                await rig.client.request("stop")
        sock = rig.dealer(ctx, "bob")
        malformed = ([wire.TAG, b"{not json %d" % i] for i in range(n))
        assert await asyncio.to_thread(exchange_batches, sock, malformed) == n   # all answered
        sock.close(0)
        for _ in range(4):   # 4 x 500 handshakes with a key nobody allowed
            socks = [rig.dealer(ctx, "stranger") for _ in range(500)]
            loud += [await _status_ms(rig) for _ in range(50)]
            for s in socks:
                s.close(0)
        # once a window is over its count is reported; the next denial opens a new window
        for what in ("request_failed", "request_rejected", "curve_denied"):
            await rig.wait_log(lambda e, w=what: e.get("event") == "log_suppressed"
                               and e.get("suppressed_event") == w, after=start)
        after = len(log_events(rig.daemon))
        last = rig.dealer(ctx, "stranger")
        mark = await rig.wait_log(lambda e: e.get("event") == "curve_denied", after=after)
        last.close(0)
    finally:
        ctx.term()
    figures = {}
    for what in ("request_failed", "request_rejected", "curve_denied"):
        lines = _since(rig, start, what)
        counted = sum(e["suppressed"] for e in _since(rig, start, "log_suppressed", what))
        figures[what] = (len(lines), counted)
        assert counted > 0, what
        assert len(lines) <= 10 * (1 + len(_since(rig, start, "log_suppressed", what))), what
        if what != "curve_denied":
            assert len(lines) + counted >= n, what     # every refusal a line or in a count
    # denials carry the authenticator's running total: nothing is lost, exactly
    events = log_events(rig.daemon)
    upto = events.index(mark) + 1
    all_lines = sum(e.get("event") == "curve_denied" for e in events[:upto])
    all_counted = sum(e["suppressed"] for e in events[:upto] if e.get("event") ==
                      "log_suppressed" and e.get("suppressed_event") == "curve_denied")
    assert mark["denied_total"] == all_lines + all_counted
    assert mark["denied_total"] >= 1000
    print("\n" + "; ".join(f"{w}: {lines} lines + {c} counted" for w, (lines, c)
                           in figures.items())
          + f"; {mark['denied_total']} denied handshakes since start; status median "
          f"{statistics.median(quiet):.1f} ms quiet, {statistics.median(loud):.1f} ms during "
          f"the handshake flood (max {max(loud):.1f} ms)")
