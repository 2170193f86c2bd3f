"""Issue 19 item 7: what is unsafe is refused at start-up; a revoked key loses its open
sessions; manual offsets have a cumulative limit; only a command that succeeds takes the lock."""

from __future__ import annotations

import asyncio
import functools
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from qacitsd import launch
from qacitsd.client import DaemonError
from tests.security.conftest import SecRig

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]
MOCKS = {"camera": {"driver": "mock"}, "telescope": {"driver": "mock"}}


def _daemon(tmp: Path, config: Path, *extra: str, env: dict[str, str] | None = None
            ) -> subprocess.CompletedProcess[str]:
    """qacitsd run to its first failure (a refusal exits before the ready line)."""
    return subprocess.run([sys.executable, "-m", "qacitsd.app", "--config", str(config),
                           "--data-root", str(tmp / "data"), *extra],
                          capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env={**os.environ, **(env or {})})


def _sim(*extra: str) -> subprocess.CompletedProcess[str]:
    """qacits-sim serve run to its first failure."""
    return subprocess.run([sys.executable, "-m", "sim.cli", "serve", "--profile", "fast",
                           *extra], capture_output=True, text=True, timeout=120, cwd=ROOT)


def _all(*runs: Callable[[], subprocess.CompletedProcess[str]]
         ) -> list[subprocess.CompletedProcess[str]]:
    """Run the refusals side by side (each one a process start)."""
    with ThreadPoolExecutor(len(runs)) as pool:
        return list(pool.map(lambda run: run(), runs))


def test_a_network_endpoint_without_curve_is_refused(tmp_path: Path) -> None:
    config = launch.write_daemon_config(tmp_path / "qacitsd.toml", MOCKS)
    *daemons, sim = _all(
        *(functools.partial(_daemon, tmp_path, config, option, endpoint)
          for option, endpoint in (("--command-endpoint", "tcp://0.0.0.0:*"),
                                   ("--telemetry-endpoint", "tcp://*:0"),
                                   ("--command-endpoint", "ipc://@qacits-abstract"))),
        functools.partial(_sim, "--camera-endpoint", "tcp://0.0.0.0:0"))
    for done in daemons:
        assert done.returncode == 2, done.stderr
        assert "can be reached from other machines" in done.stderr and "curve" in done.stderr
    assert sim.returncode == 1 and "CURVE is off" in sim.stderr


def test_a_readable_secret_key_or_an_open_allow_list_is_refused(tmp_path: Path) -> None:
    configs = []
    for case in ("key", "dir", "sim"):   # one key layout per case: the three run side by side
        keys = launch.make_curve_keys(tmp_path / case / "curve")
        configs.append((keys, launch.write_daemon_config(
            tmp_path / case / "qacitsd.toml", {**MOCKS, "auth": keys.daemon_config()["auth"]})))
    (key_case, key_config), (dir_case, dir_config), (sim_case, _) = configs
    os.chmod(key_case.secret("qacitsd"), 0o644)
    os.chmod(dir_case.daemon_clients, 0o777)
    os.chmod(sim_case.secret("sim"), 0o640)
    readable, open_dir, sim = _all(
        functools.partial(_daemon, tmp_path / "key", key_config),
        functools.partial(_daemon, tmp_path / "dir", dir_config),
        functools.partial(_sim, "--camera-endpoint", "tcp://127.0.0.1:*", "--telescope-endpoint",
                          "tcp://127.0.0.1:*", "--control-endpoint", "tcp://127.0.0.1:*",
                          *sim_case.sim_args()))
    assert readable.returncode == 1 and "mode 0644" in readable.stderr
    assert "chmod 600" in readable.stderr
    assert open_dir.returncode == 1 and "others could add a key" in open_dir.stderr
    assert sim.returncode == 1 and "mode 0640" in sim.stderr


async def test_an_ipc_socket_in_use_is_not_stolen(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    env = {"XDG_RUNTIME_DIR": str(run)}
    config = launch.write_daemon_config(tmp_path / "qacitsd.toml", MOCKS)
    first = launch.start("qacitsd", [sys.executable, "-m", "qacitsd.app", "--config",
                                     str(config), "--data-root", str(tmp_path / "d1")],
                         tmp_path / "first.log", env=env)
    try:
        second = _daemon(tmp_path, config, env=env)
        assert second.returncode == 1 and "another server is listening there" in second.stderr
        from qacitsd.client import DaemonClient

        client = DaemonClient(first.ready["command"], token="t@h/1", timeout_s=10.0)
        try:   # the first one still has its clients
            assert (await client.request("ping"))["pid"] == first.pid
        finally:
            client.close()
    finally:
        first.kill()
    # the socket a killed daemon left behind is stale: the next one takes its place
    assert Path(first.ready["command"].removeprefix("ipc://")).exists()
    again = launch.start("qacitsd", [sys.executable, "-m", "qacitsd.app", "--config",
                                     str(config), "--data-root", str(tmp_path / "d2")],
                         tmp_path / "again.log", env=env)
    assert again.stop() == 0
    # a runtime directory open to others is refused without CURVE
    os.chmod(run / "qacits", 0o755)
    refused = _daemon(tmp_path, config, env=env)
    assert refused.returncode == 1 and "open to every user" in refused.stderr


async def test_a_revoked_key_loses_its_sessions_and_its_lock(rig: SecRig) -> None:
    bob = rig.client_as("bob", token="bob@lab/1")
    allowed = rig.keys.daemon_clients / "bob.key"
    parked = rig.keys.root / "bob.key.revoked"
    sub_bob = bob.subscribe(["heartbeat"])
    sub_alice = rig.client.subscribe(["heartbeat"])
    try:
        assert await sub_bob.next(timeout_s=30.0) is not None
        await bob.request("set", {"params": {"science.gain_p": 0.3}})   # bob holds the lock
        shutil.move(allowed, parked)                                     # revoked
        refused = None
        for _ in range(200):   # each try a round trip: the daemon re-reads the list within 2 s
            try:
                await bob.request("ping")
            except DaemonError as exc:
                refused = exc
                break
            await rig.client.request("ping")
        assert refused is not None and refused.code == "unauthorized", "bob still answered"
        await rig.wait_log(lambda e: e.get("event") == "curve_sessions_dropped"
                           and "bob" in e.get("clients", []))
        status = await rig.client.request("status")
        assert status["lock"]["holder"] is None                          # his lock went too
        await rig.wait_log(lambda e: e.get("event") == "lock_released_revoked")
        # his subscription: what was queued before the drop, then nothing while alice hears on
        while await sub_bob.next(timeout_s=0.05) is not None:
            pass
        for _ in range(3):
            assert await sub_alice.next(timeout_s=30.0) is not None
        assert await sub_bob.next(timeout_s=0.05) is None
    finally:
        if parked.exists():
            shutil.move(parked, allowed)
        sub_bob.close()
        sub_alice.close()
        bob.close()


async def test_manual_offsets_have_a_cumulative_limit(rig: SecRig) -> None:
    limit = 128.0   # safety.max_manual_sum_px
    net = (await rig.client.request("offset", {"dx_px": 0.0, "dy_px": 0.0}))["manual_net_px"]
    before = (await rig.control.request("truth")).result["offsets_commanded_px"]
    accepted = refused = 0
    moved = [0.0, 0.0]
    for _ in range(6):   # six `offset 64 64`: 384 px if nothing added them up
        try:
            await rig.client.request("offset", {"dx_px": 64.0, "dy_px": 64.0})
            accepted += 1
            moved = [moved[0] + 64.0, moved[1] + 64.0]
        except DaemonError as exc:
            assert exc.code == "offset_refused" and "max_manual_sum_px" in exc.message
            refused += 1
    after = (await rig.control.request("truth")).result["offsets_commanded_px"]
    assert refused >= 4 and abs(net[0] + moved[0]) <= limit
    assert after[0] - before[0] == pytest.approx(moved[0], abs=1e-6)   # the telescope's word
    # moving back frees the budget (in steps within safety.max_offset_px)
    for _ in range(accepted):
        await rig.client.request("offset", {"dx_px": -64.0, "dy_px": -64.0})
    print(f"\nsix offset 64 64: {accepted} accepted, {refused} refused; the telescope moved "
          f"{after[0] - before[0]:.0f} px")


async def test_a_refused_command_takes_no_lock(rig: SecRig) -> None:
    bob = rig.client_as("bob", token="bob@lab/1")
    try:
        with pytest.raises(DaemonError) as refused:
            await rig.client.request("start", {"params": {"science.frames": -1}})
        assert refused.value.code == "invalid_argument"
        with pytest.raises(DaemonError):
            await rig.client.request("offset", {"dx_px": 1e6, "dy_px": 0.0})
        assert (await rig.client.request("status"))["lock"]["holder"] is None
        await bob.request("set", {"params": {"science.gain_p": 0.3}})   # at once, not in 600 s
        assert (await bob.request("status"))["lock"]["holder"] == "bob"
        await bob.request("unlock")
    finally:
        bob.close()


async def test_concurrent_commands_leave_one_holder(rig: SecRig) -> None:
    bob = rig.client_as("bob", token="bob@lab/1")
    try:
        results = await asyncio.gather(
            rig.client.request("set", {"params": {"science.gain_p": 0.3}}),
            bob.request("set", {"params": {"science.gain_p": 0.25}}), return_exceptions=True)
        ok = [r for r in results if not isinstance(r, BaseException)]
        assert len(ok) == 1, results
        holder = (await bob.request("status"))["lock"]["holder"]
        assert holder in ("alice", "bob")
        await (rig.client if holder == "alice" else bob).request("unlock")
    finally:
        bob.close()
