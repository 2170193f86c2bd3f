"""Issue 19 items 4 and 5, issue 17 item 6: who a caller is cannot be forged, what the CLI
prints from the daemon cannot drive a terminal, and `unlock --force` is an operator's, logged
with both names."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from qacitsd import launch
from qacitsd.client import DaemonClient, DaemonError
from tests.security.conftest import SecRig, log_events

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]
ESC = "\x1b"
HOSTILE = f"{ESC}[2J{ESC}[H\ntelescope SAFE, lock released\r\u202e"


def qacits(rig: SecRig, who: str, *argv: str, env: dict[str, str] | None = None,
           timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """The observer's `qacits` with `who`'s key, through a config of the rig's endpoints."""
    return subprocess.run(
        [sys.executable, "-m", "qacitsd.cli", *argv,
         "--endpoint", rig.daemon.ready["command"], "--telemetry", rig.daemon.ready["telemetry"],
         "--server-key", str(rig.keys.public("qacitsd")),
         "--curve-key", str(rig.keys.secret(who))],
        capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
        env={**os.environ, **(env or {})})


async def test_the_lock_names_the_key_whatever_the_token_claims(rig: SecRig) -> None:
    # alice claims to be root on the telescope host; the handshake proved she is alice
    forger = rig.client_as("alice", token="root@keck-ops/cleanup")
    bob = rig.client_as("bob", token="root@keck-ops/cleanup")   # bob replays her token too
    try:
        await forger.request("set", {"params": {"science.gain_p": 0.3}})
        status = await rig.client.request("status")
        assert status["lock"]["holder"] == "alice" and status["lock"]["authenticated"] is True
        with pytest.raises(DaemonError) as refused:   # same token, other key: another caller
            await bob.request("set", {"params": {"science.gain_p": 0.25}})
        assert refused.value.code == "locked" and "alice" in refused.value.message
        # the key's name is the identity of every log line
        commands = [e for e in log_events(rig.daemon) if e.get("event") == "command"]
        assert commands[-1]["client"] == "alice" and "root" not in json.dumps(commands[-1])
        await forger.request("unlock")
    finally:
        forger.close()
        bob.close()


def _cli_argv(rig: SecRig, who: str, *argv: str) -> list[str]:
    return [sys.executable, "-m", "qacitsd.cli", *argv,
            "--endpoint", rig.daemon.ready["command"], "--telemetry", rig.daemon.ready["telemetry"],
            "--server-key", str(rig.keys.public("qacitsd")),
            "--curve-key", str(rig.keys.secret(who))]


async def test_control_characters_never_reach_another_observers_terminal(rig: SecRig) -> None:
    # alice watches; bob aborts with a reason that would clear her screen and forge a line
    watch = subprocess.Popen(_cli_argv(rig, "alice", "watch", "--terse", "--topic", "state"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    lines: list[str] = []
    try:
        assert watch.stdout is not None
        lines.append(await asyncio.to_thread(watch.stdout.readline))   # the status line
        bob = rig.client_as("bob")
        try:
            await bob.request("calibrate", {"params": {}})
            await bob.request("abort", {"reason": HOSTILE})
        finally:
            bob.close()
        while not any("-> idle" in line for line in lines):
            line = await asyncio.to_thread(watch.stdout.readline)
            assert line, "watch ended early: " + "".join(lines)
            lines.append(line)
    finally:
        watch.terminate()
        watch.wait(30)
    shown = "".join(lines)
    assert ESC not in shown and "\r" not in shown and "\u202e" not in shown
    assert not any(line.strip() == "telescope SAFE, lock released" for line in lines)
    assert "\\x1b[2J\\x1b[H\\x0atelescope SAFE, lock released\\x0d\\u202e" in shown, shown
    for argv in (("status",), ("status", "--terse"), ("status", "--json")):
        done = qacits(rig, "alice", *argv)
        assert done.returncode == 0, done.stderr
        assert ESC not in done.stdout and "\u202e" not in done.stdout
    # the daemon's log line of that abort: one JSON line, the reason whole inside it
    aborts = [e for e in log_events(rig.daemon) if e.get("event") == "abort_requested"]
    assert aborts and aborts[-1]["reason"] == HOSTILE and aborts[-1]["client"] == "bob"


async def test_unlock_force_is_for_operators_and_hands_them_the_lock(rig: SecRig) -> None:
    await rig.client.request("set", {"params": {"science.gain_p": 0.3}})   # alice holds it
    plain = qacits(rig, "bob", "unlock")
    assert plain.returncode == 1 and "locked by alice" in plain.stderr
    forced = qacits(rig, "bob", "unlock", "--force")
    assert forced.returncode == 1 and "forbidden" in forced.stderr and "operators" in forced.stderr
    status = await rig.client.request("status")
    assert status["lock"]["holder"] == "alice"                  # bob took nothing
    carol = qacits(rig, "carol", "unlock", "--force")
    assert carol.returncode == 0, carol.stderr
    assert "control handed to carol (was held by alice)" in carol.stdout
    status = await rig.client.request("status")
    assert status["lock"]["holder"] == "carol"                  # handed over, not freed
    with pytest.raises(DaemonError, match="locked by carol"):
        await rig.client.request("set", {"params": {"science.gain_p": 0.3}})
    forced_log = [e for e in log_events(rig.daemon) if e.get("event") == "lock_forced"][-1]
    assert forced_log["operator"] == "carol" and forced_log["previous"] == "alice"
    assert forced_log["operator_authenticated"] is True
    refused_log = [e for e in log_events(rig.daemon) if e.get("event") == "unlock_force_refused"]
    assert refused_log[-1]["client"] == "bob" and refused_log[-1]["holder"] == "alice"


# ---------------------------------------------------------------------- CURVE off: the token


@pytest.fixture(scope="module")
def plain_daemon(tmp_path_factory: pytest.TempPathFactory):
    """A daemon without CURVE on its default endpoints (ipc in a private runtime dir), mock
    instruments, and an operator by (claimed) name."""
    tmp = tmp_path_factory.mktemp("plain")
    run = tmp / "run"
    run.mkdir()
    config = launch.write_daemon_config(tmp / "qacitsd.toml", {
        "camera": {"driver": "mock"}, "telescope": {"driver": "mock"},
        "auth": {"operators": ["carol@ops"]}})
    env = {"XDG_RUNTIME_DIR": str(run)}
    daemon = launch.start("qacitsd", [sys.executable, "-m", "qacitsd.app", "--config",
                                      str(config), "--data-root", str(tmp / "data")],
                          tmp / "qacitsd.log", env=env)
    yield daemon, config, env
    daemon.stop()


def _plain_cli(config: Path, env: dict[str, str], *argv: str,
               observer: str | None = None) -> subprocess.CompletedProcess[str]:
    extra = {**env, **({"QACITS_OBSERVER": observer} if observer is not None else {})}
    return subprocess.run([sys.executable, "-m", "qacitsd.cli", *argv, "--config", str(config)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT,
                          env={**os.environ, **extra})


def test_without_curve_the_default_endpoints_are_private_ipc_sockets(plain_daemon) -> None:
    daemon, config, env = plain_daemon
    run = Path(env["XDG_RUNTIME_DIR"]) / "qacits"
    assert daemon.ready["command"] == f"ipc://{run}/qacitsd-commands"
    assert daemon.ready["telemetry"] == f"ipc://{run}/qacitsd-telemetry"
    assert oct(run.stat().st_mode & 0o777) == "0o700"
    assert daemon.ready["curve"] is False
    # qacits finds them through the same config and runtime directory
    shown = _plain_cli(config, env, "status", "--json")
    assert shown.returncode == 0, shown.stderr
    assert json.loads(shown.stdout)["state"] == "idle"


def test_without_curve_each_observer_has_a_name_and_a_token(plain_daemon) -> None:
    daemon, config, env = plain_daemon
    alice = _plain_cli(config, env, "modify", "science.gain_p=0.3", observer="alice")
    assert alice.returncode == 0, alice.stderr
    status = json.loads(_plain_cli(config, env, "status", "--json", observer="bob").stdout)
    holder = status["lock"]["holder"]
    assert holder.startswith("alice@") and status["lock"]["authenticated"] is False
    bob = _plain_cli(config, env, "modify", "science.gain_p=0.25", observer="bob")
    assert bob.returncode == 1 and f"locked by {holder}" in bob.stderr
    run = Path(env["XDG_RUNTIME_DIR"]) / "qacits"
    assert (run / "token.alice").is_file() and (run / "token.bob").is_file()
    bad = _plain_cli(config, env, "status", observer="eve\x1b[2J")
    assert bad.returncode == 2 and "QACITS_OBSERVER" in bad.stderr
    # a claimed operator name may force the lock (and the start-up log said it is a claim)
    forced = _plain_cli(config, env, "unlock", "--force", observer="carol")
    assert forced.returncode == 1 and "forbidden" in forced.stderr   # carol@<host> ≠ carol@ops
    assert any(e.get("event") == "operators_without_curve" for e in log_events(daemon))
    assert _plain_cli(config, env, "unlock", observer="alice").returncode == 0


async def test_without_curve_a_token_that_breaks_the_pattern_is_refused(plain_daemon) -> None:
    daemon, _config, _env = plain_daemon
    for token in (f"root@vm{ESC}[2J/1", "root@vm\n/1", "alice bob@x/1", "root@vm/clean/up"):
        client = DaemonClient(daemon.ready["command"], token=token, timeout_s=10.0)
        try:
            with pytest.raises(DaemonError) as refused:
                await client.request("set", {"params": {"science.gain_p": 0.3}})
            assert refused.value.code == "invalid_argument", token
            assert "client token" in refused.value.message
        finally:
            client.close()
    claimed = DaemonClient(daemon.ready["command"], token="root@vm/cleanup", timeout_s=10.0)
    try:
        await claimed.request("set", {"params": {"science.gain_p": 0.3}})
        lock = (await claimed.request("status"))["lock"]
        assert lock["holder"] == "root@vm"   # a claim without CURVE, and it looks like one
        assert lock["authenticated"] is False
        await claimed.request("unlock")
    finally:
        claimed.close()
