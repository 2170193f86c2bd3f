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


async def test_a_flood_of_refused_commands_is_counted_not_logged(rig: SecRig) -> None:
    start = len(log_lines(rig.daemon))
    n = 2000
    t0 = time.monotonic()
    for _ in range(n):   # `stop` while idle: refused, each one a warning before
        with pytest.raises(DaemonError):
            await rig.client.request("stop")
    took = time.monotonic() - t0
    flushed = await rig.wait_log(lambda e: e.get("event") == "log_suppressed"
                                 and e.get("suppressed_event") == "request_failed"
                                 and e.get("suppressed", 0) > 0, timeout_s=60.0)
    lines = log_lines(rig.daemon)[start:]
    failed = [e for e in log_events(rig.daemon)[-len(lines):]
              if e.get("event") == "request_failed"]
    reports = [e for e in log_events(rig.daemon)[-len(lines):]
               if e.get("event") == "log_suppressed"
               and e.get("suppressed_event") == "request_failed"]
    counted = sum(e["suppressed"] for e in reports) + len(failed)
    print(f"\n{n} refused stops in {took:.1f} s: {len(lines)} log lines, {len(failed)} of them "
          f"request_failed, {sum(e['suppressed'] for e in reports)} suppressed "
          f"({len(reports)} log_suppressed lines)")
    assert flushed["suppressed"] > 0
    assert len(failed) <= 10 * (1 + took / 10.0) + 10
    assert counted >= n   # nothing lost: every refusal is a line or in a count


async def test_denied_handshakes_are_counted_and_status_keeps_answering(rig: SecRig) -> None:
    quiet = [await _status_ms(rig) for _ in range(30)]
    ctx = zmq.Context()
    loud: list[float] = []
    try:
        for _ in range(4):   # 4 × 500 handshakes with a key nobody allowed
            socks = [rig.dealer(ctx, "stranger") for _ in range(500)]
            loud += [await _status_ms(rig) for _ in range(50)]
            for s in socks:
                s.close(0)
        # once the window is over its count is reported; the next denial opens a new window
        start = len(log_events(rig.daemon))
        await rig.wait_log(lambda e: e.get("event") == "log_suppressed"
                           and e.get("suppressed_event") == "curve_denied", after=start)
        after = len(log_events(rig.daemon))
        last = rig.dealer(ctx, "stranger")
        mark = await rig.wait_log(lambda e: e.get("event") == "curve_denied", after=after)
        last.close(0)
    finally:
        ctx.term()
    events = log_events(rig.daemon)
    upto = events.index(mark) + 1
    lines = sum(e.get("event") == "curve_denied" for e in events[:upto])
    suppressed = sum(e["suppressed"] for e in _reports(rig, events[:upto]))
    print(f"\n{mark['denied_total']} denied handshakes: {lines} curve_denied lines, "
          f"{suppressed} counted in log_suppressed lines; status median "
          f"{statistics.median(quiet):.1f} ms quiet, {statistics.median(loud):.1f} ms during "
          f"the flood (max {max(loud):.1f} ms)")
    assert mark["denied_total"] == lines + suppressed   # every denial a line or in a count
    assert mark["denied_total"] >= 1000
    assert lines <= 10 * (1 + len(_reports(rig, events[:upto])))


def _reports(rig: SecRig, events: list[dict] | None = None) -> list[dict]:
    return [e for e in (events if events is not None else log_events(rig.daemon))
            if e.get("event") == "log_suppressed" and e.get("suppressed_event") == "curve_denied"]


async def _status_ms(rig: SecRig) -> float:
    t0 = time.perf_counter()
    await rig.client.request("status")
    return (time.perf_counter() - t0) * 1000.0


async def test_malformed_messages_are_rate_limited(rig: SecRig) -> None:
    ctx = zmq.Context()
    sock = rig.dealer(ctx, "bob")
    start = len(log_events(rig.daemon))
    n = 2000
    malformed = ([wire.TAG, b"{not json %d" % i] for i in range(n))
    try:   # every one is answered
        assert await asyncio.to_thread(exchange_batches, sock, malformed) == n
    finally:
        sock.close(0)
        ctx.term()
    report = await rig.wait_log(lambda e: e.get("event") == "log_suppressed"
                                and e.get("suppressed_event") == "request_rejected")
    rejected = [e for e in log_events(rig.daemon)[start:] if e.get("event") == "request_rejected"]
    print(f"\n{n} malformed messages: {len(rejected)} request_rejected lines, "
          f"{report['suppressed']} suppressed in the first reported window")
    assert len(rejected) <= 20
