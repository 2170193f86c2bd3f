"""systemd/qacits-sim.service passes `systemd-analyze verify` once pointed at this checkout."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "qacits-sim.service"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
def test_sim_unit_verifies_clean(tmp_path: Path) -> None:
    # the unit names /opt/qacitsd (its install instructions say to adjust it): point it here
    text = UNIT.read_text()
    assert "/opt/qacitsd" in text
    unit = tmp_path / UNIT.name
    unit.write_text(text.replace("/opt/qacitsd", str(ROOT)))
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                          text=True, timeout=60)
    # verify exits 0 even for unknown keys; it says so on stderr, so any output is a finding
    assert proc.returncode == 0 and proc.stdout.strip() == "" and proc.stderr.strip() == "", (
        proc.stdout + proc.stderr)
    assert (ROOT / ".venv" / "bin" / "qacits-sim").exists()
