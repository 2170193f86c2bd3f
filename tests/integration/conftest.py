"""Start `qacits-sim serve` as a real process on free loopback ports; wait for its ready line."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 15.0


@dataclass
class SimProcess:
    """A running `qacits-sim serve` and the endpoints its ready line announced."""

    proc: subprocess.Popen[str]
    ready: dict[str, Any]
    stderr_path: Path
    argv: list[str] = field(default_factory=list)

    @property
    def camera(self) -> str:
        return str(self.ready["camera"])

    @property
    def telescope(self) -> str:
        return str(self.ready["telescope"])

    @property
    def control(self) -> str:
        return str(self.ready["control"])

    def stop(self, sig: int = signal.SIGTERM) -> int:
        """Signal the process and wait (bounded) for it; returns its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(STOP_TIMEOUT_S)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return int(self.proc.returncode)

    def kill(self) -> None:
        """SIGKILL: the server vanishes without closing anything."""
        self.proc.kill()
        self.proc.wait(STOP_TIMEOUT_S)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def _read_ready(proc: subprocess.Popen[str], stderr_path: Path) -> dict[str, Any]:
    """The first stdout line, read in a helper thread so the wait is bounded."""
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    stdout = proc.stdout
    threading.Thread(target=lambda: lines.put(stdout.readline()), daemon=True).start()
    try:
        line = lines.get(timeout=READY_TIMEOUT_S)
    except queue.Empty:
        proc.kill()
        raise RuntimeError(f"qacits-sim gave no ready line in {READY_TIMEOUT_S} s; stderr:\n"
                           + stderr_path.read_text()[-3000:]) from None
    if not line:
        proc.wait(STOP_TIMEOUT_S)
        raise RuntimeError(f"qacits-sim exited ({proc.returncode}) before ready; stderr:\n"
                           + stderr_path.read_text()[-3000:])
    ready = json.loads(line)
    assert ready["event"] == "ready", ready
    return ready


def start_sim(tmp_path: Path, *, scenario: str = "ideal", endpoints: dict[str, str] | None = None,
              extra: list[str] | None = None) -> SimProcess:
    """Start `qacits-sim serve --profile fast` and return once it has printed its ready line."""
    eps = {"camera": "tcp://127.0.0.1:*", "telescope": "tcp://127.0.0.1:*",
           "control": "tcp://127.0.0.1:*", **(endpoints or {})}
    argv = [sys.executable, "-m", "sim.cli", "serve", "--profile", "fast", "--scenario", scenario,
            "--camera-endpoint", eps["camera"], "--telescope-endpoint", eps["telescope"],
            "--control-endpoint", eps["control"], *(extra or [])]
    n = len(list(tmp_path.glob("sim-*.stderr")))
    stderr_path = tmp_path / f"sim-{n}.stderr"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with stderr_path.open("w") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True, env=env)
    return SimProcess(proc, _read_ready(proc, stderr_path), stderr_path, argv)


@pytest.fixture
def sim_factory(tmp_path: Path) -> Iterator[Callable[..., SimProcess]]:
    """Start any number of simulators; all are stopped at teardown."""
    started: list[SimProcess] = []

    def factory(**kwargs: Any) -> SimProcess:
        sim = start_sim(tmp_path, **kwargs)
        started.append(sim)
        return sim

    yield factory
    for sim in started:
        sim.stop()


@pytest.fixture
def sim(sim_factory: Callable[..., SimProcess]) -> SimProcess:
    """`qacits-sim serve --profile fast --scenario ideal` on free loopback ports."""
    return sim_factory()


@pytest.fixture(scope="module")
def shared_sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimProcess]:
    """One simulator for a whole test module (tests reset it with `scenario load`)."""
    sim = start_sim(tmp_path_factory.mktemp("shared-sim"))
    yield sim
    sim.stop()
