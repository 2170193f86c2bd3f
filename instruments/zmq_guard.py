"""A file-descriptor budget for bound sockets: inbound connections beyond it are shed at once.

libzmq accepts every TCP (or ipc) connection before any handshake, with no limit of its own,
and each one holds a file descriptor of the process: 1 100 idle connections to a daemon with
the default 1 024 limit left its archive unable to open the next FITS file.  A
`ConnectionGuard` watches a bound socket's monitor events: when a connection is accepted while
the process has fewer than `FdBudget.reserve` descriptors left, that connection is shut down
at once (libzmq then closes it), so the archive, the instrument links and the established
clients always find descriptors.  Together with the 2 s handshake interval
(wire.HANDSHAKE_IVL_MS) an anonymous client can hold a descriptor for 2 s at most when CURVE
is on.

Shedding uses shutdown(2) on the descriptor the ACCEPTED event names, never close(2): the
descriptor stays libzmq's.  Before it, the descriptor is checked to be a connected socket whose
local address is one of this socket's bound addresses, so a number that was meanwhile closed
and reused by a file or an outgoing link is never touched (at worst another inbound peer of
the same port is shed, which is what the budget asks for anyway).
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import os
import resource
import socket
import stat
import threading
import time
from typing import Any

import zmq
from zmq.utils.monitor import parse_monitor_message

# Descriptors kept free for the process's own work (files, links, threads): a third of the
# limit, at least MIN_RESERVE_FDS and at most MAX_RESERVE_FDS.  A shed connection holds its
# descriptor until libzmq's I/O thread has seen it close, while that thread goes on accepting,
# so a flood overshoots the threshold: under 1 100 peers re-opened as fast as they were shed,
# a 1 024-descriptor daemon peaked 173 above a threshold of 768 (tests/security).
MIN_RESERVE_FDS = 128
MAX_RESERVE_FDS = 4096
RESERVE_FRACTION = 3
COUNT_EVERY_S = 0.02
GUARD_POLL_MS = 200   # how often a guard's thread looks whether it should stop
_EVENTS = zmq.EVENT_LISTENING | zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED
_monitor_ids = itertools.count()


def open_fds(limit: int | None = None) -> int:
    """How many file descriptors this process has open now (`limit` when the table is so
    full that even the count cannot open its directory)."""
    for where in ("/proc/self/fd", "/dev/fd"):
        try:
            return len(os.listdir(where)) - 1   # the listing's own descriptor
        except OSError as exc:
            if exc.errno in (errno.EMFILE, errno.ENFILE):
                return limit if limit is not None else resource.getrlimit(
                    resource.RLIMIT_NOFILE)[0]
            continue
    return 0


class FdBudget:
    """The process's descriptor limit, the reserve kept free, and what the guards did."""

    def __init__(self, *, limit: int | None = None, reserve: int | None = None) -> None:
        if limit is None:
            soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
            limit = soft if soft != resource.RLIM_INFINITY else 1 << 20
        self.limit = int(limit)
        self.reserve = int(reserve if reserve is not None else max(
            MIN_RESERVE_FDS, min(MAX_RESERVE_FDS, self.limit // RESERVE_FRACTION)))
        self.lock = threading.Lock()
        self.live = 0          # connections accepted and not yet gone, over every guard
        self._others = open_fds()
        self.shed = 0
        self.accepted = 0
        self.max_open = self._others
        self._counted_at = -float("inf")

    @property
    def threshold(self) -> int:
        """Open descriptors above which a new inbound connection is shed."""
        return self.limit - self.reserve

    def over(self) -> bool:
        """Whether the process is past the threshold.

        An estimate (descriptors of other kinds at the last count, plus the live connections)
        answers; the descriptors are counted again only near the threshold, and then at most
        every COUNT_EVERY_S: under a flood, a count per accepted connection would make the
        guard fall behind libzmq's accepts.
        """
        estimate = self._others + self.live
        if estimate < self.threshold - self.reserve // 2:
            return False
        now = time.monotonic()
        if now - self._counted_at >= COUNT_EVERY_S:
            n = open_fds(self.limit)
            self._counted_at = now
            self.max_open = max(self.max_open, n)
            # the estimate is the count plus what the events said since; `live` may drift
            # (a monitor event lost under a flood), the count corrects it
            self._others = n - self.live
            estimate = n
        return estimate > self.threshold


_process_budget: FdBudget | None = None


def process_budget() -> FdBudget:
    """The budget every guard of this process shares (the limit read once, at first use)."""
    global _process_budget
    if _process_budget is None:
        _process_budget = FdBudget()
    return _process_budget


def reset_process_budget() -> None:
    """Forget the shared budget (after the process changed its own limit)."""
    global _process_budget
    _process_budget = None


class ConnectionGuard:
    """Sheds inbound connections of one bound socket while the process is short of
    descriptors (see the module's docstring)."""

    def __init__(self, sock: zmq.Socket[Any], *, name: str,
                 budget: FdBudget | None = None, log: Any = None) -> None:
        self.sock = sock
        self.name = name
        self.budget = budget or process_budget()
        self.log = log
        self.shed = 0
        self._addrs: set[Any] = set()
        for endpoint in _endpoints(sock):
            self._note_endpoint(endpoint)
        addr = f"inproc://qacits-guard-{os.getpid()}-{next(_monitor_ids)}"
        sock.monitor(addr, _EVENTS)
        # the PAIR is the guard thread's alone once it runs (a zmq socket is not thread-safe)
        self._pair: zmq.Socket[Any] = zmq.Socket(sock.context, zmq.PAIR)
        self._pair.setsockopt(zmq.LINGER, 0)
        self._pair.connect(addr)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Watch the monitor from a thread of its own: shedding must not wait for the event
        loop, which the flood itself (or a frame's estimate) keeps busy — run from the loop,
        the guard let a 1 024-descriptor daemon reach 956 under 1 100 peers."""
        self._thread = threading.Thread(target=self._run, name=f"guard-{self.name}",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop watching (before the socket closes)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(5 * GUARD_POLL_MS / 1000)
            if thread.is_alive():   # never close a socket a live thread may still use
                return
        if not self.sock.closed:
            with contextlib.suppress(zmq.ZMQError):
                self.sock.disable_monitor()
        self._pair.close(0)

    def _run(self) -> None:
        poller = zmq.Poller()
        poller.register(self._pair, zmq.POLLIN)
        while not self._stop.is_set():
            try:
                if poller.poll(GUARD_POLL_MS):
                    self._drain()
            except zmq.ZMQError:
                return

    def _drain(self) -> None:
        while True:
            try:
                msg = self._pair.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            except zmq.ZMQError:
                return
            try:
                event = parse_monitor_message(msg)
            except Exception:   # a malformed monitor message is libzmq's bug, not a peer's
                continue
            self.on_event(int(event["event"]), int(event["value"]),
                          event["endpoint"].decode("utf-8", "replace"))

    def on_event(self, kind: int, value: int, endpoint: str) -> None:
        """One monitor event: count connections; shed an accepted one past the budget."""
        with self.budget.lock:   # the guards of one process share it, each in its thread
            self._on_event(kind, value, endpoint)

    def _on_event(self, kind: int, value: int, endpoint: str) -> None:
        budget = self.budget
        if kind == zmq.EVENT_LISTENING:
            self._note_endpoint(endpoint)
        elif kind == zmq.EVENT_ACCEPTED:
            budget.accepted += 1
            budget.live += 1
            if budget.over() and self._shutdown(value):
                self.shed += 1
                budget.shed += 1
                if self.log is not None:
                    self.log.warning("connection_shed", socket=self.name, endpoint=endpoint,
                                     fd_limit=budget.limit, fd_reserve=budget.reserve,
                                     shed_total=budget.shed, rate_limit=True)
        elif kind == zmq.EVENT_DISCONNECTED:
            budget.live = max(0, budget.live - 1)

    def _note_endpoint(self, endpoint: str) -> None:
        addr = _address(endpoint)
        if addr is not None:
            self._addrs.add(addr)

    def _shutdown(self, fd: int) -> bool:
        """shutdown(2) the accepted connection `fd` if it still is one of ours."""
        try:
            s = socket.socket(fileno=fd)
        except OSError:   # closed meanwhile, or not a socket any more
            return False
        try:
            local = s.getsockname()
            s.getpeername()
            if _normal(local) not in self._addrs:
                return False
            s.shutdown(socket.SHUT_RDWR)
            return True
        except OSError:
            return False
        finally:
            s.detach()   # the descriptor is libzmq's: never closed here


def _endpoints(sock: zmq.Socket[Any]) -> list[str]:
    try:
        last = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    except zmq.ZMQError:
        return []
    return [last] if last else []


def _address(endpoint: str) -> Any:
    """The local address getsockname() gives for connections accepted on `endpoint`."""
    if endpoint.startswith("ipc://"):
        return endpoint[len("ipc://"):]
    if endpoint.startswith("tcp://"):
        host, _, port = endpoint[len("tcp://"):].rpartition(":")
        if not port.isdigit():
            return None
        return (host.strip("[]"), int(port))
    return None


def _normal(local: Any) -> Any:
    if isinstance(local, tuple):
        return (local[0], int(local[1]))
    if isinstance(local, bytes):
        return local.decode("utf-8", "replace")
    return local


# --------------------------------------------------------------------------------------------
# Before binding


WANTED_FD_LIMIT = 65536


def raise_fd_limit(wanted: int = WANTED_FD_LIMIT) -> int:
    """Raise this process's soft descriptor limit towards `wanted` (never above the hard
    limit, never down); returns the soft limit now.  The shared budget is read afresh."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
    if soft != resource.RLIM_INFINITY and soft < target:
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    reset_process_budget()
    return resource.getrlimit(resource.RLIMIT_NOFILE)[0]


class BindRefusedError(OSError):
    """An endpoint this server must not bind (someone else's directory, a live socket)."""


def prepare_ipc(endpoint: str, *, curve: bool) -> None:
    """Make an ipc:// endpoint safe to bind, or refuse it (BindRefusedError says why).

    Its directory is created (mode 0700) when missing; it must belong to this user (or root).
    Without CURVE the directory's permissions are all the protection there is, so others may
    have no access to it at all.  A socket file there that still accepts connections belongs
    to a running server: libzmq would silently unlink it and steal its clients, so it is
    refused; any other file there is refused too (libzmq would delete it)."""
    if not endpoint.startswith("ipc://") or endpoint.startswith("ipc://@"):
        return
    path = endpoint[len("ipc://"):]
    parent = os.path.dirname(os.path.abspath(path))
    try:
        with contextlib.suppress(FileExistsError):
            os.mkdir(parent, 0o700)
        st = os.stat(parent)
    except OSError as exc:
        raise BindRefusedError(f"{endpoint}: directory {parent}: {exc.strerror}") from exc
    if st.st_uid not in (os.getuid(), 0):
        raise BindRefusedError(f"{endpoint}: directory {parent} belongs to uid {st.st_uid}, "
                               "not to this user: whoever owns it could replace the socket")
    if not curve and stat.S_IMODE(st.st_mode) & 0o007:
        raise BindRefusedError(f"{endpoint}: directory {parent} is open to every user "
                               f"(mode {stat.S_IMODE(st.st_mode):04o}) and CURVE is off: "
                               f"chmod o-rwx {parent}, or use a private directory")
    try:
        target = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(target.st_mode):
        raise BindRefusedError(f"{endpoint}: {path} exists and is not a socket")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(1.0)
        probe.connect(path)
    except OSError:
        return   # a stale socket file: libzmq replaces it
    finally:
        probe.close()
    raise BindRefusedError(f"{endpoint}: another server is listening there")
