"""The systemd units: `systemd-analyze verify` clean, and their ExecStart run by hand under a
NOTIFY_SOCKET the test owns (systemd is not PID 1 here): READY, STATUS, WATCHDOG, STOPPING."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from qacitsd.runtime.sdnotify import Notifier, watchdog_pings

ROOT = Path(__file__).resolve().parents[2]
UNITS = ("qacits-sim.service", "qacitsd.service")

pytestmark = pytest.mark.timeout(120)


def _unit_text(name: str, etc: Path) -> str:
    """The unit pointed at this checkout (its install notes say to adjust /opt/qacitsd)."""
    text = (ROOT / "systemd" / name).read_text()
    assert "/opt/qacitsd" in text
    return text.replace("/opt/qacitsd", str(ROOT)).replace("/etc/qacitsd", str(etc))


def _exec_start(text: str, state_dir: Path, credentials: Path | None = None) -> list[str]:
    line = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
    line = line.replace("%S", str(state_dir))
    if credentials is not None:
        line = line.replace("%d", str(credentials))
    return shlex.split(line.removeprefix("ExecStart="))


def _keys(etc: Path, credentials: Path) -> None:
    """The key layout the units' install notes describe, under `etc`; the secrets systemd
    would hand over (LoadCredential) copied into `credentials`."""
    from instruments.zmq_curve import create_keypair

    curve = etc / "curve"
    if (curve / "qacitsd.key").exists():
        return
    for sub in ("clients", "sim-clients"):
        (curve / sub).mkdir(parents=True, exist_ok=True)
    credentials.mkdir(parents=True, exist_ok=True)
    for name, credential in (("qacitsd", "curve-secret"), ("sim", "sim-secret")):
        _, secret = create_keypair(curve, name)
        shutil.copy(secret, credentials / credential)
    shutil.copy(curve / "qacitsd.key", curve / "sim-clients" / "qacitsd.key")
    create_keypair(curve / "clients", "observer")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
@pytest.mark.parametrize("name", UNITS)
def test_unit_verifies_clean(name: str, tmp_path: Path) -> None:
    unit = tmp_path / name
    unit.write_text(_unit_text(name, tmp_path / "etc"))
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                          text=True, timeout=60)
    # verify exits 0 even for unknown keys; it says so on stderr, so any output is a finding
    assert proc.returncode == 0 and proc.stdout.strip() == "" and proc.stderr.strip() == "", (
        proc.stdout + proc.stderr)
    assert (ROOT / ".venv" / "bin" / _exec_start(unit.read_text(), tmp_path)[0]
            .rsplit("/", 1)[-1]).exists()


def test_the_units_keep_the_hardening_they_promise() -> None:
    for name in UNITS:
        text = (ROOT / "systemd" / name).read_text()
        for line in ("Type=notify", "WatchdogSec=", "NoNewPrivileges=yes",
                     "ProtectSystem=strict", "DynamicUser=yes", "RestrictAddressFamilies=",
                     "SystemCallFilter=@system-service"):
            assert line in text, f"{name}: {line}"
        # the last line against exhaustion (docs/security.md)
        for line in ("LimitNOFILE=65536", "MemoryMax="):
            assert line in text, f"{name}: {line}"
    daemon = (ROOT / "systemd" / "qacitsd.service").read_text()
    assert "StateDirectory=qacitsd" in daemon and "LoadCredential=curve-secret:" in daemon
    sim = (ROOT / "systemd" / "qacits-sim.service").read_text()
    assert "LoadCredential=sim-secret:" in sim and "--curve-secret-key %d/sim-secret" in sim
    config = (ROOT / "systemd" / "qacitsd.toml").read_text()
    assert "curve = true" in config and "${CREDENTIALS_DIRECTORY}/curve-secret" in config
    # the daemon's own links to the instruments are CURVE too
    assert config.count('server_public_key_file = "/etc/qacitsd/curve/sim.key"') == 2


class NotifySocket:
    """The datagram socket systemd would own: collects what the service sends."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(1.0)
        self.messages: list[str] = []

    def wait_for(self, prefix: str, timeout_s: float = 60.0) -> str:
        """The next message with a line starting with `prefix` (bounded wait)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            self.messages.append(data)
            if any(line.startswith(prefix) for line in data.splitlines()):
                return data
        raise TimeoutError(f"no {prefix!r} in {self.messages[-5:]}")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def notify(tmp_path: Path) -> Iterator[NotifySocket]:
    ns = NotifySocket(tmp_path / "notify.sock")
    yield ns
    ns.close()


def test_the_simulator_unit_notifies_ready_watchdog_and_stopping(tmp_path: Path,
                                                                 notify: NotifySocket) -> None:
    _keys(tmp_path / "etc", tmp_path / "credentials")
    argv = _exec_start(_unit_text("qacits-sim.service", tmp_path / "etc"), tmp_path,
                       tmp_path / "credentials")
    argv += ["--profile", "fast", "--camera-endpoint", "tcp://127.0.0.1:*",
             "--telescope-endpoint", "tcp://127.0.0.1:*", "--control-endpoint",
             "tcp://127.0.0.1:*"]
    env = {**os.environ, "NOTIFY_SOCKET": str(notify.path), "WATCHDOG_USEC": "200000"}
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env, cwd=ROOT)
    try:
        ready = notify.wait_for("READY=1")
        assert "STATUS=serving keck-oct2015" in ready
        notify.wait_for("WATCHDOG=1")
        notify.wait_for("WATCHDOG=1")
        proc.send_signal(signal.SIGTERM)
        notify.wait_for("STOPPING=1")
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_wedged_event_loop_sends_no_watchdog_pings(tmp_path: Path,
                                                    notify: NotifySocket) -> None:
    """The pings come from the loop: while the loop is blocked, none arrive."""
    notifier = Notifier(str(notify.path))
    received_during_block: list[str] = []
    blocked = threading.Event()
    released = threading.Event()

    def listen() -> None:
        blocked.wait(10.0)
        notify.sock.settimeout(0.05)
        while not released.is_set():
            try:
                received_during_block.append(notify.sock.recv(4096).decode())
            except TimeoutError:
                continue

    async def scenario() -> int:
        pinger = asyncio.create_task(watchdog_pings(notifier, 0.02, lambda: True))
        for _ in range(3):   # healthy: pings arrive
            await asyncio.to_thread(notify.wait_for, "WATCHDOG=1", 10.0)
        await asyncio.sleep(0.05)
        while True:   # drain what is queued before the loop wedges
            try:
                notify.sock.setblocking(False)
                notify.sock.recv(4096)
            except BlockingIOError:
                notify.sock.setblocking(True)
                break
        blocked.set()
        time.sleep(0.5)          # the loop is wedged: 25 intervals without a ping
        released.set()
        pinger.cancel()
        return 0

    listener = threading.Thread(target=listen)
    listener.start()
    asyncio.run(scenario())
    listener.join(10.0)
    notifier.close()
    assert received_during_block == []


@dataclass
class UnitDaemon:
    """qacitsd started with its unit's command line, CURVE keys and a notify socket."""

    proc: subprocess.Popen[str]
    etc: Path
    command: str     # the endpoints it bound
    telemetry: str

    def qacits(self, *argv: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
        """The observer's `qacits`, through the unit's config and an allowed key."""
        observer = self.etc / "curve" / "clients" / "observer.key_secret"
        return subprocess.run(
            [sys.executable, "-m", "qacitsd.cli", *argv, "--config",
             str(self.etc / "qacitsd.toml"), "--endpoint", self.command,
             "--telemetry", self.telemetry, "--curve-key", str(observer)],
            capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)

    def stop(self, notify: NotifySocket) -> int:
        self.proc.send_signal(signal.SIGTERM)
        notify.wait_for("STOPPING=1")
        return self.proc.wait(30)


@contextlib.contextmanager
def unit_daemon(tmp_path: Path, notify: NotifySocket,
                instruments: dict[str, str] | None = None) -> Iterator[UnitDaemon]:
    """Run the unit's ExecStart by hand (systemd's environment: NOTIFY_SOCKET, WATCHDOG_USEC,
    CREDENTIALS_DIRECTORY) on systemd/qacitsd.toml made local; yields once it said READY."""
    etc = tmp_path / "etc"
    creds = tmp_path / "credentials"
    _keys(etc, creds)
    config = (ROOT / "systemd" / "qacitsd.toml").read_text()
    config = (config.replace("/opt/qacitsd", str(ROOT)).replace("/etc/qacitsd", str(etc))
              .replace("tcp://127.0.0.1:5570", "tcp://127.0.0.1:*")
              .replace("tcp://127.0.0.1:5571", "tcp://127.0.0.1:*"))
    for name, port in (("camera", "5580"), ("telescope", "5581")):
        if instruments:
            config = config.replace(f"tcp://127.0.0.1:{port}", instruments[name])
    (etc / "qacitsd.toml").write_text(config)
    argv = _exec_start(_unit_text("qacitsd.service", etc), tmp_path / "state")
    assert argv[1:3] == ["--config", str(etc / "qacitsd.toml")]
    env = {**os.environ, "NOTIFY_SOCKET": str(notify.path), "WATCHDOG_USEC": "200000",
           "CREDENTIALS_DIRECTORY": str(creds)}
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env,
                            cwd=ROOT, text=True)
    try:
        notify.wait_for("READY=1")
        line = proc.stdout.readline() if proc.stdout else ""
        assert '"curve": true' in line
        ready = json.loads(line)
        yield UnitDaemon(proc, etc, ready["command"], ready["telemetry"])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


def test_the_daemon_unit_runs_by_hand_notifies_and_stops_cleanly(tmp_path: Path,
                                                                 notify: NotifySocket) -> None:
    with unit_daemon(tmp_path, notify) as daemon:
        # no instruments run: reported in STATUS, and the daemon serves all the same
        assert any("STATUS=idle; not answering: camera, telescope" in m
                   for m in notify.messages)
        notify.wait_for("WATCHDOG=1")
        # an observer with a key in the allow-list talks to it through the unit's config
        status = daemon.qacits("status", "--json")
        assert status.returncode == 0, status.stderr
        assert json.loads(status.stdout)["state"] == "idle"
        assert daemon.stop(notify) == 0
        assert (tmp_path / "state" / "qacitsd").is_dir()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_daemon_unit_survives_a_simulator_restart(tmp_path: Path,
                                                      notify: NotifySocket) -> None:
    from qacitsd import launch

    etc = tmp_path / "etc"
    _keys(etc, tmp_path / "credentials")
    # the simulator as its unit runs it: CURVE on every port, the daemon's key allowed
    curve = ["--curve-secret-key", str(etc / "curve" / "sim.key_secret"),
             "--curve-allowed-dir", str(etc / "curve" / "sim-clients")]
    sim = launch.start("qacits-sim", launch.sim_argv(scenario="keck-oct2015", profile="fast",
                                                      extra=curve),
                       tmp_path / "sim.log")
    again = None
    try:
        with unit_daemon(tmp_path, notify, instruments=sim.ready) as daemon:
            assert any("STATUS=idle" in m and "not answering" not in m
                       for m in notify.messages), notify.messages
            sim.stop()   # systemctl restart qacits-sim
            again = launch.start("qacits-sim", launch.sim_argv(
                scenario="keck-oct2015", profile="fast",
                endpoints={k: sim.ready[k] for k in ("camera", "telescope", "control")},
                extra=curve), tmp_path / "sim-again.log")
            started = daemon.qacits("start", "science.frames=2")
            assert started.returncode == 0, started.stderr
            watched = daemon.qacits("watch", "--until-idle", "--terse", timeout_s=240.0)
            assert watched.returncode == 0, watched.stdout[-2000:] + watched.stderr
            status = json.loads(daemon.qacits("status", "--json").stdout)
            assert status["last_outcome"]["outcome"] == "completed", status
            assert status["science_frames"] == 2
            notify.wait_for("WATCHDOG=1")
            assert daemon.stop(notify) == 0
    finally:
        if again is not None:
            again.stop()
        sim.stop()
