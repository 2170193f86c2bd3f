"""The daemon and the simulator as real processes for the hardware-in-the-loop tests.

They run as the service does (systemd/): CURVE on every port of both, the daemon a CURVE client
of the simulator.  `daemon_client` and `sim_client` make clients with the rig's keys.
"""

from __future__ import annotations

import math
import sys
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

    @classmethod
    def connect(cls, sim: launch.Process, daemon: launch.Process, data_root: Path) -> Rig:
        """Clients of these processes (close() them)."""
        return cls(sim, daemon, data_root, daemon_client(daemon), sim_client(sim))

    def close(self) -> None:
        """Close both clients."""
        self.client.close()
        self.control.close()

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


class SimView:
    """The simulator's own view: its telescope (moves counted) and its camera (exposures)."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.tel = sim_client(rig.sim, "telescope")
        self.cam = sim_client(rig.sim, "camera")

    async def moves(self) -> int:
        return int((await self.tel.request("position")).result["n_offsets"])

    async def actual_px(self) -> tuple[float, float]:
        a = (await self.rig.truth())["offsets_actual_px"]
        return (float(a[0]), float(a[1]))

    async def exposing(self) -> set[str]:
        return set((await self.cam.request("status")).result["exposing"])

    async def until_exposing_other_than(self, before: set[str], timeout_s: float = 60.0
                                        ) -> str:
        """The id of an exposure that began after `before` was seen (one round trip a poll)."""
        deadline = time.monotonic() + timeout_s
        while True:
            now = await self.exposing() - before
            if now:
                return sorted(now)[0]
            assert time.monotonic() < deadline, "the daemon started no new exposure"

    async def until_idle_camera(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while await self.exposing():
            assert time.monotonic() < deadline, "the camera never ended its exposure"

    async def until_moves(self, n: int, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while await self.moves() < n:
            assert time.monotonic() < deadline, f"the telescope never reached {n} moves"

    async def stall_next_exposure(self, inject: dict[str, Any] | None = None) -> str:
        """Pause the daemon at its frame boundary, arm a stall (and `inject`), resume it, and
        return the id of the exposure that then hangs: the daemon is mid-exposure, with no
        move under way, until it is aborted (no race with an exposure already in flight)."""
        client = self.rig.client
        await client.request("pause")
        await self.rig.wait_state({"paused"}, timeout_s=60.0)
        await self.rig.control.request("inject", {"stall_expose_s": 60.0, **(inject or {})})
        before = await self.exposing()
        await client.request("resume")
        return await self.until_exposing_other_than(before)

    def close(self) -> None:
        self.tel.close()
        self.cam.close()


# the simulator's pointing error per offset is 1 mas rms per axis (0.1 px): a star brought back
# lands within a few of those of where it was
BACK_PX = 0.6


def near_px(a: tuple[float, float], b: tuple[float, float], tol: float = BACK_PX) -> bool:
    """Whether two positions (px) are within `tol` of each other."""
    return math.hypot(a[0] - b[0], a[1] - b[1]) < tol


def report(capsys: pytest.CaptureFixture[str], text: str) -> None:
    """A measured figure on the test's output (timings are reported, never asserted)."""
    with capsys.disabled():
        sys.stderr.write(f"\n[{text}]\n")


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
    try:
        daemon = start_daemon(sim, tmp, config=config, operators=operators, preexec=preexec)
    except Exception:
        sim.stop()
        raise
    return sim, daemon


def start_daemon(sim: launch.Process, tmp: Path, *,
                 config: dict[str, dict[str, Any]] | None = None,
                 operators: tuple[str, ...] = (),
                 preexec: Callable[[], None] | None = None) -> launch.Process:
    """A daemon on `sim`'s instruments with the rig's keys (CURVE on every link), ready."""
    keys = sim.curve
    assert keys is not None
    cfg = str(daemon_config(tmp, _merged(keys.daemon_config(operators), config)))
    daemon = launch.start("qacitsd", launch.daemon_argv(
        camera=sim.ready["camera"], telescope=sim.ready["telescope"],
        data_root=tmp / "data", config=cfg), tmp / "qacitsd.log", preexec=preexec)
    daemon.curve = keys
    return daemon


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


def module_processes(tmp_path_factory: pytest.TempPathFactory, name: str,
                     config: dict[str, dict[str, Any]] | None = None
                     ) -> Iterator[tuple[launch.Process, launch.Process, Path]]:
    """One simulator and one daemon for a module's tests (for a module-scoped fixture)."""
    tmp = tmp_path_factory.mktemp(name)
    sim, daemon = start_rig(tmp, config=config)
    yield sim, daemon, tmp
    daemon.stop()
    sim.stop()


async def until_event(rig: Rig, topics: list[str], accept: Callable[[str, dict[str, Any]], bool],
                      timeout_s: float = 60.0) -> dict[str, Any]:
    """The data of the next telemetry event that `accept` takes (waited for, never slept for)."""
    deadline = time.monotonic() + timeout_s
    async with rig.client.subscribe(topics) as sub:
        while True:
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"no such event on {topics} within {timeout_s:g} s"
            got = await sub.next(timeout_s=remaining)
            if got is not None and accept(*got):
                return got[1]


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
    rig = Rig.connect(sim, daemon, tmp_path / "rig0" / "data")
    yield rig
    rig.close()
