"""The engine (qacitsd.sequence) on mock instruments: the sequence, pause/stop/abort, faults."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from instruments.errors import InstrumentTimeout, RemoteError
from qacitsd import events
from qacitsd.core.states import State
from qacitsd.runtime.model_file import load_model
from qacitsd.sequence import Engine, EngineError
from qacitsd.settings import Settings, with_overrides
from tests.unit.toy_sky import ToySky

pytestmark = pytest.mark.timeout(60)

FAST = {"science.frames": 4, "science.itime_s": 0.5, "science.coadds": 10,
        "science.subarray": 512, "optimization.coadds": 2, "calibration.psf_coadds": 20}


class Recorder:
    """A subscriber that keeps every event and lets a test wait for one."""

    def __init__(self) -> None:
        self.events: list[events.Event] = []
        self.changed = asyncio.Event()
        self.fail_on: Callable[[events.Event], bool] | None = None

    async def handle(self, event: events.Event) -> None:
        if self.fail_on is not None and self.fail_on(event):
            raise OSError(28, "No space left on device")
        self.events.append(event)
        self.changed.set()

    def of(self, topic: str) -> list[dict[str, Any]]:
        return [dict(e.data) for e in self.events if e.topic == topic]

    def frames(self, kind: str | None = None) -> list[dict[str, Any]]:
        return [f for f in self.of(events.FRAME) if kind is None or f["kind"] == kind]

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float = 30.0) -> None:
        async def loop() -> None:
            while not predicate():
                self.changed.clear()
                await self.changed.wait()
        await asyncio.wait_for(loop(), timeout_s)


def _settings(**overrides: Any) -> Settings:
    base = Settings()
    params = with_overrides(base.sequence, {**FAST, **overrides})
    return base.model_copy(update={"sequence": params})


def engine_on_toy(settings: Settings) -> tuple[Engine, ToySky, Recorder]:
    """An engine on the toy sky's mock instruments, its events recorded."""
    model = load_model(settings.model_path)
    sky = ToySky(model=model, lod_px=settings.plate.plate().lod_px)
    rec = Recorder()
    engine = Engine(camera=sky.camera, telescope=sky.telescope, settings=settings, model=model,
                    subscribers=[rec])
    return engine, sky, rec


@pytest.fixture
def rig() -> tuple[Engine, ToySky, Recorder]:
    return engine_on_toy(_settings())


async def _finished(engine: Engine) -> None:
    assert engine._task is not None
    await asyncio.wait_for(asyncio.shield(engine._task), 30.0)


def _states(rec: Recorder) -> list[str]:
    return [s["state"] for s in rec.of(events.STATE)]


# ------------------------------------------------------------------------------ the sequence


async def test_a_whole_sequence_calibrates_converges_and_keeps_the_star_centred(rig) -> None:
    engine, sky, rec = rig
    reply = await engine.start()
    assert reply["state"] == "calibrating"
    await _finished(engine)
    assert engine.state is State.IDLE
    assert _states(rec) == ["calibrating", "optimizing", "science", "idle"]
    cal = rec.of(events.CALIBRATION)[0]
    # the glow fit found the toy's vortex centre (within 3σ), not the nominal one
    for fit, true, sigma in zip(cal["vortex_center_px"], sky.vortex_px,
                                cal["vortex_center_sigma_px"], strict=True):
        assert abs(fit - true) < 3 * sigma and sigma < 0.1
    kinds = [f["kind"] for f in rec.frames()]
    assert kinds[:4] == ["psf_sky", "sky_optimization", "sky_science", "psf"]
    assert kinds.count("science") == 4
    assert math.hypot(*sky.tt_lod()) < 0.1
    end = rec.of(events.SEQUENCE)[-1]
    assert end["event"] == "end" and end["outcome"] == "completed"
    # every correction moved the star against its estimate (u = −gain × estimate)
    for f in rec.frames("optimization"):
        est, cor = f["estimate"], f["correction"]
        if cor and cor["applied"]:
            assert np.dot(cor["u_lod"], est["tt_lod"]) < 0


async def test_start_refuses_bad_parameters_and_a_second_start(rig) -> None:
    engine, _, _ = rig
    with pytest.raises(EngineError, match=r"science\.frames") as err:
        await engine.start({"science.frames": True})
    assert err.value.code == "invalid_argument"
    with pytest.raises(EngineError, match="unknown parameter"):
        await engine.start({"frames": 3})
    assert engine.state is State.IDLE
    await engine.start()
    with pytest.raises(EngineError, match="cannot 'start' while 'calibrating'") as err:
        await engine.start()
    assert err.value.code == "illegal_transition"
    await engine.abort("test over")


@pytest.mark.parametrize("command", ["pause", "resume", "stop", "abort"])
async def test_commands_that_need_a_sequence_are_refused_when_idle(rig, command) -> None:
    engine, _, _ = rig
    with pytest.raises(EngineError, match="while 'idle'") as err:
        await getattr(engine, command)()
    assert err.value.code == "illegal_transition"


# ------------------------------------------------------------------------------ pause, stop, abort


async def test_pause_takes_effect_at_the_frame_boundary_and_resume_goes_on(rig) -> None:
    engine, sky, rec = rig
    await engine.start({"science.frames": 6})
    await rec.wait_for(lambda: len(rec.frames("science")) >= 1)
    await engine.pause()
    assert engine.state in (State.PAUSING, State.PAUSED)
    await rec.wait_for(lambda: engine.state is State.PAUSED)
    n = len(rec.frames("science"))
    calls = len(sky.camera.calls_of("expose"))
    await asyncio.sleep(0)   # a paused engine takes no more frames (nothing is waiting on it)
    assert len(sky.camera.calls_of("expose")) == calls
    await engine.resume()
    assert engine.state is State.SCIENCE
    await _finished(engine)
    assert len(rec.frames("science")) == 6 >= n
    assert _states(rec)[-4:] == ["pausing", "paused", "science", "idle"]


async def test_resume_before_the_boundary_cancels_the_pause(rig) -> None:
    engine, _, rec = rig
    await engine.start()
    await rec.wait_for(lambda: engine.state is State.OPTIMIZING)
    await engine.pause()
    await engine.resume()
    assert engine.state is State.OPTIMIZING
    await _finished(engine)
    assert "paused" not in _states(rec)


async def test_stop_finishes_the_frame_and_ends_cleanly(rig) -> None:
    engine, _, rec = rig
    await engine.start({"science.frames": 0})   # until stopped
    await rec.wait_for(lambda: len(rec.frames("science")) >= 2)
    await engine.stop()
    assert engine.state is State.STOPPING
    await _finished(engine)
    assert engine.state is State.IDLE
    assert rec.of(events.SEQUENCE)[-1]["outcome"] == "stopped"
    # the frame in flight was finished, and no correction followed a stop
    last = rec.frames("science")[-1]
    assert last["correction"] is None or not last["correction"]["applied"]


async def test_stop_while_paused(rig) -> None:
    engine, _, rec = rig
    await engine.start({"science.frames": 0})
    await rec.wait_for(lambda: len(rec.frames("science")) >= 1)
    await engine.pause()
    await rec.wait_for(lambda: engine.state is State.PAUSED)
    await engine.stop()
    await _finished(engine)
    assert engine.state is State.IDLE and rec.of(events.SEQUENCE)[-1]["outcome"] == "stopped"


async def test_abort_cancels_the_exposure_in_flight(rig) -> None:
    engine, sky, rec = rig
    await engine.start()
    await rec.wait_for(lambda: engine.state is State.OPTIMIZING)
    sky.camera.set_delay("expose", 30.0)      # the next exposure hangs until aborted
    await rec.wait_for(lambda: sky.camera._exposing is not None, 10.0)
    reply = await engine.abort("cloud", operator="alice", host="keck-ops")
    assert reply["state"] == "aborting"       # answered at once: the wind-down follows
    await _finished(engine)
    assert engine.state is State.IDLE
    assert sky.camera.n_aborted == 1 and sky.camera.calls_of("abort")
    assert _states(rec)[-2:] == ["aborting", "idle"]
    end = rec.of(events.SEQUENCE)[-1]
    assert end["outcome"] == "aborted" and end["reason"] == "cloud"
    assert end["abort"]["operator"] == "alice" and end["abort"]["host"] == "keck-ops"
    aborting = next(s for s in rec.of(events.STATE) if s["state"] == "aborting")
    assert aborting["operator"] == "alice" and aborting["reason"] == "cloud"
    assert engine.status()["last_outcome"]["abort"]["reason"] == "cloud"


async def test_abort_while_paused_and_in_calibration(rig) -> None:
    engine, sky, rec = rig
    await engine.start()
    await engine.pause()
    await rec.wait_for(lambda: engine.state is State.PAUSED)
    assert engine.status()["phase"] == "calibrating"
    await engine.abort()
    await _finished(engine)
    assert engine.state is State.IDLE
    # paused after the sky nod: the nod was undone
    assert sky.telescope.position_px == pytest.approx((0.0, 0.0), abs=1e-9)


# ------------------------------------------------------------------------------ bad frames, faults


async def test_an_invalid_frame_gets_no_correction_and_n_in_a_row_fault(rig) -> None:
    engine, sky, rec = rig
    await engine.start({"science.frames": 20})
    await rec.wait_for(lambda: len(rec.frames("science")) >= 2)
    sky.dome_closed = True          # no star: ΔI ≈ 0 would read as "centred"
    offsets_before = len(sky.telescope.offsets)
    await rec.wait_for(lambda: engine.state is State.FAULT)
    dark = [f for f in rec.frames("science") if not f["estimate"]["valid"]]
    assert len(dark) == 3 and all("no star" in f["estimate"]["reason"] for f in dark)
    assert all(f["correction"] is None for f in dark)
    # at most the correction of the frame in flight when the dome closed went out
    assert len(sky.telescope.offsets) <= offsets_before + 1
    fault = rec.of(events.FAULT)[-1]
    assert fault["code"] == "unhealthy" and "3 invalid" in fault["reason"]
    # resume re-converges (optimisation) and science goes on to its 20 frames
    sky.dome_closed = False
    await engine.resume()
    assert engine.state is State.OPTIMIZING
    await _finished(engine)
    assert engine.state is State.IDLE and len(rec.frames("science")) == 20


async def test_nan_frames_are_refused(rig) -> None:
    engine, sky, rec = rig
    sky.nan_frames = 1            # the first science frame
    await engine.start({"science.frames": 3})
    await _finished(engine)
    bad = [f for f in rec.frames("science") if not f["estimate"]["valid"]]
    assert len(bad) == 1 and bad[0]["correction"] is None


async def test_a_camera_timeout_is_retried_once_then_faults_with_no_offset(rig) -> None:
    engine, sky, rec = rig
    await engine.start({"science.frames": 10})
    await rec.wait_for(lambda: len(rec.frames("science")) >= 1)
    n_offsets = len(sky.telescope.offsets)
    boom = InstrumentTimeout("mock-camera", "in-process", "expose", 1.0, acked=True)
    sky.camera.inject_error("expose", boom)
    await rec.wait_for(lambda: any(f.get("retrying") for f in rec.of(events.FAULT)))
    sky.camera.inject_error("expose", boom, times=2)
    await rec.wait_for(lambda: engine.state is State.FAULT)
    assert rec.of(events.FAULT)[-1]["code"] == "camera_timeout"
    assert engine.state is State.FAULT
    # one retried timeout went through, the double one faulted; no offset followed a failure
    frames_after = len(rec.frames("science"))
    assert len(sky.telescope.offsets) - n_offsets <= frames_after


async def test_a_refused_offset_holds_the_loop(rig) -> None:
    engine, sky, rec = rig
    await engine.start({"science.frames": 3, "science.deadband_lod": 0.0})
    await rec.wait_for(lambda: engine.state is State.SCIENCE)
    sky.telescope.inject_error("offset", RemoteError("tel", "x", "offset", "rejected", "limit"),
                               times=100)
    await _finished(engine)
    refused = [f["correction"] for f in rec.frames("science")
               if f["correction"] and f["correction"]["refused"]]
    assert refused and all("rejected by the telescope" in c["refused"] for c in refused)
    assert engine.state is State.IDLE


async def test_the_safety_limit_refuses_an_offset_too_large(rig) -> None:
    engine, sky, rec = rig
    sky.initial_offset_lod = (0.3, -0.2)
    # the PSF 63 px off: the move back onto the vortex (63 px + the initial offset) exceeds 64
    await engine.start({"calibration.psf_offset_px": [63.0, -63.0]})
    await rec.wait_for(lambda: engine.state is State.FAULT, 30.0)
    fault = rec.of(events.FAULT)[-1]
    assert fault["code"] == "offset_refused" and "max_offset_px" in fault["reason"]


async def test_an_archive_failure_is_a_fault(rig) -> None:
    engine, _, rec = rig
    rec.fail_on = lambda e: e.topic == events.FRAME and e.data["kind"] == "optimization"
    await engine.start()
    await rec.wait_for(lambda: engine.state is State.FAULT)
    assert "No space left" in rec.of(events.FAULT)[-1]["reason"]


async def test_manual_offset_only_when_nothing_else_moves(rig) -> None:
    engine, sky, _ = rig
    result = await engine.offset(1.5, -2.0)
    assert result["offset_px"] == [1.5, -2.0] and sky.telescope.offsets[-1] == (1.5, -2.0)
    with pytest.raises(EngineError, match="max_offset_px"):
        await engine.offset(100.0, 0.0)
    await engine.start()
    with pytest.raises(EngineError, match="no manual offset"):
        await engine.offset(1.0, 0.0)
    await engine.abort()


async def test_get_and_set_defaults(rig) -> None:
    engine, _, _ = rig
    assert engine.get("science.gain_p") == {"params": {"science.gain_p": 0.3}}
    engine.set({"science.gain_p": 0.25})
    assert engine.get("science.gain_p")["params"]["science.gain_p"] == 0.25
    with pytest.raises(EngineError, match=r"science\.gain_p"):
        engine.set({"science.gain_p": "high"})
    assert engine.status()["state"] == "idle"
