"""Instrument health against real processes: a simulator frozen (SIGSTOP) during science, then
killed (kill -9) at the sky nod and started again.

The case prints how soon the daemon saw each, in wall time and against the frame's expected
sky time: `down` in status within a ping or two, a fault within the margin (seconds, not
minutes), a `start` refused at once while the instruments are gone; and, from the restarted
simulator's truth, that the star's way back from the nod was not sent to a telescope that
has forgotten it (the fault matrix's "sim killed" row).
"""

from __future__ import annotations

import signal
import time
from typing import Any

import pytest

from qacitsd import launch
from qacitsd.client import DaemonError
from tests.hil.conftest import Rig, SimView, report, until_event

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

MARGIN_S = 5.0
# pings every second, 2 s each at most, an instrument silent for 5 s is lost
HEALTH = {"daemon": {"health_interval_s": 1.0, "health_timeout_s": 2.0,
                     "instrument_margin_s": MARGIN_S}}


def _states(status: dict[str, Any]) -> dict[str, str]:
    return {name: h["state"] for name, h in status["instruments"].items()}


async def test_a_frozen_then_killed_simulator_is_down_in_seconds_and_faults_the_sequence(
        rig_factory, tmp_path, capsys) -> None:
    sim, daemon = rig_factory(config=HEALTH)
    rig = Rig.connect(sim, daemon, tmp_path)
    again: launch.Process | None = None
    try:
        status = await rig.client.request("status")
        assert _states(status) == {"camera": "ok", "telescope": "ok"}
        assert status["instruments"]["camera"]["boot_id"] == sim.ready["boot_id"]
        await rig.client.request("start", {"params": {"science.frames": 0}})
        await until_event(rig, ["frame"], lambda t, d: d.get("kind") == "science")
        camera = (await rig.client.request("status"))["instruments"]["camera"]
        expected_s = float((camera.get("exposure") or {}).get("expected_s") or 46.0)

        # SIGSTOP during science: the process is there, its ports open, nothing answers
        t0 = time.monotonic()
        sim.proc.send_signal(signal.SIGSTOP)
        try:
            await until_event(rig, ["health"], lambda t, d: d["state"] == "down")
            frozen_down_s = time.monotonic() - t0
            await until_event(rig, ["state"], lambda t, d: d["state"] == "fault")
            frozen_fault_s = time.monotonic() - t0
            status = await rig.client.request("status")
        finally:
            sim.proc.send_signal(signal.SIGCONT)
        assert status["fault"]["code"] == "instrument_lost", status["fault"]
        assert "no answer for" in status["fault"]["reason"]
        assert _states(status) == {"camera": "down", "telescope": "down"}
        # the bound: within the frame's expected time plus the margin
        assert frozen_fault_s < expected_s + MARGIN_S
        await until_event(rig, ["health"], lambda t, d: d["instrument"] == "camera"
                          and d["state"] == "ok")
        await rig.client.request("abort", {"reason": "frozen simulator"})

        # kill -9 with the star at the sky nod (its first sky frame stalled)
        view = SimView(rig)
        await rig.client.request("start", {"params": {}})
        await view.stall_next_exposure()
        view.close()
        t1 = time.monotonic()
        sim.kill()
        await until_event(rig, ["health"], lambda t, d: d["state"] == "down")
        killed_down_s = time.monotonic() - t1
        await until_event(rig, ["state"], lambda t, d: d["state"] == "fault")
        killed_fault_s = time.monotonic() - t1
        status = await rig.client.request("status")
        assert status["fault"]["code"] in ("instrument_lost", "camera_timeout",
                                           "instrument_timeout"), status["fault"]
        assert killed_fault_s < expected_s + MARGIN_S
        for name, health in status["instruments"].items():
            assert health["state"] == "down" and not health["ok"], (name, health)
            assert "no answer" in health["error"]
        returned = status["moves"]["returned"]
        assert returned["outcome"] == "not_returned" and "does not answer" in returned["reason"]
        assert status["moves"]["away"]["opened_by"] == "sky_nod"
        await rig.client.request("abort", {"reason": "the simulator is gone"})

        # idle, the instruments gone: start is refused at once, and says why
        t2 = time.monotonic()
        with pytest.raises(DaemonError) as err:
            await rig.client.request("start", {"params": {}})
        refused_s = time.monotonic() - t2
        assert err.value.code == "instrument" and "does not answer" in err.value.message
        assert (await rig.client.request("status"))["state"] == "idle"

        # the simulator again, on the same ports: its telescope has forgotten the nod, so the
        # star's way back is not sent to it, and `return` is refused
        again = launch.start("qacits-sim", launch.sim_argv(
            scenario="keck-oct2015", profile="fast",
            endpoints={k: sim.ready[k] for k in ("camera", "telescope", "control")},
            extra=sim.curve.sim_args()), tmp_path / "sim-again.log")
        again.curve = sim.curve
        await until_event(rig, ["health"], lambda t, d: d["instrument"] == "telescope"
                          and d["restarted"])
        with pytest.raises(DaemonError, match="restarted") as err:
            await rig.client.request("return")
        assert err.value.code == "instrument"
        fresh = Rig.connect(again, daemon, tmp_path)
        try:
            assert (await fresh.truth())["offsets_commanded_px"] == [0.0, 0.0]
        finally:
            fresh.close()
    finally:
        rig.close()
        if again is not None:
            again.stop()
    report(capsys, f"science frame of {expected_s:.0f} s sky, margin {MARGIN_S:g} s: SIGSTOP "
                   f"-> down after {frozen_down_s:.1f} s, fault after {frozen_fault_s:.1f} s "
                   f"wall; kill -9 at the sky nod -> down after {killed_down_s:.1f} s, fault "
                   f"after {killed_fault_s:.1f} s wall, the nod not undone onto the restarted "
                   f"telescope; start refused after {refused_s * 1e3:.0f} ms")
