"""Faults × phases against real processes; where the star ends is read from the simulator's truth.

| fault              | calibration            | optimisation          | science               |
|--------------------|------------------------|-----------------------|-----------------------|
| glow refused       | fault, star back       | –                     | –                     |
| PSF saturated      | fault, star back       | –                     | –                     |
| camera timeout     | fault, star back       | fault, nothing moves  | test_fault_survival   |
| telescope refusal  | fault, star back       | the loop holds        | the loop holds        |
| sim killed         | test_health: fault, not sent to the restarted telescope; in science: fault |
| abort              | test_abort: star back  | nothing moves         | nothing moves         |
| SIGTERM            | exit 0, star back      | exit 0, nothing moves | exit 0, nothing moves |

"Star back": the simulator's `offsets_actual_px` end where they were before the sequence's first
nod, and the telescope counted the sequence's nods and one return, nothing else.  "Nothing
moves": the truth does not change from the fault (or the signal) on, the abort that ends the
fault included.  "The loop holds": refused corrections, the sequence completes, the star on the
vortex (the truth's tip-tilt).
"""

from __future__ import annotations

import json
import math
import signal
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from qacitsd import launch
from qacitsd.archive import verify_archive
from tests.hil.conftest import Rig, SimView, module_processes, near_px, report, start_daemon

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

# a stalled exposure times out in 3 s (no re-send): two in a row are a camera-timeout fault
CONFIG = {"camera": {"timeout_s": 3.0, "retries": 0},
          "daemon": {"health_interval_s": 1.0, "health_timeout_s": 2.0,
                     "instrument_margin_s": 5.0}}
STALL_TWICE = {"stall_expose_s": 30.0, "stall_exposures": 2}

Event = Callable[[str, dict[str, Any]], bool]
BEFORE: Event | None = None                                  # armed before the start
FIRST_FRAME: Event = lambda t, d: t == "frame"               # noqa: E731
OPTIMIZING: Event = lambda t, d: t == "state" and d["state"] == "optimizing"   # noqa: E731
SCIENCE: Event = lambda t, d: t == "frame" and d.get("kind") == "science"     # noqa: E731


@pytest.fixture(scope="module")
def processes(tmp_path_factory: pytest.TempPathFactory
              ) -> Iterator[tuple[launch.Process, launch.Process, Path]]:
    """One simulator and one daemon (with CONFIG) for the shared cases."""
    yield from module_processes(tmp_path_factory, "matrix", CONFIG)


@pytest.fixture
async def rig(processes: tuple[launch.Process, launch.Process, Path]) -> AsyncIterator[Rig]:
    sim, daemon, tmp = processes
    r = Rig.connect(sim, daemon, tmp / "data")
    try:
        yield r
    finally:
        r.close()


async def _arm(rig: Rig, view: SimView, params: dict[str, Any], after: Event | None,
               inject: dict[str, Any]) -> set[str]:
    """Start a sequence, and arm `inject` once `after` has been seen (None: before the
    start); the exposures in flight just before it was armed."""
    if after is None:
        before = await view.exposing()
        if inject:
            await rig.control.request("inject", inject)
        await rig.client.request("start", {"params": params})
        return before
    async with rig.client.subscribe(["frame", "state"]) as sub:
        await rig.client.request("start", {"params": params})
        while True:
            got = await sub.next(timeout_s=60.0)
            assert got is not None, "no telemetry"
            if after(*got):
                break
        before = await view.exposing()
        if inject:
            await rig.control.request("inject", inject)
    return before


async def _on_vortex_lod(rig: Rig) -> float:
    tt = (await rig.truth())["tt_lod"]
    return math.hypot(tt[0], tt[1])


CASES = [
    # phase, fault, params, armed after, inject, fault code (None: completes), the star
    ("calibration", "glow refused", {"calibration.glow_min_snr": 1e6}, BEFORE, {},
     "glow_", "back"),
    ("calibration", "PSF saturated", {"calibration.psf_itime_s": 0.05}, BEFORE, {},
     "psf_saturated", "back"),
    ("calibration", "camera timeout", {}, BEFORE, STALL_TWICE, "camera_timeout", "back"),
    ("calibration", "telescope refusal", {}, FIRST_FRAME, {"reject_offsets": 1},
     "instrument_error", "back"),
    ("optimization", "camera timeout", {}, OPTIMIZING, STALL_TWICE, "camera_timeout", "stays"),
    ("optimization", "telescope refusal", {"science.frames": 2}, OPTIMIZING,
     {"reject_offsets": 2}, None, "centred"),
    ("science", "telescope refusal", {"science.frames": 3, "science.deadband_lod": 0.0},
     SCIENCE, {"reject_offsets": 2}, None, "centred"),
]


@pytest.mark.parametrize(("phase", "fault", "params", "after", "inject", "code", "star"), CASES,
                         ids=[f"{c[0]}-{c[1].replace(' ', '-')}" for c in CASES])
async def test_a_fault_leaves_the_star_where_it_belongs(
        rig: Rig, phase: str, fault: str, params: dict[str, Any], after: Event | None,
        inject: dict[str, Any], code: str | None, star: str, capsys) -> None:
    view = SimView(rig)
    try:
        start_px, moves0 = await view.actual_px(), await view.moves()
        await _arm(rig, view, params, after, inject)
        status = await rig.wait_state({"idle", "fault"}, timeout_s=120.0)
        at_end_px, moves1 = await view.actual_px(), await view.moves()
        if code is None:
            assert status["state"] == "idle", status["fault"]
            assert status["last_outcome"]["outcome"] == "completed"
        else:
            assert status["state"] == "fault", status["last_outcome"]
            assert status["fault"]["code"].startswith(code), status["fault"]
            await rig.client.request("abort", {"reason": f"{phase} {fault} over"})
            await rig.wait_state({"idle"})
        end_px, moves2 = await view.actual_px(), await view.moves()
        tt_end = await _on_vortex_lod(rig)
    finally:
        view.close()
    if star == "back":
        assert near_px(end_px, start_px), (end_px, start_px)
        assert status["moves"]["returned"]["outcome"] == "done"
        assert moves2 == moves1 and "first_offset" not in status["moves"]["by_kind"]
        what = f"back {math.hypot(end_px[0] - start_px[0], end_px[1] - start_px[1]):.2f} px " \
               f"from where it was, {moves2 - moves0} moves (the nods and one return)"
    elif star == "stays":
        assert end_px == at_end_px and moves2 == moves1   # nothing moved from the fault on
        assert tt_end < 1.0
        what = f"nothing moved after the fault; |tt| {tt_end:.3f} λ/D_L"
    else:
        assert tt_end < 0.2, tt_end
        what = f"the loop held, completed; |tt| {tt_end:.3f} λ/D_L"
    report(capsys, f"{phase} × {fault}: {status['fault']['code'] if code else 'no fault'}; "
                   f"{what}")


# ------------------------------------------------------------------------------ SIGTERM


@pytest.mark.parametrize(("phase", "after"), [("calibration", FIRST_FRAME),
                                              ("optimization", OPTIMIZING),
                                              ("science", SCIENCE)])
async def test_sigterm_winds_down_exits_0_and_leaves_a_whole_archive(
        processes, tmp_path: Path, phase: str, after: Event | None, capsys) -> None:
    sim, _, _ = processes
    daemon = start_daemon(sim, tmp_path, config=CONFIG)
    rig = Rig.connect(sim, daemon, tmp_path / "data")
    view = SimView(rig)
    try:
        start_px, moves0 = await view.actual_px(), await view.moves()
        # mid-exposure, the frame stalled (in calibration a sky frame after the first: that
        # one is on disk, the star away)
        await _arm(rig, view, {"science.frames": 0}, after, {})
        await view.stall_next_exposure()
        at_signal_px, moves1 = await view.actual_px(), await view.moves()
        t0 = time.monotonic()
        daemon.proc.send_signal(signal.SIGTERM)
        code = daemon.proc.wait(60)
        exit_s = time.monotonic() - t0
        end_px, moves2 = await view.actual_px(), await view.moves()
        await view.until_idle_camera()                 # the exposure was aborted
    finally:
        view.close()
        rig.close()
        daemon.stop()
    assert code == 0
    if phase == "calibration":
        assert near_px(end_px, start_px) and moves2 == moves1 + 1   # the return, only
    else:
        assert end_px == at_signal_px and moves2 == moves1
    root = Path(daemon.ready["data_root"])
    whole = verify_archive(root)
    assert whole["problems"] == [] and whole["temp_files"] == 0
    summary = json.loads(next(root.glob("*/*/summary.json")).read_text())
    assert summary["outcome"] == "aborted" and "SIGTERM" in summary["reason"]
    assert summary["aborted_by"]["operator"] == "qacitsd"
    log = (tmp_path / "qacitsd.log").read_text()
    assert '"event": "stopped"' in log
    report(capsys, f"SIGTERM in {phase}: exit 0 after {exit_s:.2f} s; {moves2 - moves1} "
                   f"move(s) after the signal; {moves1 - moves0 + moves2 - moves1} in all")
