"""Issue 19 item 3: the simulator and the daemon's instrument links are authenticated — a client
without an allowed key gets nothing from any simulator port (no truth, no inject, no offset),
and the daemon reaches both instruments by CURVE."""

from __future__ import annotations

import asyncio

import pytest

from instruments.errors import InstrumentTimeout
from instruments.zmq_client import RequestClient
from instruments.zmq_curve import CurveClient, KeyPair, load_keypair, load_public_key
from tests.security.conftest import SecRig, log_events

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

PORTS = ("camera", "telescope", "control")
WANTS = {"camera": ("status", {}), "telescope": ("offset", {"dx_px": 8000.0, "dy_px": 0.0}),
         "control": ("truth", {})}


async def test_a_plain_or_unknown_client_gets_nothing_from_any_simulator_port(
        rig: SecRig) -> None:
    before = (await rig.control.request("truth")).result["offsets_commanded_px"]
    stranger = load_keypair(rig.keys.secret("stranger"))
    # a forger: the daemon's public key, without its secret
    forged = KeyPair(load_keypair(rig.keys.secret("qacitsd")).public, stranger.secret)
    sim_public = load_public_key(rig.keys.public("sim"))
    async def nothing_for(who: str, curve: CurveClient | None, port: str) -> None:
        command, args = WANTS[port]
        client = RequestClient(rig.sim.ready[port], name=f"{who}-{port}", timeout_s=1.5,
                               retries=0, curve=curve)
        try:
            with pytest.raises(InstrumentTimeout) as nothing:
                await client.request(command, args)
            assert not nothing.value.acked, (who, port)   # not even an acknowledgement
        finally:
            client.close()

    await asyncio.gather(*(
        nothing_for(who, curve, port) for port in PORTS
        for who, curve in (("plain", None), ("stranger", CurveClient(stranger, sim_public)),
                           ("forger", CurveClient(forged, sim_public)))))
    # nothing moved; the denials are in the simulator's log
    after = (await rig.control.request("truth")).result["offsets_commanded_px"]
    assert after == before
    denied = [e for e in log_events(rig.sim) if e.get("event") == "curve_denied"]
    assert any(e.get("client_key") == stranger.public.decode() for e in denied)


async def test_the_daemon_reaches_its_instruments_by_curve(rig: SecRig) -> None:
    status = await rig.client.request("status")
    assert status["instruments"]["camera"]["ok"] and status["instruments"]["telescope"]["ok"]
    allowed = [e for e in log_events(rig.sim) if e.get("event") == "curve_allowed"]
    assert any(e.get("client") == "qacitsd" for e in allowed)
    assert rig.sim.ready["curve"] is True and rig.daemon.ready["curve"] is True
    # the control key the harness uses is allowed; the daemon's observers are not
    bob = rig.sim_as("control", "bob", timeout_s=1.5, retries=0)
    try:
        with pytest.raises(InstrumentTimeout):
            await bob.request("truth")
    finally:
        bob.close()
