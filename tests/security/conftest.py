"""The security suite: the daemon and the simulator as real processes, probed as an attacker on
the same machine would (loopback only), CURVE on as the service runs them, and off.

Helpers read what the kernel says about a process (its descriptors, its resident memory) and
what it logged (structlog JSON lines on stderr).
"""

from __future__ import annotations

import itertools
import json
import os
import resource
import socket
import struct
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
import zmq

from instruments.zmq_client import RequestClient
from qacitsd import launch
from qacitsd.client import DaemonClient
from tests.hil.conftest import daemon_client, sim_client, start_rig


def fd_count(pid: int) -> int:
    """Open descriptors of process `pid`."""
    return len(os.listdir(f"/proc/{pid}/fd"))


def rss_mb(pid: int) -> float:
    """Resident memory of process `pid`, MB."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for {pid}")


def log_events(proc: launch.Process) -> list[dict[str, Any]]:
    """Every JSON line the process logged so far."""
    events = []
    for line in proc.stderr_path.read_text(errors="replace").splitlines():
        try:
            events.append(json.loads(line))
        except ValueError:
            continue
    return events


def log_lines(proc: launch.Process) -> list[str]:
    """The raw lines of the process's log."""
    return proc.stderr_path.read_text(errors="replace").splitlines()


def tcp_address(endpoint: str) -> tuple[str, int]:
    """(host, port) of a bound tcp:// endpoint."""
    host, _, port = endpoint.removeprefix("tcp://").rpartition(":")
    return host, int(port)


def zmtp_null_greeting(socket_type: bytes = b"DEALER") -> bytes:
    """What a ZMTP 3.0 peer with the NULL mechanism sends first: greeting and READY.  A peer
    that sends it and then nothing holds its connection for as long as it likes (CURVE off)."""
    greeting = (b"\xff" + b"\x00" * 8 + b"\x7f" + b"\x03\x00" + b"NULL".ljust(20, b"\x00")
                + b"\x00" + b"\x00" * 31)
    name = b"Socket-Type"
    body = b"\x05READY" + bytes([len(name)]) + name + struct.pack(">I", len(socket_type)) \
        + socket_type
    return greeting + b"\x04" + bytes([len(body)]) + body


# requests in flight per peer: within the daemon's per-peer high-water mark (100), beyond which
# a ROUTER drops replies rather than block
BATCH = 50


def exchange_batches(sock: zmq.Socket, messages: Iterable[list[bytes]]) -> int:
    """Send `messages` on a DEALER, BATCH at a time, reading each batch's answers; how many
    answers came (the first one missing for 30 s ends it).  Blocking: run it in a thread."""
    answered = 0
    batch: list[list[bytes]] = []
    for message in itertools.chain(messages, [None]):
        if message is not None:
            batch.append(message)
        if len(batch) < BATCH and message is not None:
            continue
        for frames in batch:
            sock.send_multipart(frames)
        for _ in batch:
            if not sock.poll(30_000):
                return answered
            sock.recv_multipart()
            answered += 1
        batch = []
    return answered


def raise_own_fd_limit(wanted: int) -> int:
    """This test process's soft descriptor limit raised towards `wanted`; the limit now."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
    if soft < target:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    return resource.getrlimit(resource.RLIMIT_NOFILE)[0]


def fd_limit(n: int) -> Callable[[], None]:
    """A preexec that caps the child's descriptors (soft and hard) at `n`."""
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))
    return apply


class Flood:
    """Idle connections to one tcp port, kept open: a dropped one is opened again at once."""

    def __init__(self, address: tuple[str, int], n: int, *, greeting: bytes = b"") -> None:
        self.address = address
        self.n = n
        self.greeting = greeting
        self.socks: list[socket.socket] = []
        self.opened = 0
        self.dropped = 0
        self.peak = 0

    def _open(self) -> socket.socket | None:
        try:
            s = socket.create_connection(self.address, timeout=5.0)
            if self.greeting:
                s.sendall(self.greeting)
            s.setblocking(False)
        except OSError:
            return None
        self.opened += 1
        return s

    def fill(self) -> int:
        """Open connections until `n` are held (or connecting fails); how many are held."""
        while len(self.socks) < self.n:
            s = self._open()
            if s is None:
                break
            self.socks.append(s)
        self.peak = max(self.peak, len(self.socks))
        return len(self.socks)

    def refill(self) -> int:
        """Replace the connections the server has closed; how many were."""
        alive = []
        for s in self.socks:
            try:
                while True:
                    if not s.recv(65536):
                        raise ConnectionResetError
            except BlockingIOError:
                alive.append(s)
            except OSError:
                self.dropped += 1
                s.close()
        self.socks = alive
        closed = self.n - len(alive)
        self.fill()
        return closed

    def run(self, stop: threading.Event) -> None:
        """Hold `n` connections until `stop` is set (a thread's body)."""
        while not stop.is_set():
            self.fill()
            self.refill()
            stop.wait(0.01)

    def close(self) -> None:
        for s in self.socks:
            s.close()
        self.socks = []


@dataclass
class SecRig:
    """A CURVE rig: simulator and daemon as real processes, and a client of each."""

    sim: launch.Process
    daemon: launch.Process
    client: DaemonClient
    control: RequestClient

    @property
    def keys(self) -> launch.CurveKeys:
        assert self.daemon.curve is not None
        return self.daemon.curve

    def client_as(self, who: str | None, **kwargs: Any) -> DaemonClient:
        """A client of the daemon with `who`'s key (None: none)."""
        return daemon_client(self.daemon, who=who, **kwargs)

    def sim_as(self, port: str, who: str | None, **kwargs: Any) -> RequestClient:
        """A client of a simulator port with `who`'s key (None: none)."""
        return sim_client(self.sim, port, who=who, **kwargs)

    def dealer(self, ctx: zmq.Context, who: str | None, port: str = "command") -> zmq.Socket:
        """A raw DEALER on a daemon port with `who`'s key pair (None: no CURVE), connected."""
        from instruments.zmq_curve import load_keypair, load_public_key

        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        if who is not None:
            keys = load_keypair(self.keys.secret(who))
            sock.curve_publickey, sock.curve_secretkey = keys.public, keys.secret or b""
            sock.curve_serverkey = load_public_key(self.keys.public("qacitsd"))
        sock.connect(self.daemon.ready[port])
        return sock

    def events(self, name: str) -> list[dict[str, Any]]:
        """The daemon's log events called `name`."""
        return [e for e in log_events(self.daemon) if e.get("event") == name]

    async def wait_log(self, predicate: Callable[[dict[str, Any]], bool],
                       timeout_s: float = 60.0, after: int = 0) -> dict[str, Any]:
        """The first daemon log event (from index `after` on) for which `predicate` holds
        (polling the log file between round trips to the daemon)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for event in log_events(self.daemon)[after:]:
                if predicate(event):
                    return event
            await self.client.request("ping")   # a round trip, not a sleep: the log grows
        raise TimeoutError("no such log event")


OBSERVERS = ("alice", "bob", "carol")


# the daemon's descriptors as systemd's default would leave them (soft and hard): the suite's
# floods run against the limit the issue was found with
RIG_FD_LIMIT = 1024


@pytest.fixture(scope="session")
def rig_procs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[launch.Process,
                                                                        launch.Process]]:
    """One CURVE rig for the suite: alice, bob and carol allowed, carol an operator; the
    daemon limited to RIG_FD_LIMIT descriptors."""
    tmp = tmp_path_factory.mktemp("secrig")
    sim, daemon = start_rig(tmp, observers=OBSERVERS, operators=("carol",),
                            config={"daemon": {"lock_lease_s": 600.0}},
                            preexec=fd_limit(RIG_FD_LIMIT))
    yield sim, daemon
    daemon.stop()
    sim.stop()


@pytest.fixture
async def rig(rig_procs: tuple[launch.Process, launch.Process]) -> AsyncIterator[SecRig]:
    """Clients (alice's) of the module's rig; the lock is left free for the next test."""
    sim, daemon = rig_procs
    client = daemon_client(daemon, who="alice", token="alice@lab/1")
    control = sim_client(sim)
    pointing = (await control.request("truth")).result["offsets_commanded_px"]
    yield SecRig(sim, daemon, client, control)
    carol = daemon_client(daemon, who="carol", token="carol@lab/1")
    telescope = sim_client(sim, "telescope")
    try:   # whatever a test left: the operator takes the lock and frees it
        status = await client.request("status")
        if status["state"] not in ("idle",):
            await client.request("abort", {"reason": "test over"})
        if status["lock"]["holder"] not in (None, "carol"):
            await carol.request("unlock", {"force": True})
        await carol.request("unlock", {"force": False})
        # an abort mid-calibration leaves the star at the sky nod: put it back for the next
        now = (await control.request("truth")).result["offsets_commanded_px"]
        if now != pointing:
            await telescope.request("offset", {"dx_px": pointing[0] - now[0],
                                               "dy_px": pointing[1] - now[1]})
    finally:
        telescope.close()
        carol.close()
        client.close()
        control.close()
