"""Start `qacits-sim serve` and `qacitsd` as processes and wait for their JSON ready lines, and
the CURVE keys that make every link between them (and their clients) authenticated."""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from instruments.zmq_curve import CurveClient

READY_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 20.0
FREE_PORT = "tcp://127.0.0.1:*"


@dataclass
class Process:
    """A child process that announced itself with one JSON line on stdout."""

    name: str
    proc: subprocess.Popen[str]
    ready: dict[str, Any]
    stderr_path: Path
    argv: list[str] = field(default_factory=list)
    curve: CurveKeys | None = None   # the keys it was started with (None: no CURVE)

    @property
    def pid(self) -> int:
        """The child's process id."""
        return int(self.proc.pid)

    def alive(self) -> bool:
        """Whether it still runs."""
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """Signal it and wait (bounded; SIGKILL after the timeout); its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return int(self.proc.returncode)

    def kill(self) -> None:
        """SIGKILL: it vanishes without closing anything."""
        self.stop(signal.SIGKILL)

    def log_tail(self, n_chars: int = 3000) -> str:
        """The end of its stderr (structlog JSON), for error messages."""
        try:
            return self.stderr_path.read_text(errors="replace")[-n_chars:]
        except OSError:
            return ""


def start(name: str, argv: list[str], stderr_path: Path, *, cwd: Path | None = None,
          env: dict[str, str] | None = None, timeout_s: float = READY_TIMEOUT_S,
          preexec: Callable[[], None] | None = None) -> Process:
    """Run argv, wait for its first stdout line (JSON with "event": "ready"), return it.

    `preexec` runs in the child before it executes (e.g. resource limits for a fault test).
    """
    stderr_path.parent.mkdir(parents=True, exist_ok=True)
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    with stderr_path.open("w") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True,
                                cwd=cwd, env=full_env, preexec_fn=preexec)
    lines: queue.Queue[str] = queue.Queue()
    stdout = proc.stdout
    assert stdout is not None
    threading.Thread(target=lambda: lines.put(stdout.readline()), daemon=True).start()
    try:
        line = lines.get(timeout=timeout_s)
    except queue.Empty:
        proc.kill()
        proc.wait(STOP_TIMEOUT_S)
        raise RuntimeError(f"{name} gave no ready line within {timeout_s:g} s; see "
                           f"{stderr_path}") from None
    if not line:
        proc.wait(STOP_TIMEOUT_S)
        raise RuntimeError(f"{name} exited with status {proc.returncode} before it was ready; "
                           f"see {stderr_path}:\n" + stderr_path.read_text()[-2000:])
    try:
        ready = json.loads(line)
    except ValueError:
        proc.kill()
        raise RuntimeError(f"{name} printed {line[:200]!r} instead of its ready line") from None
    if ready.get("event") != "ready":
        proc.kill()
        raise RuntimeError(f"{name} printed {ready!r} instead of its ready line")
    return Process(name, proc, ready, stderr_path, argv)


def sim_argv(*, scenario: str, profile: str, time_scale: float = 0.0,
             config: str | None = None, endpoints: dict[str, str] | None = None,
             extra: list[str] | None = None) -> list[str]:
    """The command line of `qacits-sim serve` on free loopback ports by default."""
    eps = {"camera": FREE_PORT, "telescope": FREE_PORT, "control": FREE_PORT,
           **(endpoints or {})}
    argv = [sys.executable, "-m", "sim.cli", "serve", "--scenario", scenario,
            "--profile", profile, "--time-scale", f"{time_scale:g}",
            "--camera-endpoint", eps["camera"], "--telescope-endpoint", eps["telescope"],
            "--control-endpoint", eps["control"]]
    if config is not None:
        argv += ["--config", config]
    return argv + list(extra or [])


def daemon_argv(*, camera: str, telescope: str, data_root: Path, config: str | None = None,
                command: str = FREE_PORT, telemetry: str = FREE_PORT,
                extra: list[str] | None = None) -> list[str]:
    """The command line of `qacitsd` against the given instruments."""
    argv = [sys.executable, "-m", "qacitsd.app", "--camera-endpoint", camera,
            "--telescope-endpoint", telescope, "--command-endpoint", command,
            "--telemetry-endpoint", telemetry, "--data-root", str(data_root)]
    if config is not None:
        argv += ["--config", config]
    return argv + list(extra or [])


# --------------------------------------------------------------------------------------------
# CURVE on every link: the key layout systemd/qacitsd.toml describes, in one directory


@dataclass(frozen=True)
class CurveKeys:
    """Key pairs and allow-lists for a simulator and a daemon that speak CURVE only: the
    simulator admits the daemon (and `control`, for a harness's truth), the daemon admits its
    observers.  Made by `make_curve_keys`."""

    root: Path

    def secret(self, name: str) -> Path:
        """The secret key file of `name` (qacitsd, sim, control or an observer)."""
        return self.root / f"{name}.key_secret"

    def public(self, name: str) -> Path:
        """The public key file of `name`."""
        return self.root / f"{name}.key"

    @property
    def sim_clients(self) -> Path:
        """The simulator's allow-list."""
        return self.root / "sim-clients"

    @property
    def daemon_clients(self) -> Path:
        """The daemon's allow-list."""
        return self.root / "clients"

    def sim_args(self) -> list[str]:
        """`qacits-sim serve` options: CURVE on every port."""
        return ["--curve-secret-key", str(self.secret("sim")),
                "--curve-allowed-dir", str(self.sim_clients)]

    def daemon_config(self, operators: tuple[str, ...] = ()) -> dict[str, dict[str, Any]]:
        """qacitsd.toml tables: CURVE on its sockets and towards both instruments."""
        sim_public = str(self.public("sim"))
        return {"auth": {"curve": True, "secret_key_file": str(self.secret("qacitsd")),
                         "allowed_clients_dir": str(self.daemon_clients),
                         "public_key_file": str(self.public("qacitsd")),
                         "operators": list(operators)},
                "camera": {"server_public_key_file": sim_public},
                "telescope": {"server_public_key_file": sim_public}}

    def to_daemon(self, who: str = "observer") -> CurveClient:
        """A client of the daemon with `who`'s key."""
        from instruments.zmq_curve import CurveClient, load_keypair, load_public_key

        return CurveClient(load_keypair(self.secret(who)),
                           load_public_key(self.public("qacitsd")))

    def to_sim(self, who: str = "control") -> CurveClient:
        """A client of the simulator with `who`'s key (`control`, or the daemon's)."""
        from instruments.zmq_curve import CurveClient, load_keypair, load_public_key

        return CurveClient(load_keypair(self.secret(who)), load_public_key(self.public("sim")))


def make_curve_keys(directory: Path, *, observers: tuple[str, ...] = ("observer",),
                    strangers: tuple[str, ...] = ()) -> CurveKeys:
    """Key pairs for the daemon, the simulator, a `control` harness, each observer (allowed by
    the daemon) and each stranger (allowed by nobody), with both allow-lists, in `directory`
    (secret files mode 0600)."""
    from instruments.zmq_curve import create_keypair

    keys = CurveKeys(Path(directory))
    for allow in (keys.sim_clients, keys.daemon_clients):
        allow.mkdir(parents=True, exist_ok=True)
    for name in ("qacitsd", "sim", "control", *observers, *strangers):
        create_keypair(keys.root, name)
    for name in ("qacitsd", "control"):
        shutil.copy(keys.public(name), keys.sim_clients / f"{name}.key")
    for name in observers:
        shutil.copy(keys.public(name), keys.daemon_clients / f"{name}.key")
    return keys


def write_daemon_config(path: Path, overrides: Mapping[str, Mapping[str, Any]],
                        base: Path | None = None) -> Path:
    """A copy of qacitsd.toml (`base`, default the config directory's) with some tables' keys
    changed ("sequence.science" names a sub-table), the model path made absolute."""
    import tomli_w

    from qacitsd.settings import load_settings

    settings = load_settings(base)
    doc = tomllib.loads(Path(settings.source).read_text())
    doc.setdefault("model", {})["path"] = str(settings.model_path)
    for table, values in overrides.items():
        node = doc
        for part in table.split("."):
            node = node.setdefault(part, {})
        node.update(values)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(tomli_w.dumps(doc))
    return path
