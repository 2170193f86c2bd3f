"""The probes that held before issue 19, kept holding: CURVE refuses plain, unknown and forged
keys on the command and telemetry ports; tokens are uuid4 in 0600 files; no path can be set by
command; deep JSON, 100 MB frames and 100 000 distinct ids stay bounded; no secret reaches the
logs, the telemetry or the FITS files."""

from __future__ import annotations

import asyncio
import json
import os
import stat
import uuid
from pathlib import Path

import pytest
import zmq
from astropy.io import fits

from instruments import wire
from instruments.errors import RemoteError
from instruments.zmq_curve import CurveClient, KeyPair, load_keypair, load_public_key
from qacitsd.client import DaemonClient, DaemonError, DaemonUnreachable, client_token, token_path
from tests.security.conftest import SecRig, exchange_batches, rss_mb

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


async def test_curve_refuses_plain_unknown_and_forged_keys_on_both_ports(rig: SecRig) -> None:
    server = load_public_key(rig.keys.public("qacitsd"))
    stranger = load_keypair(rig.keys.secret("stranger"))
    forged = KeyPair(load_keypair(rig.keys.secret("alice")).public, stranger.secret)
    outsiders = {"plain": None, "stranger": CurveClient(stranger, server),
                 "forger": CurveClient(forged, server)}
    clients = {who: DaemonClient(rig.daemon.ready["command"], token="alice@lab/1",
                                 timeout_s=1.5, retries=0,
                                 telemetry_endpoint=rig.daemon.ready["telemetry"], curve=curve)
               for who, curve in outsiders.items()}
    subs = {who: c.subscribe(["heartbeat"]) for who, c in clients.items()}
    mine = rig.client.subscribe(["heartbeat"])
    try:
        for client in clients.values():
            with pytest.raises(DaemonUnreachable):
                await client.request("status")
        for _ in range(3):   # alice hears three heartbeats; the outsiders none
            assert await mine.next(timeout_s=30.0) is not None
        for who, sub in subs.items():
            assert await sub.next(timeout_s=0.05) is None, who
    finally:
        for sub in (*subs.values(), mine):
            sub.close()
        for client in clients.values():
            client.close()


def test_the_client_token_is_a_uuid4_in_a_private_file(tmp_path: Path) -> None:
    env = {"XDG_RUNTIME_DIR": str(tmp_path), "USER": "alice"}
    token = client_token(env)
    name, _, random = token.partition("/")
    assert name.startswith("alice@") and uuid.UUID(random).version == 4
    path = token_path(env)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert client_token(env) == token


async def test_no_path_can_be_set_by_command(rig: SecRig) -> None:
    for key in ("daemon.data_root", "model.path", "auth.secret_key_file",
                "auth.allowed_clients_dir", "data_root", "path"):
        for command in ("set", "start"):
            with pytest.raises(DaemonError) as refused:
                await rig.client.request(command, {"params": {key: "/tmp/evil"}})
            assert refused.value.code == "invalid_argument" and "unknown parameter" in (
                refused.value.message), (command, key)
    for name in ("../../etc/passwd", "/etc/passwd", "scenarios/../x", "keck-oct2015.toml"):
        with pytest.raises(RemoteError) as refused:
            await rig.control.request("scenario", {"load": name})
        assert refused.value.code == "invalid_argument", name


async def test_hostile_sizes_stay_bounded(rig: SecRig) -> None:
    pid = rig.daemon.pid
    before = rss_mb(pid)
    ctx = zmq.Context()
    try:
        sock = rig.dealer(ctx, "bob")
        # JSON nested 100 000 deep: refused with an answer, no recursion
        deep = b'{"id": "x", "command": "ping", "args": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
        sock.send_multipart([wire.TAG, deep])
        assert await asyncio.to_thread(sock.poll, 30_000)
        reply = json.loads(sock.recv_multipart()[-1])
        assert reply["ok"] is False and reply["error"]["code"] in ("bad_message", "too_large")
        # 100 000 requests under distinct ids: the request memory is bounded
        pings = (wire.encode_request("ping", request_id=str(uuid.uuid4()))[1]
                 for _ in range(100_000))
        assert await asyncio.to_thread(exchange_batches, sock, pings) == 100_000
        sock.close(0)
        # a 100 MB frame: over the 1 MiB frame limit, the peer is disconnected before it is held
        big = rig.dealer(ctx, "bob")
        big.send(b"\x00" * 100_000_000, copy=False)
        status = await rig.client.request("status")   # the daemon answers meanwhile
        assert status["state"] in ("idle",)
        big.close(0)
    finally:
        ctx.term()
    after = rss_mb(pid)
    print(f"\ndeep JSON, 100 000 ids, a 100 MB frame: daemon RSS {before:.0f} -> {after:.0f} MB")
    assert after - before < 64.0


async def test_no_secret_reaches_the_logs_the_telemetry_or_the_archive(rig: SecRig) -> None:
    secret_token = "alice@lab/0f3c9d2e-5b1a-4c7e-9e2d-7a6b5c4d3e2f"
    alice = rig.client_as("alice", token=secret_token)
    telemetry: list[str] = []
    try:
        async with alice.subscribe() as sub:
            started = await alice.request("start", {"params": {"science.frames": 1}})
            while True:
                got = await sub.next(timeout_s=120.0)
                assert got is not None
                telemetry.append(json.dumps(got))
                if (got[0] == "sequence" and got[1].get("event") == "end") or (
                        got[0] == "state" and got[1].get("state") == "fault"):
                    break
        status = await alice.request("status")
    finally:
        alice.close()
    assert status["last_outcome"]["sequence_id"] == started["sequence_id"], status
    assert status["last_outcome"]["outcome"] == "completed", status
    data_dir = Path(status["data_dir"])
    secrets = {"the token": secret_token.split("/")[1]}
    for name in ("qacitsd", "sim", "alice", "control"):
        secret = load_keypair(rig.keys.secret(name)).secret
        assert secret is not None
        secrets[f"{name}'s secret key"] = secret.decode()
    texts = {"daemon log": rig.daemon.stderr_path.read_text(errors="replace"),
             "simulator log": rig.sim.stderr_path.read_text(errors="replace"),
             "telemetry": "\n".join(telemetry)}
    for path in sorted(data_dir.rglob("*")):
        if path.suffix == ".fits":
            with fits.open(path) as hdul:
                texts[path.name] = "\n".join(repr(h.header) for h in hdul)
        elif path.is_file():
            texts[path.name] = path.read_text(errors="replace")
    assert any(name.endswith(".fits") for name in texts)
    for what, secret in secrets.items():
        for where, text in texts.items():
            assert secret not in text, f"{what} in {where}"
    assert os.path.getsize(rig.daemon.stderr_path) > 0
