"""Abort against real processes: answered at once whatever the camera does, no telescope move
after its acknowledgement but the star's return, in every phase; where the star ends is read
from the simulator's truth (`offsets_actual_px`), not from the daemon's account."""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest

from qacitsd import launch
from tests.hil.conftest import Rig, SimView, module_processes, near_px, report

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def processes(tmp_path_factory: pytest.TempPathFactory
              ) -> Iterator[tuple[launch.Process, launch.Process, Path]]:
    """One simulator and one daemon for the module (each test leaves the daemon idle)."""
    yield from module_processes(tmp_path_factory, "abort")


@pytest.fixture
async def rig(processes: tuple[launch.Process, launch.Process, Path]) -> AsyncIterator[Rig]:
    sim, daemon, tmp = processes
    r = Rig.connect(sim, daemon, tmp / "data")
    try:
        yield r
        assert (await r.client.request("status"))["state"] == "idle"
    finally:
        r.close()


@pytest.fixture
def sim(rig: Rig) -> Iterator[SimView]:
    s = SimView(rig)
    yield s
    s.close()


# ------------------------------------------------------------------------------ the sky nod


async def test_abort_mid_sky_nod_brings_the_star_back_where_it_was(rig: Rig, sim: SimView,
                                                                   capsys) -> None:
    start_px, moves = await sim.actual_px(), await sim.moves()
    await rig.control.request("inject", {"offset_delay_s": 10.0})   # the nod settles slowly
    await rig.client.request("start", {"params": {"science.frames": 2}})
    await sim.until_moves(moves + 1)                 # the nod is under way
    away = await sim.actual_px()
    assert not near_px(away, start_px, 100.0)          # the star is off the detector
    t0 = time.monotonic()
    await rig.client.request("abort", {"reason": "mid-nod"})
    reply_s = time.monotonic() - t0
    status = await rig.wait_state({"idle"}, timeout_s=60.0)
    end_px = await sim.actual_px()
    assert near_px(end_px, start_px), (end_px, start_px)
    assert await sim.moves() == moves + 2            # the nod and its return, nothing else
    returned = status["moves"]["returned"]
    assert returned["outcome"] == "done" and returned["opened_by"] == "sky_nod"
    report(capsys, f"abort mid sky nod: reply after {reply_s * 1e3:.0f} ms; the star ends "
                    f"{math.hypot(end_px[0] - start_px[0], end_px[1] - start_px[1]):.2f} px "
                    f"from where it was (truth), after the nod took it "
                    f"{math.hypot(away[0] - start_px[0], away[1] - start_px[1]):.0f} px away")


# ------------------------------------------------------------------------------ every phase


PHASES = {
    # phase: the event after which the next exposure stalls (the abort comes during it)
    "calibration": lambda t, d: t == "state" and d["state"] == "calibrating",
    "optimization": lambda t, d: t == "state" and d["state"] == "optimizing",
    "science": lambda t, d: t == "frame" and d.get("kind") == "science",
}


@pytest.mark.parametrize("phase", list(PHASES))
async def test_no_move_after_the_abort_but_the_return(rig: Rig, sim: SimView, phase: str,
                                                      capsys) -> None:
    armed_after = PHASES[phase]
    anchor_px = await sim.actual_px()   # where the star is before the sequence's nods
    async with rig.client.subscribe(["sequence", "state", "frame"]) as sub:
        await rig.client.request("start", {"params": {"science.frames": 0}})
        while True:
            got = await sub.next(timeout_s=60.0)
            assert got is not None
            if armed_after(*got):
                break
    await sim.stall_next_exposure()
    at_ack_px, moves = await sim.actual_px(), await sim.moves()
    reply = await rig.client.request("abort", {"reason": f"abort in {phase}"})
    assert reply["state"] in ("aborting", "idle")
    status = await rig.wait_state({"idle"}, timeout_s=60.0)
    end_px, after = await sim.actual_px(), await sim.moves()
    away = phase == "calibration"   # the star is off the vortex for the sky frames
    assert after - moves == (1 if away else 0), (phase, moves, after)
    assert near_px(end_px, anchor_px if away else at_ack_px), (phase, end_px, anchor_px)
    assert status["last_outcome"]["outcome"] == "aborted"
    if away:
        assert status["moves"]["returned"]["outcome"] == "done"
    ref = anchor_px if away else at_ack_px
    report(capsys, f"abort in {phase}: {after - moves} move(s) after the acknowledgement; "
                    f"the star ends {math.hypot(end_px[0] - ref[0], end_px[1] - ref[1]):.2f} px "
                    f"from {'where it was before the nods' if away else 'where it was then'}")


# ------------------------------------------------------------------------------ --leave, return


def _qacits(rig: Rig, *args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    keys = rig.daemon.curve
    assert keys is not None
    return subprocess.run([str(BIN / "qacits"), "--endpoint", rig.daemon.ready["command"],
                           "--server-key", str(keys.public("qacitsd")),
                           "--curve-key", str(keys.secret("observer")), "--timeout", "20",
                           *args], capture_output=True, text=True, timeout=60, env=env,
                          check=False)


async def test_abort_leave_then_qacits_return_from_the_command_line(rig: Rig, sim: SimView,
                                                                    tmp_path: Path) -> None:
    env = {**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)}
    start_px, moves = await sim.actual_px(), await sim.moves()
    before = await sim.exposing()
    await rig.control.request("inject", {"stall_expose_s": 60.0})   # the first sky frame
    done = await asyncio.to_thread(_qacits, rig, "start", "science.frames=2", env=env)
    assert done.returncode == 0, done.stderr
    await sim.until_exposing_other_than(before)      # the star is away, for the sky frames
    done = await asyncio.to_thread(_qacits, rig, "abort", "--leave", "look", "at", "it", env=env)
    assert done.returncode == 0, done.stderr
    assert "left where it is" in done.stdout
    status = await rig.wait_state({"idle"}, timeout_s=60.0)
    assert status["moves"]["returned"]["outcome"] == "left"
    assert await sim.moves() == moves + 1 and not near_px(await sim.actual_px(), start_px, 100.0)
    shown = await asyncio.to_thread(_qacits, rig, "status", env=env)
    assert "STAR AWAY since the sky_nod" in shown.stdout, shown.stdout
    refused = await asyncio.to_thread(_qacits, rig, "offset", "-600", "-600", env=env)
    assert refused.returncode == 1 and "max_offset_px" in refused.stderr
    done = await asyncio.to_thread(_qacits, rig, "return", env=env)
    assert done.returncode == 0, done.stderr
    assert "returned to the position before the sequence's first move" in done.stdout
    assert near_px(await sim.actual_px(), start_px)
    assert await sim.moves() == moves + 2
    # `return` took control for a lease: hand it back for the module's next tests
    done = await asyncio.to_thread(_qacits, rig, "unlock", env=env)
    assert done.returncode == 0, done.stderr


# ------------------------------------------------------------------------------ a slow camera
# (last in the module: the 10 s camera is still answering its abort when the module ends)


@pytest.mark.parametrize("camera_abort_s", [1.0, 10.0])
async def test_abort_is_answered_before_a_slow_camera_answers_it(rig: Rig, sim: SimView, capsys,
                                                                  camera_abort_s: float) -> None:
    async with rig.client.subscribe(["frame", "state"]) as sub:
        await rig.client.request("start", {"params": {"science.frames": 0}})
        while True:
            got = await sub.next(timeout_s=60.0)
            assert got is not None
            if got[1].get("kind") == "science":
                break
        stalled = await sim.stall_next_exposure({"abort_delay_s": camera_abort_s})
        moves = await sim.moves()
        t0 = time.monotonic()
        reply = await rig.client.request("abort", {"reason": f"slow camera {camera_abort_s:g}"})
        reply_s = time.monotonic() - t0
        # the camera has not acted on the abort yet: the daemon did not wait for it
        assert stalled in await sim.exposing()
        assert reply["state"] in ("aborting", "idle")
        while (await rig.client.request("status"))["state"] != "idle":
            await sub.next(timeout_s=5.0)
        idle_s = time.monotonic() - t0
        if camera_abort_s >= 10.0:
            assert stalled in await sim.exposing()   # idle before the camera answered
    assert await sim.moves() == moves             # no move after the abort (none was needed)
    status = await rig.client.request("status")
    last = status["last_outcome"]
    assert last["outcome"] == "aborted" and last["reason"] == f"slow camera {camera_abort_s:g}"
    # with CURVE the operator is the key's name; the host is what the token says
    assert last["abort"]["operator"] == "observer" and last["abort"]["host"] == "localhost"
    report(capsys, f"camera answering abort after {camera_abort_s:g} s: reply after "
                   f"{reply_s * 1e3:.0f} ms, idle after {idle_s * 1e3:.0f} ms")
    if camera_abort_s < 10.0:   # the last test of the module leaves the camera to it
        await sim.until_idle_camera()
