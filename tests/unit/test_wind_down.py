"""How sequences end (qacitsd.sequence on the toy sky): aborts answered at once, the nods undone,
the calibration's refusals, instrument health, `return`, the F_psf refresh."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from instruments.camera import CameraLimits
from instruments.errors import InstrumentTimeout, RemoteError
from qacitsd import events
from qacitsd.core.states import State
from qacitsd.sequence import Engine, EngineError
from qacitsd.settings import Settings, with_overrides
from tests.unit.test_engine import FAST, Recorder, engine_on_toy
from tests.unit.toy_sky import ToySky

pytestmark = pytest.mark.timeout(60)

ORIGIN = (0.0, 0.0)   # the toy telescope's position before any sequence


def _rig(daemon: dict[str, Any] | None = None, **params: Any
         ) -> tuple[Engine, ToySky, Recorder]:
    base = Settings()
    doc = base.model_dump()
    doc["daemon"].update(daemon or {})
    return engine_on_toy(Settings.model_validate(doc).model_copy(
        update={"sequence": with_overrides(base.sequence, {**FAST, **params})}))


async def _finished(engine: Engine) -> None:
    assert engine._task is not None
    await asyncio.wait_for(asyncio.shield(engine._task), 30.0)


def _kinds(engine: Engine) -> list[str]:
    ledger = engine.telescope.ledger
    assert ledger is not None
    return [m.kind for m in ledger.recent]


# ------------------------------------------------------------------------------ abort


async def test_abort_with_a_slow_camera_is_answered_before_the_camera_and_moves_nothing() -> None:
    engine, sky, rec = _rig()
    sky.camera.set_delay("abort", 10.0)           # the camera takes 10 s to answer an abort
    await engine.start()
    await rec.wait_for(lambda: engine.state is State.OPTIMIZING)
    n_offsets = len(sky.telescope.offsets)
    reply = await engine.abort("dome", operator="bob", host="hq")
    assert reply["state"] == "aborting"
    await _finished(engine)                       # the task did not wait for the camera
    assert engine.state is State.IDLE
    assert engine.camera_abort.pending            # the camera has not answered yet
    assert len(sky.telescope.offsets) == n_offsets   # nothing moved after the abort
    assert rec.of(events.SEQUENCE)[-1]["outcome"] == "aborted"
    assert engine.camera_abort.task is not None
    engine.camera_abort.task.cancel()


async def test_abort_mid_sky_nod_brings_the_star_back_and_sends_nothing_else() -> None:
    engine, sky, rec = _rig()
    sky.telescope.set_delay("offset", 0.3)        # every move takes 0.3 s to settle
    await engine.start()
    await rec.wait_for(lambda: len(sky.telescope.calls_of("offset")) == 1)   # mid-move
    await engine.abort("wind")
    await _finished(engine)
    assert sky.telescope.position_px == pytest.approx(ORIGIN, abs=1e-9)
    # the nod was cut short (its outcome unknown): the position was asked, and the star is
    # where it was before; nothing but a return followed it
    ledger = engine.telescope.ledger
    assert ledger is not None and ledger.recent[0].outcome == "unknown"
    assert set(_kinds(engine)) <= {"sky_nod", "return"}
    moves = engine.status()["moves"]
    assert moves["returned"]["outcome"] == "done" and moves["away"] is None
    assert not rec.frames()                       # no exposure was started after the abort


async def test_abort_leave_keeps_the_star_where_it_is() -> None:
    engine, sky, rec = _rig()
    await engine.start()
    await rec.wait_for(lambda: len(rec.frames()) >= 1)   # a sky frame: the star 600 px away
    await engine.abort("look at the field", leave=True)
    await _finished(engine)
    assert sky.telescope.position_px == pytest.approx((600.0, 600.0))
    moves = engine.status()["moves"]
    assert moves["returned"]["outcome"] == "left" and moves["away"]["opened_by"] == "sky_nod"
    with pytest.raises(EngineError, match="max_offset_px"):
        await engine.offset(-600.0, -600.0)       # the manual limit stays 64 px …
    back = await engine.return_star()             # … `return` goes past it
    assert back["target"] == "the position before the sequence's first move"
    assert sky.telescope.position_px == pytest.approx(ORIGIN, abs=1e-9)


async def test_stop_during_calibration_undoes_the_nods() -> None:
    engine, sky, rec = _rig()
    await engine.start()
    await rec.wait_for(lambda: len(rec.frames()) >= 2)
    await engine.stop()
    await _finished(engine)
    assert engine.state is State.IDLE and rec.of(events.SEQUENCE)[-1]["outcome"] == "stopped"
    assert sky.telescope.position_px == pytest.approx(ORIGIN, abs=1e-9)


async def test_sigterm_in_calibration_winds_down_and_returns_the_star() -> None:
    engine, sky, rec = _rig()
    await engine.start()
    await rec.wait_for(lambda: len(rec.frames()) >= 1)
    await engine.close()
    assert engine.state is State.IDLE
    end = rec.of(events.SEQUENCE)[-1]
    assert end["outcome"] == "aborted" and "SIGTERM" in end["reason"]
    assert end["abort"]["operator"] == "qacitsd"
    assert sky.telescope.position_px == pytest.approx(ORIGIN, abs=1e-9)
    assert sky.camera.calls_of("abort")


# ------------------------------------------------------------------------------ refusals


@pytest.mark.parametrize(("params", "limit", "code", "words"), [
    ({"calibration.glow_min_snr": 1e6}, None, "glow_", "vortex centre"),
    ({"calibration.psf_itime_s": 0.1}, 8000.0, "psf_saturated", "shorten calibration.psf_itime"),
    ({"calibration.psf_fwhm_lod": [1.5, 3.0]}, None, "psf_implausible", "FWHM"),
    ({"calibration.expected_psf_flux_dn_per_s": 1e9}, None, "psf_flux_inconsistent",
     "expected"),
])
async def test_a_refused_calibration_moves_nothing_but_the_return(params, limit, code,
                                                                  words) -> None:
    engine, sky, rec = _rig(**params)
    if limit is not None:
        sky.camera.camera_limits = CameraLimits(linear_limit_dn=limit)
    await engine.start()
    await _finished(engine)
    fault = rec.of(events.FAULT)[-1]
    assert engine.state is State.FAULT
    assert fault["code"].startswith(code), fault
    assert words in fault["reason"]
    # the star went away for the skies (and to the PSF), and came back: nothing else moved
    assert _kinds(engine)[-1] == "return" and "first_offset" not in _kinds(engine)
    assert sky.telescope.position_px == pytest.approx(ORIGIN, abs=1e-9)


async def test_a_rejected_nod_back_faults_and_the_star_still_returns() -> None:
    engine, sky, rec = _rig()
    await engine.start()
    await rec.wait_for(lambda: len(rec.frames()) >= 1)
    # the move to the PSF position is refused by the telescope: a fault, then the return
    sky.telescope.inject_error("offset", RemoteError("tel", "x", "offset", "rejected", "limit"))
    await _finished(engine)
    assert engine.state is State.FAULT
    assert sky.telescope.position_px == pytest.approx(ORIGIN, abs=1e-9)
    with pytest.raises(EngineError, match="a calibration"):
        await engine.resume()


# ------------------------------------------------------------------------------ health


async def test_start_is_refused_at_once_when_an_instrument_does_not_answer() -> None:
    engine, sky, rec = _rig(daemon={"health_timeout_s": 0.05})
    sky.telescope.set_delay("ping", 5.0)
    with pytest.raises(EngineError, match="telescope") as err:
        await engine.start()
    assert err.value.code == "instrument"
    assert engine.state is State.IDLE and not sky.camera.calls_of("expose")
    assert engine.status()["instruments"]["telescope"]["state"] == "down"
    assert engine.status()["instruments"]["camera"]["state"] == "ok"
    assert [h["state"] for h in rec.of(events.HEALTH) if h["instrument"] == "telescope"] \
        == ["down"]


async def test_an_instrument_lost_mid_sequence_faults_within_the_margin() -> None:
    engine, sky, rec = _rig(daemon={"health_interval_s": 0.02, "health_timeout_s": 0.02,
                                    "instrument_margin_s": 0.1})
    pinger = asyncio.create_task(engine.health.run())
    try:
        await engine.start({"science.frames": 0})
        await rec.wait_for(lambda: len(rec.frames("science")) >= 1)
        sky.camera.set_delay("ping", 30.0)        # it stops answering …
        sky.camera.set_delay("expose", 30.0)      # … and the frame never comes
        await rec.wait_for(lambda: engine.state is State.FAULT)
    finally:
        pinger.cancel()
    fault = rec.of(events.FAULT)[-1]
    assert fault["code"] == "instrument_lost" and "camera" in fault["reason"]
    assert "no answer for" in fault["reason"]
    status = engine.status()
    assert status["instruments"]["camera"]["state"] == "down"


async def test_a_telescope_restart_seen_by_the_pinger_reaches_the_sequence() -> None:
    from instruments.errors import InstrumentRestarted

    engine, sky, rec = _rig()
    await engine.start({"science.frames": 0})
    await rec.wait_for(lambda: len(rec.frames("science")) >= 1)
    restart = InstrumentRestarted("tel", "x", "a", "b", position_px=(0.0, 0.0), command="ping")
    sky.telescope.inject_error("ping", restart)
    await engine.health.check()                   # the pinger sees it first: a fault at once
    assert engine.status()["moves"]["restarted"]
    await rec.wait_for(lambda: engine.state is State.FAULT)
    assert rec.of(events.FAULT)[-1]["code"] == "instrument_restarted"
    assert rec.of(events.HEALTH)[-1]["restarted"]
    with pytest.raises(EngineError, match="restarted"):
        await engine.return_star()


# ------------------------------------------------------------------------------ return


async def test_return_goes_back_to_the_last_converged_position() -> None:
    engine, sky, rec = _rig()
    await engine.start({"science.frames": 3})
    await _finished(engine)
    converged = engine.status()["moves"]["converged_px"]
    assert converged is not None
    await engine.offset(20.0, -30.0)
    await engine.offset(40.0, 10.0)
    result = await engine.return_star()
    assert result["target"] == "the last converged position"
    assert list(sky.telescope.position_px) == pytest.approx(converged)
    out = [o for o in rec.of(events.OFFSET) if o.get("kind") == "return"]
    assert out and out[-1]["target_px"] == pytest.approx(converged)


async def test_return_is_refused_while_a_sequence_runs_or_is_paused() -> None:
    engine, _, rec = _rig()
    with pytest.raises(EngineError, match="no sequence"):
        await engine.return_star()
    await engine.start()
    with pytest.raises(EngineError, match="no return while calibrating") as err:
        await engine.return_star()
    assert err.value.code == "busy"
    await engine.pause()
    await rec.wait_for(lambda: engine.state is State.PAUSED)
    with pytest.raises(EngineError, match="no return while paused"):
        await engine.return_star()
    await engine.abort()
    await _finished(engine)


async def test_a_camera_timeout_in_calibration_faults_and_the_star_returns() -> None:
    engine, sky, rec = _rig()
    boom = InstrumentTimeout("mock-camera", "in-process", "expose", 1.0, acked=True)
    sky.camera.inject_error("expose", boom, times=2)
    await engine.start()
    await _finished(engine)
    assert rec.of(events.FAULT)[-1]["code"] == "camera_timeout"
    assert sky.telescope.position_px == pytest.approx(ORIGIN, abs=1e-9)
    assert engine.status()["moves"]["returned"]["outcome"] == "done"


# ------------------------------------------------------------------------------ F_psf refresh


class _SkyChange:
    """A subscriber that changes the toy sky's transparency as science frame N is published:
    the frames after it see the change, whatever the test's task is doing."""

    def __init__(self, sky: ToySky, at_science_frame: int, transparency: float) -> None:
        self.sky, self.at, self.transparency, self.seen = sky, at_science_frame, transparency, 0

    async def handle(self, event: events.Event) -> None:
        if event.topic == events.FRAME and event.data["kind"] == "science":
            self.seen += 1
            if self.seen == self.at:
                self.sky.transparency = self.transparency


def _refreshes(rec: Recorder) -> list[dict[str, Any]]:
    return [c["psf_refresh"] for c in rec.of(events.CALIBRATION) if "psf_refresh" in c]


async def test_f_psf_is_refreshed_on_schedule_and_follows_a_cirrus() -> None:
    # FAST science frames take 5 s of sky: with a refresh due every 3 s of sky, one follows
    # every other frame (the schedule is checked at each frame's start)
    engine, sky, rec = _rig(**{"science.psf_refresh_min": 0.05, "science.frames": 6})
    engine.subscribers.append(_SkyChange(sky, 3, 0.5))   # a cirrus from science frame 4 on
    await engine.start()
    await _finished(engine)
    first = rec.of(events.CALIBRATION)[0]["psf_flux_dn_per_s"]
    refreshes = _refreshes(rec)
    assert len(refreshes) >= 2 and all(r["accepted"] for r in refreshes)
    assert refreshes[0]["psf_flux_dn_per_s"] == pytest.approx(first, rel=0.05)
    assert refreshes[-1]["psf_flux_dn_per_s"] == pytest.approx(0.5 * first, rel=0.05)
    assert all(r["sky_s"] > 0 for r in refreshes)
    # the cirrus showed in the region flux against F_psf until a refresh caught it
    ratios = [t["ratio"] for t in rec.of(events.TRANSPARENCY)]
    assert ratios[0] == pytest.approx(1.0, abs=0.05)
    assert min(ratios) == pytest.approx(0.5, abs=0.1)
    assert ratios[-1] == pytest.approx(1.0, abs=0.1)
    # every refresh went away and came back
    kinds = _kinds(engine)
    assert kinds.count("psf_refresh") == kinds.count("psf_refresh_back") == len(refreshes)
    end = rec.of(events.SEQUENCE)[-1]
    assert end["outcome"] == "completed"
    assert end["stats"]["psf_refresh_sky_s"] == pytest.approx(sum(r["sky_s"] for r in refreshes))


async def test_a_saturated_refresh_is_refused_and_f_psf_kept() -> None:
    engine, sky, rec = _rig(**{"science.psf_refresh_min": 0.05, "science.frames": 3})
    sky.camera.camera_limits = CameraLimits(linear_limit_dn=8000.0)
    engine.subscribers.append(_SkyChange(sky, 1, 3.0))   # three times brighter: saturated
    await engine.start()
    await _finished(engine)
    first = rec.of(events.CALIBRATION)[0]["psf_flux_dn_per_s"]
    refused = [r for r in _refreshes(rec) if not r["accepted"]]
    assert refused and refused[-1]["code"] == "psf_saturated"
    assert "neutral-density filter" in refused[-1]["reason"]   # 0.02 s is the shortest
    assert engine.calibration is not None and engine.calibration.psf_flux_dn_per_s == first
    assert rec.of(events.SEQUENCE)[-1]["outcome"] == "completed"
    assert engine.telescope.ledger is not None and engine.telescope.ledger.excursion is None


# ------------------------------------------------------------------------------ no silent failures


async def test_a_failing_state_listener_is_logged_at_error() -> None:
    from structlog.testing import capture_logs

    engine, _, _ = _rig()

    def broken(state: State, data: Any) -> None:
        raise RuntimeError("systemd went away")

    engine.state_listeners.append(broken)
    with capture_logs() as logs:
        await engine.start()
        await engine.abort()
        await _finished(engine)
    failed = [e for e in logs if e["event"] == "state_listener_failed"]
    assert failed and all(e["log_level"] == "error" for e in failed)
    assert "systemd went away" in failed[0]["error"] and failed[0]["state"] == "calibrating"
    assert engine.state is State.IDLE


async def test_an_abort_mid_matrix_brings_the_star_back_to_the_centre() -> None:
    engine, sky, rec = _rig(**{"matrix.frames_per_point": 1})
    await engine.calibrate_matrix()
    await rec.wait_for(lambda: len(rec.frames("matrix")) >= 2)   # at the second point
    ledger = engine.telescope.ledger
    assert ledger is not None and ledger.excursion is not None
    assert ledger.excursion.opened_by == "matrix_point"
    centre = ledger.excursion.anchor_px
    await engine.abort("matrix interrupted")
    await _finished(engine)
    assert sky.telescope.position_px == pytest.approx(centre, abs=1e-9)
    assert _kinds(engine)[-1] == "return"
