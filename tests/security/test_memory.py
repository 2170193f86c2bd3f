"""Issue 19 item 2: memory a client without a key cannot take.

libzmq checks ZMQ_MAXMSGSIZE per frame and holds a message of many frames whole before the
daemon sees any of it, so no bound on a message's total size can be enforced in the daemon:
the defence is that no message of a peer without a key is ever read.  With CURVE (the service)
the handshake comes first; with the default config (CURVE off) the sockets are ipc paths in a
0700 directory, which other users cannot even connect to."""

from __future__ import annotations

import asyncio
import os
import socket
import sys
import tempfile
from pathlib import Path

import pytest
import zmq

from qacitsd import launch
from tests.security.conftest import SecRig

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

FRAME = b"\x00" * ((1 << 20) - 64)   # just under the 1 MiB frame limit
NOBODY = 65534


def _hwm_mb(pid: int) -> float:
    """Peak resident memory of `pid` so far (VmHWM), MB."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmHWM")


def _flood(ctx: zmq.Context, endpoint: str, frames: int, curve: tuple[bytes, bytes, bytes]
           | None) -> zmq.Socket:
    """A DEALER that queues one message of `frames` frames of 1 MiB (one buffer, no copies)."""
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.SNDHWM, 0)
    sock.setsockopt(zmq.LINGER, 0)
    if curve is not None:
        sock.curve_publickey, sock.curve_secretkey, sock.curve_serverkey = curve
    sock.connect(endpoint)
    for _ in range(frames - 1):
        sock.send(FRAME, zmq.SNDMORE, copy=False)
    sock.send(FRAME, copy=False)
    return sock


async def test_a_client_without_an_admitted_key_cannot_fill_the_daemon(rig: SecRig) -> None:
    from instruments.zmq_curve import load_keypair, load_public_key

    pid = rig.daemon.pid
    before = _hwm_mb(pid)
    server = load_public_key(rig.keys.public("qacitsd"))
    stranger = load_keypair(rig.keys.secret("stranger"))
    ctx = zmq.Context()
    attackers = []
    try:
        for port in ("command", "telemetry"):
            endpoint = rig.daemon.ready[port]
            attackers.append(_flood(ctx, endpoint, 1000, None))              # no key at all
            attackers.append(_flood(ctx, endpoint, 1000,                      # a key not allowed
                                    (stranger.public, stranger.secret or b"", server)))
        # the stranger's handshakes were seen and denied: each had its chance to send
        await rig.wait_log(lambda e: e.get("event") == "curve_denied"
                           and e.get("client_key") == stranger.public.decode())
        for _ in range(20):
            await rig.client.request("status")   # the daemon still answers, quickly
        after = _hwm_mb(pid)
    finally:
        for sock in attackers:
            sock.close(0)
        ctx.term()
    grown = after - before
    print(f"\n4 keyless or unknown-key clients x 1000 MiB queued: daemon peak memory "
          f"{before:.0f} -> {after:.0f} MB (+{grown:.1f} MB)")
    assert grown < 100.0


async def test_an_admitted_key_is_trusted_with_its_message_size(rig: SecRig) -> None:
    """The probe above can fail: the same flood from an admitted key is held whole (then
    refused as too large) — the limit of what libzmq lets a daemon bound, documented in
    docs/security.md, with MemoryMax= the last line."""
    from instruments.zmq_curve import load_keypair, load_public_key

    pid = rig.daemon.pid
    before = _hwm_mb(pid)
    bob = load_keypair(rig.keys.secret("bob"))
    ctx = zmq.Context()
    try:
        sock = _flood(ctx, rig.daemon.ready["command"], 300,
                      (bob.public, bob.secret or b"", load_public_key(rig.keys.public("qacitsd"))))
        # the daemon answers the 300-frame message (bad_message: not [tag, header, payload])
        got = await asyncio.to_thread(sock.poll, 120_000)
        assert got, "no answer to the admitted key's message"
        sock.close(0)
    finally:
        ctx.term()
    after = _hwm_mb(pid)
    print(f"\nan admitted key's 300 MiB message: daemon peak memory {before:.0f} -> "
          f"{after:.0f} MB (+{after - before:.0f} MB)")
    assert after - before > 150.0


# ---------------------------------------------------------------- the default config, CURVE off


def _connect_as_nobody(path: str | None, address: tuple[str, int] | None) -> str:
    """Try to connect (unix `path` or tcp `address`) from a child that is uid/gid nobody."""
    "localhost".encode("idna")   # loaded here: nobody cannot read the interpreter's library
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:   # the child: drop to nobody, try, report one word
        code = "error"
        try:
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            if path is not None:
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.connect(path)
            else:
                s = socket.create_connection(address, timeout=5.0)
            s.close()
            code = "connected"
        except PermissionError:
            code = "denied"
        except OSError as exc:
            code = f"oserror {exc.errno}"
        except BaseException as exc:
            code = f"error {type(exc).__name__}"
        finally:
            os.write(write, code.encode())
            os._exit(0)
    os.close(write)
    try:
        return os.read(read, 64).decode()
    finally:
        os.close(read)
        os.waitpid(pid, 0)


@pytest.mark.skipif(os.geteuid() != 0, reason="becoming another user (nobody) needs root")
def test_the_default_endpoints_admit_no_other_user(tmp_path: Path, rig: SecRig) -> None:
    base = Path(tempfile.mkdtemp(prefix="qacits-sec-"))   # traversable by everyone, like /run/user
    os.chmod(base, 0o755)
    config = launch.write_daemon_config(tmp_path / "qacitsd.toml", {
        "camera": {"driver": "mock"}, "telescope": {"driver": "mock"}})
    daemon = launch.start("qacitsd", [sys.executable, "-m", "qacitsd.app", "--config",
                                      str(config), "--data-root", str(tmp_path / "data")],
                          tmp_path / "qacitsd.log", env={"XDG_RUNTIME_DIR": str(base)})
    try:
        for port in ("command", "telemetry"):
            path = daemon.ready[port].removeprefix("ipc://")
            assert path.startswith(str(base / "qacits") + "/")
            assert _connect_as_nobody(path, None) == "denied"
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)   # its own user can
            probe.connect(path)
            probe.close()
        # the probe can fail: nobody reaches a loopback tcp port
        host, _, port_text = rig.daemon.ready["command"].removeprefix("tcp://").rpartition(":")
        assert _connect_as_nobody(None, (host, int(port_text))) == "connected"
    finally:
        daemon.stop()
        import shutil
        shutil.rmtree(base, ignore_errors=True)
