"""CurveZMQ at the socket level: a RequestServer with the allow-list, real loopback sockets."""

from __future__ import annotations

import asyncio
import shutil
import stat
from pathlib import Path
from typing import Any

import pytest
import zmq
import zmq.asyncio

from instruments.errors import InstrumentTimeout
from instruments.zmq_client import RequestClient
from instruments.zmq_curve import (
    CurveClient,
    CurveError,
    create_keypair,
    load_keypair,
    load_public_key,
    start_authenticator,
)
from instruments.zmq_server import Command, RequestServer, ServerRequest


async def _echo(req: ServerRequest) -> dict[str, Any]:
    return {"echo": req.args}


@pytest.fixture
def keys(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "allowed").mkdir()
    out = {name: create_keypair(tmp_path / "keys", name)[1]
           for name in ("server", "alice", "bob")}
    shutil.copy(tmp_path / "keys" / "alice.key", tmp_path / "allowed" / "alice.key")
    return out


def _client(endpoint: str, keys: dict[str, Path], who: str | None) -> RequestClient:
    curve = (CurveClient(load_keypair(keys[who]), load_public_key(keys["server"]))
             if who else None)
    return RequestClient(endpoint, name=who or "plain", timeout_s=1.0, retries=0, curve=curve)


async def test_the_allow_list_admits_its_keys_live_and_refuses_the_rest(
        tmp_path: Path, keys: dict[str, Path]) -> None:
    ctx = zmq.asyncio.Context()
    auth = await start_authenticator(ctx, tmp_path / "allowed", server="test")
    server = RequestServer.bind(ctx, "tcp://127.0.0.1:*", {"echo": Command(_echo)},
                                name="test", curve=load_keypair(keys["server"]))
    task = asyncio.create_task(server.serve())
    alice, bob, plain = (_client(server.endpoint, keys, w) for w in ("alice", "bob", None))
    try:
        assert (await alice.request("echo", {"x": 1})).result == {"echo": {"x": 1}}
        for stranger in (bob, plain):
            with pytest.raises(InstrumentTimeout):
                await stranger.request("echo", {"x": 2})
        # a key dropped into the directory is admitted at the next connection, no restart
        shutil.copy(tmp_path / "keys" / "bob.key", tmp_path / "allowed" / "bob.key")
        bob.close()
        bob = _client(server.endpoint, keys, "bob")
        assert (await bob.request("echo", {"x": 3})).result == {"echo": {"x": 3}}
    finally:
        for c in (alice, bob, plain):
            c.close()
        task.cancel()
        await server.close()
        auth.stop()
        ctx.term()


async def test_an_authenticator_without_its_directory_refuses_to_start(tmp_path: Path) -> None:
    ctx = zmq.asyncio.Context()
    try:
        with pytest.raises(CurveError, match="does not exist"):
            await start_authenticator(ctx, tmp_path / "missing", server="test")
    finally:
        ctx.term()


def test_key_files_are_private_and_never_overwritten(tmp_path: Path) -> None:
    public, secret = create_keypair(tmp_path / "k", "obs")
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert stat.S_IMODE(public.stat().st_mode) == 0o644
    before = secret.read_bytes()
    with pytest.raises(CurveError, match="not overwritten"):
        create_keypair(tmp_path / "k", "obs")
    assert secret.read_bytes() == before
    with pytest.raises(CurveError, match="holds no secret"):
        load_keypair(public)
    with pytest.raises(CurveError, match="identity of letters"):
        create_keypair(tmp_path / "k", "../evil")
