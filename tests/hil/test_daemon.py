"""qacitsd against qacits-sim, both as real processes, driven through the real client."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table

from tests.hil.conftest import Rig, daemon_client, sim_client

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

QUICK = {"science.frames": 4}


def _sequence_dir(rig: Rig) -> Path:
    dirs = sorted(rig.data_root.glob("*/[0-9][0-9][0-9][0-9]"))
    assert dirs, f"no sequence folder under {rig.data_root}"
    return dirs[-1]


async def test_a_full_sequence_centres_the_star_and_archives_every_frame(rig: Rig) -> None:
    end = await rig.run_to_end(QUICK)
    assert end["outcome"] == "completed", end
    folder = _sequence_dir(rig)
    table = Table.read(folder / "telemetry.ecsv", format="ascii.ecsv")
    kinds = [str(k) for k in table["kind"]]
    assert kinds[:4] == ["psf_sky", "sky_optimization", "sky_science", "psf"]
    assert kinds.count("science") == 4 and "optimization" in kinds
    # after optimisation the true residual (the simulator's truth, copied by the archive) is
    # inside the paper's 0.1 λ/D_L criterion
    sci = np.array([k == "science" for k in kinds])
    truth = np.hypot(np.asarray(table["sim_tt_x_lod"])[sci], np.asarray(table["sim_tt_y_lod"])[sci])
    assert truth[0] < 0.1, truth
    # every frame is a FITS file with the standard and QACITS keywords, 1-based sub-array origin
    files = sorted(folder.glob("*.fits"))
    assert len(files) == len(table)
    header = fits.getheader(folder / str(table["file"][-1]))
    for key in ("DATE-OBS", "EXPTIME", "COADDS", "INSTRUME", "SUBX0", "SIMTTX", "QCTTX",
                "QCVCX", "QCFPSF", "QCKIND"):
        assert key in header, key
    assert header["QCKIND"] == "science" and header["SUBX0"] == 1
    assert "SIMVCX" not in header   # the true centre never reaches the daemon's frames
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["outcome"] == "completed"
    assert json.loads((folder / "calibration.json").read_text())["vortex_center_px"]


async def test_the_glow_fit_finds_a_vortex_moved_off_the_nominal_centre(rig: Rig) -> None:
    true_center = (543.37, 495.81)
    await rig.control.request("scenario", {"change": {"vortex_center_px": list(true_center)}})
    assert (await rig.truth())["vortex_center_px"] == pytest.approx(true_center)
    started = await rig.client.request("calibrate", {"params": {}})
    assert started["state"] == "calibrating"
    status = await rig.wait_state({"idle", "fault"})
    assert status["state"] == "idle", status.get("fault")
    cal = status["calibration"]
    for fit, true, sigma in zip(cal["vortex_center_px"], true_center,
                                cal["vortex_center_sigma_px"], strict=True):
        assert sigma <= 0.07
        assert abs(fit - true) < 3 * sigma, (fit, true, sigma)


async def test_status_answers_during_an_exposure(rig: Rig) -> None:
    await rig.run_to_end({**QUICK, "science.frames": 1})
    # hold the next exposure for 30 s of wall time: status must answer meanwhile
    await rig.control.request("inject", {"stall_expose_s": 30.0})
    await rig.client.request("calibrate", {"params": {}})
    quick = daemon_client(rig.daemon, timeout_s=2.0, retries=0)
    try:
        deadline = time.monotonic() + 60.0
        while not (await _camera_status(rig))["exposing"]:   # each poll is a round trip
            assert time.monotonic() < deadline, "the daemon never started its exposure"
        status = await quick.request("status")
        assert status["state"] == "calibrating"
        assert (await quick.request("ping"))["server"] == "qacitsd"
    finally:
        quick.close()
        await rig.client.request("abort", {"reason": "test over"})


async def _camera_status(rig: Rig) -> dict:
    cam = sim_client(rig.sim, "camera", timeout_s=10.0)
    try:
        return dict((await cam.request("status")).result)
    finally:
        cam.close()


async def test_a_frame_with_no_star_gets_no_correction(rig: Rig) -> None:
    # the star leaves the vortex for good once science has begun: every frame after that
    # must be refused and no offset sent for it
    params = {"science.frames": 0, "max_invalid": 1000, "science.deadband_lod": 0.0}
    async with rig.client.subscribe(["frame"]) as sub:
        await rig.client.request("start", {"params": params})
        jumped_at_s = None
        refused = []
        while len(refused) < 3:
            got = await sub.next(timeout_s=60.0)
            assert got is not None, "no telemetry"
            _, data = got
            if data.get("kind") != "science":
                continue
            if jumped_at_s is None:
                truth = (await rig.control.request(
                    "scenario", {"change": {"star_jump_px": [300, 300]}})).result
                jumped_at_s = truth["t_s"]   # the frames that start later see no star
                n_offsets = truth["offsets_commanded_px"]
                continue
            if data["t_s"] >= jumped_at_s:
                refused.append(data)
    await rig.client.request("stop")
    assert all(not f["estimate"]["valid"] and "no star" in f["estimate"]["reason"]
               for f in refused), [(f["t_s"], f["estimate"]["reason"]) for f in refused]
    assert all(f["correction"] is None for f in refused)
    after = (await rig.truth())["offsets_commanded_px"]
    # at most the correction of the frame in flight when the star left
    moved = math.hypot(after[0] - n_offsets[0], after[1] - n_offsets[1])
    assert moved < 0.2 * 8.93


def test_the_demo_runs_a_sequence_and_prints_one_json_line(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "qacitsd.demo", "--profile", "fast", "--frames", "3",
         "--out", str(tmp_path / "demo"), "--json"],
        capture_output=True, text=True, timeout=280, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1
    result = json.loads(lines[0])
    for key in ("converged", "science_frames", "calibration_s", "optimization_s",
                "residual_rms_mas", "residual_mean_mas", "data_dir"):
        assert key in result, key
    assert result["converged"] is True and result["science_frames"] == 3
    assert Path(result["data_dir"]).is_dir()
    # as the service runs: both processes served CURVE only, the daemon its instruments' client
    for log in ("qacitsd.log", "qacits-sim.log"):
        ready = [json.loads(line) for line in (tmp_path / "demo" / log).read_text().splitlines()
                 if '"event": "ready"' in line]
        assert ready and ready[0]["curve"] is True, log
    config = (tmp_path / "demo" / "qacitsd.toml").read_text()
    assert config.count("server_public_key_file") == 2 and "sim.key" in config


async def test_calibrate_matrix_recovers_the_misrotated_mapping(rig_factory) -> None:
    from qacitsd.core.control import CommandMatrix

    sim, daemon = rig_factory(scenario="misrotated")
    client = daemon_client(daemon, timeout_s=30.0)
    control = sim_client(sim, timeout_s=30.0)
    try:
        mapping = np.array((await control.request("truth")).result["mapping_matrix"])
        rotation = math.degrees(math.atan2(mapping[1, 0], mapping[0, 0]))
        scale = math.hypot(mapping[0, 0], mapping[1, 0])
        assert rotation == pytest.approx(8.0, abs=0.01)
        rig = Rig(sim, daemon, Path(), client, control)
        await client.request("calibrate_matrix", {"params": {}})
        status = await rig.wait_state({"idle", "fault"}, timeout_s=240.0)
        assert status["state"] == "idle", status["fault"]
        fit = status["command_matrix_fit"]
        geometry, response = fit["geometry"], fit["response"]
        assert fit["used"] == "geometry"
        assert abs(geometry["rotation_deg"] - rotation) < 0.5
        assert abs(geometry["scale"] / scale - 1.0) < 0.02
        # the outer estimates' response folds in the estimator's own errors and noise
        assert abs(response["rotation_deg"] - rotation) < 3.0
        assert abs(response["scale"] / scale - 1.0) < 0.2
        # the loop now runs with the measured matrix: a sequence converges on this scenario
        used = CommandMatrix(tuple(tuple(r) for r in status["command_matrix_px_per_lod"]))
        assert used.px_per_lod == tuple(tuple(r) for r in geometry["command_matrix_px_per_lod"])
        end = await rig.run_to_end({"science.frames": 2, "reuse_calibration": True})
        assert end["outcome"] == "completed", end
    finally:
        client.close()
        control.close()
