"""qacitsd.health on fake instruments and a fake clock: ok, down, lost, overdue, restarts."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from instruments.errors import InstrumentRestarted
from qacitsd.health import HealthMonitor

pytestmark = pytest.mark.timeout(30)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Fake:
    """An instrument whose ping answers, fails, hangs or reports a restart, as told."""

    def __init__(self, boot: str = "boot-1") -> None:
        self.boot = boot
        self.mode = "answer"
        self.gate: asyncio.Event | None = None

    async def ping(self) -> dict[str, Any]:
        if self.gate is not None:
            await self.gate.wait()
        if self.mode == "hang":
            await asyncio.sleep(3600)
        if self.mode == "error":
            raise ConnectionError("refused")
        if self.mode == "restarted":
            self.mode = "answer"
            raise InstrumentRestarted("x", "ep", "boot-1", self.boot)
        return {"boot_id": self.boot}


def _monitor(clock: Clock, **instruments: Fake) -> HealthMonitor:
    return HealthMonitor(instruments, interval_s=2.0, timeout_s=0.01, margin_s=10.0,
                         clock=clock)


async def test_ok_then_down_then_lost_after_the_margin() -> None:
    clock, cam = Clock(), Fake()
    mon = _monitor(clock, camera=cam)
    assert mon.state("camera") == "unknown"
    await mon.check()
    assert mon.state("camera") == "ok" and mon.as_dict()["camera"]["boot_id"] == "boot-1"
    cam.mode = "hang"
    clock.t += 2.0
    await mon.check()
    health = mon.as_dict()["camera"]
    assert health["state"] == "down" and not health["ok"]
    assert "no answer to ping" in health["error"] and health["down_for_s"] == pytest.approx(2.0)
    assert mon.lost() == []                       # silent 2 s: down, not lost yet
    clock.t += 9.0
    await mon.check()
    (name, why), = mon.lost()
    assert name == "camera" and "no answer for 11.0 s" in why


async def test_an_old_answer_is_not_ok_even_without_a_failed_ping() -> None:
    clock, cam = Clock(), Fake()
    mon = _monitor(clock, camera=cam)
    await mon.check()
    clock.t += mon.fresh_s + 0.1                  # the pinger stopped (a bug, a wedged loop)
    assert mon.state("camera") == "down"


async def test_any_answered_call_counts_and_an_error_reply_is_down() -> None:
    clock, cam = Clock(), Fake()
    mon = _monitor(clock, camera=cam)
    cam.mode = "error"
    await mon.check()
    assert mon.state("camera") == "down" and "refused" in mon.as_dict()["camera"]["error"]
    cam.mode = "answer"
    clock.t += 1.0
    mon.answered("camera")                        # an exposure came back
    await mon.check()
    assert mon.state("camera") == "ok" and mon.lost() == []


async def test_a_restart_is_reported_once_even_by_two_rounds_at_once() -> None:
    clock, tel = Clock(), Fake("boot-1")
    mon = _monitor(clock, telescope=tel)
    await mon.check()
    tel.boot = "boot-2"
    seen: list[dict[str, Any]] = []

    async def hook(name: str, info: dict[str, Any]) -> None:
        seen.append(info)

    mon.on_change.append(hook)
    tel.mode = "restarted"
    tel.gate = asyncio.Event()
    rounds = [asyncio.create_task(mon.check()) for _ in range(2)]
    await asyncio.sleep(0)
    tel.gate.set()
    await asyncio.gather(*rounds)
    assert [i["restarted"] for i in seen] == [True]
    assert mon.as_dict()["telescope"]["restarts"] == 1


async def test_a_restart_seen_as_a_new_boot_id_and_as_restarted_counts_once() -> None:
    clock, tel = Clock(), Fake("boot-1")
    mon = _monitor(clock, telescope=tel)
    await mon.check()
    tel.boot = "boot-2"            # one ping answers plainly with the new boot id …
    await mon.check()
    tel.mode = "restarted"         # … and the other, in flight with it, as InstrumentRestarted
    await mon.check()
    assert mon.as_dict()["telescope"]["restarts"] == 1


async def test_an_exposure_is_overdue_only_beyond_its_duration_and_the_margin() -> None:
    clock = Clock()
    mon = _monitor(clock, camera=Fake())
    mon.exposure_started(46.0)
    clock.t += 50.0
    assert mon.exposure_dict() == {"elapsed_s": 50.0, "expected_s": 46.0, "overdue_s": None}
    clock.t += 10.0
    assert mon.exposure_dict()["overdue_s"] == pytest.approx(14.0)
    assert mon.brief()["camera"]["exposure_overdue_s"] == pytest.approx(14.0)
    mon.exposure_ended()
    assert mon.exposure_dict() is None


async def test_a_known_down_instrument_gets_the_short_ping() -> None:
    clock, cam = Clock(), Fake()
    mon = HealthMonitor({"camera": cam}, interval_s=2.0, timeout_s=5.0, margin_s=10.0,
                        clock=clock)
    cam.mode = "error"
    await mon.check()
    cam.mode = "hang"
    await asyncio.wait_for(mon.check(down_timeout_s=0.01), 1.0)   # not the 5 s timeout
    assert "within 0.01 s" in mon.as_dict()["camera"]["error"]
