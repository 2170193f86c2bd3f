"""`qacits-sim demo` end to end: a real simulator process, the ZeroMQ drivers and the estimator."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from astropy.io import fits

pytestmark = pytest.mark.slow


def test_demo_centres_the_star_and_saves_every_frame(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    done = subprocess.run(
        [sys.executable, "-m", "sim.cli", "demo", "--profile", "full", "--frames", "4",
         "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=240, check=False,
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 4
    # keck-oct2015 starts 0.35, −0.25 λ/D_L off; the PSF-based first offset and the
    # corrections bring it within the paper's 0.1 λ/D_L optimisation criterion (≈ 9 mas).
    assert summary["final_truth_amplitude_mas"] < 9.0
    start = math.hypot(*summary["initial_truth_mas"])
    assert start < 0.5 * math.hypot(0.35, 0.25) * 89.0   # the first offset did most of it
    # The offline command read the saved frames and agreed that the estimate is valid.
    offline = summary["offline_estimate"]
    assert offline is not None and offline["valid"] is True
    assert {"di_inner", "di_outer", "tt_inner", "tt_outer", "tt", "bad_fraction"} <= set(offline)
    frames = sorted(out.glob("opt-[0-9][0-9][0-9].fits"))
    assert len(frames) == 4
    header = fits.getheader(frames[-1])
    assert header["QCKIND"] == "optimisation" and "SIMTTX" in header and header["COADDS"] == 10
    assert (out / "psf.fits").exists() and (out / "psf-sky.fits").exists()


def test_demo_rejects_out_of_range_parameters() -> None:
    done = subprocess.run([sys.executable, "-m", "sim.cli", "demo", "--gain", "3"],
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 2 and "--gain must be within" in done.stderr
