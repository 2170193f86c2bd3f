"""The daemon and the simulator as real processes for the hardware-in-the-loop tests.

They run as the service does (systemd/): CURVE on every port of both, the daemon a CURVE client
of the simulator.  `daemon_client` and `sim_client` make clients with the rig's keys.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from instruments.zmq_client import RequestClient
from qacitsd import launch
from qacitsd.client import DaemonClient

TOKEN = "hil-test@localhost/1"


@dataclass
class Rig:
    """A simulator, a daemon on it, and clients of both."""

    sim: launch.Process
    daemon: launch.Process
    data_root: Path
    client: DaemonClient
    control: RequestClient

    async def truth(self) -> dict[str, Any]:
        """The simulator's truth now (its control port)."""
        return dict((await self.control.request("truth")).result)

    async def wait_state(self, states: set[str], timeout_s: float = 120.0) -> dict[str, Any]:
        """Wait for a telemetry state change into one of `states` (status when none comes)."""
        deadline = time.monotonic() + timeout_s
        async with self.client.subscribe(["state"]) as sub:
            while True:
                status = await self.client.request("status")
                if status["state"] in states:
                    return status
                if time.monotonic() > deadline:
                    raise TimeoutError(f"daemon still {status['state']!r}, wanted {states}")
                await sub.next(timeout_s=1.0)   # woken by the next state event

    async def run_to_end(self, params: dict[str, Any], timeout_s: float = 240.0
                         ) -> dict[str, Any]:
        """Start a sequence and wait for its end (the `sequence` end event, or `status`)."""
        deadline = time.monotonic() + timeout_s
        async with self.client.subscribe(["sequence", "state"]) as sub:
            started = await self.client.request("start", {"params": params})
            while True:
                status = await self.client.request("status")
                last = status.get("last_outcome") or {}
                if last.get("sequence_id") == started["sequence_id"]:
                    return {**last, "status": status}
                if status["state"] == "fault":
                    return {"outcome": "fault", "status": status}
                if time.monotonic() > deadline:
                    raise TimeoutError(f"sequence still {status['state']!r}")
                await sub.next(timeout_s=1.0)


def daemon_config(tmp: Path, overrides: dict[str, dict[str, Any]]) -> Path:
    """A copy of config/qacitsd.toml with some tables' keys changed (model path made absolute)."""
    return launch.write_daemon_config(tmp / "qacitsd.toml", overrides)


def _merged(*docs: dict[str, dict[str, Any]] | None) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for doc in docs:
        for table, values in (doc or {}).items():
            out.setdefault(table, {}).update(values)
    return out


def start_rig(tmp: Path, *, scenario: str = "keck-oct2015", profile: str = "fast",
              config: dict[str, dict[str, Any]] | None = None,
              preexec: Callable[[], None] | None = None,
              sim_endpoints: dict[str, str] | None = None,
              operators: tuple[str, ...] = (),
              observers: tuple[str, ...] = ("observer",),
              ) -> tuple[launch.Process, launch.Process]:
    """The two processes, each ready (its JSON ready line read), CURVE on every link; both
    carry the keys (`Process.curve`)."""
    keys = launch.make_curve_keys(tmp / "curve", observers=observers, strangers=("stranger",))
    sim = launch.start("qacits-sim", launch.sim_argv(scenario=scenario, profile=profile,
                                                      endpoints=sim_endpoints,
                                                      extra=keys.sim_args()),
                       tmp / "sim.log")
    sim.curve = keys
    cfg = str(daemon_config(tmp, _merged(keys.daemon_config(operators), config)))
    try:
        daemon = launch.start("qacitsd", launch.daemon_argv(
            camera=sim.ready["camera"], telescope=sim.ready["telescope"],
            data_root=tmp / "data", config=cfg), tmp / "qacitsd.log", preexec=preexec)
    except Exception:
        sim.stop()
        raise
    daemon.curve = keys
    return sim, daemon


def daemon_client(daemon: launch.Process, *, who: str | None = "observer",
                  token: str = TOKEN, **kwargs: Any) -> DaemonClient:
    """A client of the rig's daemon with `who`'s key (None: no key at all)."""
    assert daemon.curve is not None
    kwargs.setdefault("timeout_s", 20.0)
    return DaemonClient(daemon.ready["command"], token=token,
                        telemetry_endpoint=daemon.ready["telemetry"],
                        curve=daemon.curve.to_daemon(who) if who else None, **kwargs)


def sim_client(sim: launch.Process, port: str = "control", *, who: str | None = "control",
               **kwargs: Any) -> RequestClient:
    """A client of one of the rig's simulator ports with `who`'s key (None: no key)."""
    assert sim.curve is not None
    kwargs.setdefault("timeout_s", 20.0)
    return RequestClient(sim.ready[port], name=port,
                         curve=sim.curve.to_sim(who) if who else None, **kwargs)


@pytest.fixture
def rig_factory(tmp_path: Path) -> Iterator[Callable[..., tuple[launch.Process,
                                                                 launch.Process]]]:
    """Start simulator + daemon pairs; all are stopped at teardown."""
    started: list[launch.Process] = []

    def factory(**kwargs: Any) -> tuple[launch.Process, launch.Process]:
        sim, daemon = start_rig(tmp_path / f"rig{len(started)}", **kwargs)
        started.extend([daemon, sim])
        return sim, daemon

    yield factory
    for proc in started:
        proc.stop()


@pytest.fixture
async def rig(rig_factory: Callable[..., tuple[launch.Process, launch.Process]],
              tmp_path: Path) -> AsyncIterator[Rig]:
    """keck-oct2015 on the fast profile, a daemon on it, and clients."""
    sim, daemon = rig_factory()
    client = daemon_client(daemon)
    control = sim_client(sim)
    yield Rig(sim, daemon, tmp_path / "rig0" / "data", client, control)
    client.close()
    control.close()
