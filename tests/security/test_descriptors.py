"""Issue 19 item 1: connections an anonymous client cannot exhaust.

The daemon runs with its descriptors capped at 1 024 (soft and hard, as systemd's default unit
would leave them) while 1 100 connections are held open to its command port during science and
re-opened as soon as it drops them.  The sequence must complete with every frame archived, and
`status` must answer throughout."""

from __future__ import annotations

import asyncio
import json
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from qacitsd import launch
from tests.hil.conftest import daemon_client, start_rig
from tests.security.conftest import (
    fd_count,
    fd_limit,
    log_events,
    raise_own_fd_limit,
    tcp_address,
    zmtp_null_greeting,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

ROOT = Path(__file__).resolve().parents[2]
LIMIT = 1024
CONNECTIONS = 1100
FRAMES = 6


def _need_descriptors() -> None:
    if raise_own_fd_limit(CONNECTIONS + 512) < CONNECTIONS + 512:
        pytest.skip(f"this test process needs {CONNECTIONS + 512} descriptors; the hard limit "
                    f"is {resource.getrlimit(resource.RLIMIT_NOFILE)[1]}")


async def _science_under_flood(daemon: launch.Process, greeting: bytes) -> dict[str, Any]:
    """A process of its own opens CONNECTIONS connections to the command port and holds them
    (re-opened as the daemon drops them); then a whole sequence runs while `status` is asked
    over and over and the daemon's descriptors are counted."""
    who = ("alice" if "alice" in {k.stem for k in daemon.curve.daemon_clients.glob("*.key")}
           else "observer") if daemon.ready["curve"] and daemon.curve else None
    client = daemon_client(daemon, who=who, timeout_s=30.0)
    host, port = tcp_address(daemon.ready["command"])
    flood: subprocess.Popen[str] | None = None
    answered = asked = 0
    fds: list[int] = []
    try:
        # the observer's session is open before the flood (without CURVE, peers that hold
        # every slot lock out new connections: docs/security.md)
        await client.request("status")
        flood = subprocess.Popen(
            [sys.executable, "-m", "tests.security.flood", host, str(port), str(CONNECTIONS),
             greeting.hex()], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            cwd=ROOT)
        assert flood.stdout is not None
        full = json.loads(await asyncio.to_thread(flood.stdout.readline))
        assert full["event"] == "full" and full["held"] == CONNECTIONS, full
        # the whole sequence under the flood; its science part is what the issue names
        started = await client.request("start", {"params": {"science.frames": FRAMES}})
        while True:
            fds.append(fd_count(daemon.pid))
            asked += 1
            status = await client.request("status")
            answered += 1
            last = status.get("last_outcome") or {}
            if last.get("sequence_id") == started["sequence_id"] or status["state"] in (
                    "idle", "fault"):
                break
    finally:
        stats: dict[str, Any] = {}
        if flood is not None:
            out, _ = flood.communicate(timeout=60)
            stats = json.loads(out.strip().splitlines()[-1])
        client.close()
    return {"status": status, "asked": asked, "answered": answered, "max_fds": max(fds),
            "median_fds": sorted(fds)[len(fds) // 2], **stats,
            "sequence_id": started["sequence_id"]}


def _report(what: str, daemon: launch.Process, measured: dict[str, Any]) -> list[dict]:
    """Check what every flood must leave true; print the figures; the shed events."""
    status = measured["status"]
    last = status["last_outcome"]
    assert last["outcome"] == "completed", (last, daemon.log_tail())
    assert last["sequence_id"] == measured["sequence_id"]
    assert status["science_frames"] == FRAMES
    events = log_events(daemon)
    # every frame on disk, none lost to "Too many open files"
    assert not [e for e in events if e.get("event") in ("archive_write_failed",
                                                        "archive_out_of_descriptors")]
    assert measured["answered"] == measured["asked"]
    # never at the limit: the reserve absorbs the guard's lag behind libzmq's accepts
    assert measured["max_fds"] < LIMIT - 16, measured
    shed = [e for e in events if e.get("event") == "connection_shed"]
    counted = sum(e.get("suppressed", 0) for e in events
                  if e.get("event") == "log_suppressed"
                  and e.get("suppressed_event") == "connection_shed")
    print(f"\n{what}: limit {LIMIT}, reserve {daemon.ready['fd_reserve']}, daemon fds max "
          f"{measured['max_fds']} (median {measured['median_fds']}); "
          f"{measured['opened']} connections opened, {measured['dropped']} dropped by the "
          f"daemon, {measured['peak_held']} held at most; "
          f"status {measured['answered']}/{measured['asked']}; shed {len(shed)} logged + "
          f"{counted} counted")
    return shed


async def test_1100_idle_connections_during_science_with_curve(rig_procs) -> None:
    """The service (CURVE): idle TCP connections without a key, re-opened as fast as the
    daemon drops them (2 s handshake interval)."""
    _need_descriptors()
    _sim, daemon = rig_procs
    assert daemon.ready["fd_limit"] == LIMIT and daemon.ready["curve"] is True
    measured = await _science_under_flood(daemon, b"")
    _report("curve, idle peers", daemon, measured)


async def test_1100_zmtp_peers_during_science_without_curve(tmp_path) -> None:
    """CURVE off (loopback tcp): peers that complete the NULL handshake would stay for ever;
    only the guard sheds them."""
    _need_descriptors()
    sim, daemon = start_rig(tmp_path, config={"auth": {"curve": False}},
                            preexec=fd_limit(LIMIT))
    try:
        assert daemon.ready["fd_limit"] == LIMIT and daemon.ready["curve"] is False
        measured = await _science_under_flood(daemon, zmtp_null_greeting())
        # the shed connections past the log's burst are counted once the window is over
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not any(
                e.get("event") == "log_suppressed" and e.get("suppressed_event") ==
                "connection_shed" for e in log_events(daemon)):
            await asyncio.sleep(0.1)   # polling the log file for the report, bounded
        shed = _report("no curve, NULL-handshake peers", daemon, measured)
        assert shed, "the guard never shed a connection"
    finally:
        daemon.stop()
        sim.stop()


def _closed_within(sock: socket.socket, timeout_s: float) -> bool:
    """Read (and drop) what the server sends until it closes the connection (True), or
    `timeout_s` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            if sock.recv(4096) == b"":
                return True
        except TimeoutError:
            return False
        except ConnectionResetError:
            return True
    return False


def test_an_idle_or_slow_peer_is_cut_off_at_the_handshake_interval(rig_procs) -> None:
    """Slow-loris: a peer that sends nothing, or its greeting a byte at a time, is cut off by
    the 2 s handshake interval instead of holding its descriptor for libzmq's default 30 s."""
    _sim, daemon = rig_procs
    address = tcp_address(daemon.ready["command"])
    idle = socket.create_connection(address, timeout=30.0)
    loris = socket.create_connection(address, timeout=30.0)
    greeting = zmtp_null_greeting()
    sent = 0
    try:
        t0 = time.monotonic()
        while sent < len(greeting):   # a byte per 0.25 s: 16 s for the whole greeting
            loris.send(greeting[sent:sent + 1])
            sent += 1
            if _closed_within(loris, 0.25):
                break
        loris_s = time.monotonic() - t0
        assert sent < len(greeting), "the slow peer finished its greeting: never cut off"
        assert _closed_within(idle, 25.0), "the idle peer was not cut off within 25 s"
        print(f"\nslow-loris cut off after {sent} of {len(greeting)} greeting bytes "
              f"({loris_s:.1f} s); the idle peer after {time.monotonic() - t0:.1f} s")
    finally:
        idle.close()
        loris.close()


_EMFILE_SCRIPT = r'''
import json, os, resource, sys, threading
from pathlib import Path
from qacitsd import archive

resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))
hold = []
while True:   # every descriptor taken
    try:
        hold.append(os.open(os.devnull, os.O_RDONLY))
    except OSError:
        break
waiting = threading.Event()
real_warning = archive._log.warning
def warning(event, **kw):
    if event == "archive_out_of_descriptors":
        waiting.set()
    return real_warning(event, **kw)
archive._log = archive._log.bind()
archive._log.warning = warning
result = {}
def write():
    try:
        path = archive._write_new(Path(sys.argv[1]), ["frame.fits"], archive._writer(b"x" * 2880))
        result["written"] = path.name
    except Exception as exc:
        result["error"] = repr(exc)
worker = threading.Thread(target=write)
worker.start()
got = waiting.wait(60)          # the write met EMFILE and waits
os.close(hold.pop())            # a descriptor comes free (the guard shed a connection)
os.close(hold.pop())
worker.join(60)
print(json.dumps({"waited": got, **result}))
'''


def test_the_archive_waits_out_emfile_instead_of_faulting(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", _EMFILE_SCRIPT, str(tmp_path)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"waited": True, "written": "frame.fits"}, (result, done.stderr[-2000:])
    assert (tmp_path / "frame.fits").stat().st_size == 2880
