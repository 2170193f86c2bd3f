"""The daemon survives faults: each case against real processes (qacits-sim's `inject`)."""

from __future__ import annotations

import importlib.util
import resource
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from qacitsd import launch
from qacitsd.archive import verify_archive
from tests.hil.conftest import Rig

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]


_rig = Rig.connect


async def _science_frames(rig: Rig, params: dict[str, Any], *, arm: dict[str, Any],
                          until: Callable[[list[dict[str, Any]]], bool],
                          timeout_s: float = 120.0) -> list[dict[str, Any]]:
    """Start a sequence, arm `inject` once science has begun, collect science frames."""
    frames: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    async with rig.client.subscribe(["frame", "state"]) as sub:
        await rig.client.request("start", {"params": params})
        armed = False
        while not until(frames):
            assert time.monotonic() < deadline, "the sequence did not get there in time"
            got = await sub.next(timeout_s=30.0)
            assert got is not None, "no telemetry"
            topic, data = got
            if topic == "state" and data["state"] in ("fault", "idle") and armed:
                frames.append({"state": data["state"], "reason": data.get("reason", "")})
                continue
            if topic != "frame" or data.get("kind") != "science":
                continue
            frames.append(data)
            if not armed:
                await rig.control.request("inject", arm)
                armed = True
    return frames


def _science(frames: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [f for f in frames if "kind" in f]


def _ended(frames: list[dict[str, Any]]) -> bool:
    """The sequence ended (idle) or faulted: _science_frames appended its state."""
    return any("kind" not in f for f in frames)


# ------------------------------------------------------------------------------ offsets


async def test_a_rejected_offset_is_published_and_the_loop_holds(rig: Rig) -> None:
    async with rig.client.subscribe(["correction"]) as corrections:
        frames = await _science_frames(
            rig, {"science.frames": 6, "science.deadband_lod": 0.0},
            arm={"reject_offsets": 2},
            until=_ended)
        published = []
        while (got := await corrections.next(timeout_s=0.2)) is not None:
            published.append(got[1]["correction"])
    refused = [f["correction"] for f in _science(frames)
               if f["correction"] and f["correction"]["refused"]]
    assert len(refused) == 2 and all("rejected by the telescope" in c["refused"]
                                      for c in refused)
    assert sum(1 for c in published if c["refused"]) == 2   # the operator was told
    status = await rig.client.request("status")
    assert status["last_outcome"]["outcome"] == "completed"


async def test_the_loop_sum_safety_limit_refuses_and_holds(rig_factory, tmp_path) -> None:
    sim, daemon = rig_factory(config={"safety": {"max_loop_sum_lod": 0.05}})
    rig = _rig(sim, daemon, tmp_path)
    try:
        end = await rig.run_to_end({"science.frames": 4, "science.deadband_lod": 0.0,
                                    "optimization.max_iterations": 20})
        status = end["status"]
    finally:
        rig.client.close()
        rig.control.close()
    last = status["last_correction"] or {}
    # optimisation's corrections already sum beyond 0.05 λ/D_L: the next ones are refused
    assert "max_loop_sum_lod" in last.get("refused", "") or end["outcome"] == "fault"


# ------------------------------------------------------------------------------ bad frames


@pytest.mark.parametrize(("fault", "reason"), [
    ("nan_frames", "lost"), ("dome_closed_frames", "no star"),
    ("wrong_shape_frames", "differs from its sky"), ("saturated_frames", "saturated core")])
async def test_a_bad_frame_is_refused_with_no_correction(rig: Rig, fault: str,
                                                        reason: str) -> None:
    frames = await _science_frames(
        rig, {"science.frames": 5, "science.deadband_lod": 0.0}, arm={fault: 1},
        until=_ended)
    assert frames[-1]["state"] == "idle", frames[-1]
    bad = [f for f in _science(frames) if not f["estimate"]["valid"]]
    assert len(bad) == 1, [f["estimate"]["reason"] for f in _science(frames)]
    assert reason in bad[0]["estimate"]["reason"]
    assert bad[0]["correction"] is None


async def test_three_dark_frames_in_a_row_fault_and_resume_re_converges(rig: Rig) -> None:
    frames = await _science_frames(
        rig, {"science.frames": 6}, arm={"dome_closed_frames": 3},
        until=_ended)
    assert frames[-1]["state"] == "fault" and "3 invalid" in frames[-1]["reason"]
    status = await rig.client.request("status")
    assert status["fault"]["code"] == "unhealthy"
    await rig.client.request("resume")
    status = await rig.wait_state({"idle", "fault"})
    assert status["state"] == "idle" and status["last_outcome"]["outcome"] == "completed"
    assert status["science_frames"] == 6


# ------------------------------------------------------------------------------ instruments


async def test_a_camera_timeout_is_retried_once_then_faults(rig_factory, tmp_path) -> None:
    sim, daemon = rig_factory(config={"camera": {"timeout_s": 2.0, "retries": 0}})
    rig = _rig(sim, daemon, tmp_path)
    try:
        async with rig.client.subscribe(["fault"]) as faults:
            frames = await _science_frames(
                rig, {"science.frames": 4}, arm={"stall_expose_s": 30.0},
                until=_ended)
            assert frames[-1]["state"] == "idle"       # one stall: retried, the sequence went on
            got = await faults.next(timeout_s=5.0)
            assert got is not None and got[1]["code"] == "camera_timeout" and got[1]["retrying"]
        # two stalls in a row: the retry fails too, and no offset follows the failed frame
        before = (await rig.truth())["offsets_commanded_px"]
        await rig.control.request("inject", {"stall_expose_s": 30.0, "stall_exposures": 2})
        await rig.client.request("start", {"params": {"science.frames": 4,
                                                      "reuse_calibration": True}})
        status = await rig.wait_state({"fault"}, timeout_s=120.0)
        assert status["fault"]["code"] == "camera_timeout"
        assert "timed out twice" in status["fault"]["reason"]
        assert (await rig.truth())["offsets_commanded_px"] == before
        await rig.client.request("abort", {"reason": "test over"})
    finally:
        rig.client.close()
        rig.control.close()


async def test_the_simulator_killed_and_restarted_mid_sequence(rig_factory, tmp_path) -> None:
    sim, daemon = rig_factory(config={"camera": {"timeout_s": 3.0, "retries": 1},
                                      "telescope": {"timeout_s": 3.0, "retries": 1}})
    rig = _rig(sim, daemon, tmp_path)
    try:
        async with rig.client.subscribe(["frame"]) as sub:
            await rig.client.request("start", {"params": {"science.frames": 6}})
            while True:   # wait for science
                got = await sub.next(timeout_s=60.0)
                assert got is not None
                if got[1].get("kind") == "science":
                    break
        sim.kill()
        status = await rig.wait_state({"fault"}, timeout_s=120.0)
        # whichever sees it first: the driver's timeouts, or the health pings (lost)
        assert status["fault"]["code"] in ("camera_timeout", "instrument_timeout",
                                           "offset_outcome_unknown", "instrument_lost")
        assert (await rig.client.request("ping"))["server"] == "qacitsd"   # still up
        assert sim.curve is not None   # the same keys: the daemon's links handshake again
        again = launch.start("qacits-sim", launch.sim_argv(
            scenario="keck-oct2015", profile="fast",
            endpoints={k: sim.ready[k] for k in ("camera", "telescope", "control")},
            extra=sim.curve.sim_args()), tmp_path / "sim-again.log")
        try:
            assert again.ready["boot_id"] != sim.ready["boot_id"]
            await rig.client.request("resume")
            status = await rig.wait_state({"idle", "fault"}, timeout_s=120.0)
            assert status["state"] == "idle", status["fault"]
            assert status["last_outcome"]["outcome"] == "completed"
            assert status["science_frames"] == 6
        finally:
            again.stop()
    finally:
        rig.client.close()
        rig.control.close()


# ------------------------------------------------------------------------------ the archive


def _file_size_limit(limit_bytes: int) -> Callable[[], None]:
    def apply() -> None:
        # CPython ignores SIGXFSZ: a write past the limit fails with EFBIG, as a full disk would
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return apply


async def test_a_full_disk_is_a_fault_and_leaves_no_partial_file(rig_factory,
                                                                 tmp_path) -> None:
    # 1024² science frames (4 MiB) do not fit under a 3 MB file limit; the 512² ones do
    sim, daemon = rig_factory(preexec=_file_size_limit(3_000_000))
    rig = _rig(sim, daemon, tmp_path)
    try:
        await rig.client.request("start", {"params": {"science.frames": 3}})
        status = await rig.wait_state({"fault", "idle"}, timeout_s=120.0)
        assert status["state"] == "fault"
        assert "ArchiveError" in status["fault"]["reason"]
        assert "File too large" in status["fault"]["reason"]
        data_root = Path(daemon.ready["data_root"])
        report = verify_archive(data_root)
        assert report["problems"] == [] and report["temp_files"] == 0
        # the 256² and 512² sky frames went to disk whole; the 1024² one found the disk full
        assert report["fits"] == 2
    finally:
        rig.client.close()
        rig.control.close()


async def test_kill_9_at_random_points_leaves_a_whole_archive(tmp_path) -> None:
    spec = importlib.util.spec_from_file_location("kill9", ROOT / "bench" / "kill9.py")
    assert spec is not None and spec.loader is not None
    kill9 = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(kill9)
    sim = launch.start("qacits-sim", launch.sim_argv(scenario="keck-oct2015", profile="fast"),
                       tmp_path / "sim.log")
    try:
        for i, n_events in enumerate((3, 15, 28)):   # calibration, optimisation, science
            result = await kill9.kill_point(sim, tmp_path, n_events, i)
            assert result["ok"], result
            assert result["state_after_restart"] == "idle"
    finally:
        sim.stop()
