"""`qacits-sim crb --scenario`: the photon-noise bound for a named scenario, as a real process."""

from __future__ import annotations

import json
import subprocess
import sys


def _crb(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim.cli", "crb", *args], capture_output=True,
                          text=True, timeout=120, check=False)


def test_scenario_sets_the_star_and_a_fainter_star_has_a_higher_bound() -> None:
    bright = _crb("--scenario", "keck-oct2015", "--itime", "0.2", "--coadds", "10", "--json")
    faint = _crb("--scenario", "faint", "--itime", "0.2", "--coadds", "10", "--json")
    assert bright.returncode == 0 and faint.returncode == 0, bright.stderr + faint.stderr
    b, f = json.loads(bright.stdout), json.loads(faint.stdout)
    assert b["lp_mag"] == 5.2 and f["lp_mag"] == 8.0
    # 2.8 mag fainter: 13× fewer photons, so the bound grows by at least √13 ≈ 3.6
    assert f["sigma_combined_mas"] > 3.6 * b["sigma_combined_mas"] > 0
    explicit = _crb("--scenario", "faint", "--lp-mag", "5.2", "--itime", "0.2", "--coadds", "10",
                    "--json")
    assert json.loads(explicit.stdout)["lp_mag"] == 5.2   # a flag overrides the scenario


def test_unknown_scenario_is_a_one_line_error() -> None:
    r = _crb("--scenario", "no-such-night")
    assert r.returncode == 2 and "no scenario named 'no-such-night'" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
