"""Wire protocol: framing, validation, request memory and the lazy-pirate client, in-process."""

from __future__ import annotations

import asyncio
import json
import uuid
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest
import zmq
import zmq.asyncio
from pydantic import ValidationError

from instruments import wire, zmq_server
from instruments.errors import InstrumentTimeout, ProtocolError, RemoteError
from instruments.wire import ArraySpec, RequestHeader
from instruments.zmq_client import RequestClient
from instruments.zmq_server import Command, CommandError, RequestServer, Result, ServerRequest

pytestmark = pytest.mark.timeout(60)

# Bounds on waits for things that do happen: generous, so a loaded machine never fails a test;
# a passing test waits only as long as the event takes.
EVENT_TIMEOUT_S = 20.0


async def until(condition: Any, timeout_s: float = EVENT_TIMEOUT_S) -> None:
    """Poll `condition()` until it is true (bounded): for state no future announces."""
    async with asyncio.timeout(timeout_s):
        while not condition():
            await asyncio.sleep(0.001)


# ------------------------------------------------------------------------------ framing


def test_array_round_trip_keeps_dtype_shape_and_byte_order() -> None:
    big = np.arange(12, dtype=">i4").reshape(3, 4)
    rid, frames = wire.encode_request("put", {"a": 1}, array=big)
    header = RequestHeader.model_validate_json(frames[1])
    assert header.id == rid and header.array is not None
    assert header.array.dtype == ">i4" and header.array.shape == (3, 4)
    payload = bytes(memoryview(frames[2]).cast("B"))
    out = wire.decode_array(header.array, payload)
    assert out.dtype == np.dtype(">i4")
    np.testing.assert_array_equal(out, big)


def test_decode_array_is_a_view_on_the_zmq_frame() -> None:
    arr = np.random.default_rng(0).random((64, 64), dtype=np.float32)
    spec, _ = wire.array_spec(arr)
    frame = zmq.Frame(arr.tobytes())
    out = wire.decode_array(spec, frame)
    assert not out.flags.owndata
    assert np.shares_memory(out, np.frombuffer(frame.buffer, np.uint8))
    np.testing.assert_array_equal(out, arr)


def test_payload_length_must_match_spec() -> None:
    spec = ArraySpec(dtype="<f4", shape=(2, 2))
    with pytest.raises(ProtocolError) as err:
        wire.decode_array(spec, b"\x00" * 15)
    assert err.value.code == wire.BAD_MESSAGE


@pytest.mark.parametrize("dtype", ["O", "V8", "[('a','<f4')]", "nonsense"])
def test_only_plain_dtypes_allowed(dtype: str) -> None:
    with pytest.raises(ValueError):
        ArraySpec(dtype=dtype, shape=(1,))


def test_version_mismatch_names_both_versions() -> None:
    with pytest.raises(ProtocolError) as err:
        wire.parse_tag(b"QACITS/7")
    assert err.value.code == wire.VERSION_MISMATCH
    assert "version 7" in err.value.message and f"version {wire.PROTOCOL_VERSION}" in str(err.value)
    with pytest.raises(ProtocolError) as err:
        wire.parse_tag(b"HTTP/1.1")
    assert err.value.code == wire.BAD_PROTOCOL


def test_request_header_rejects_bad_id_and_extra_keys() -> None:
    with pytest.raises(ValueError):
        RequestHeader(id="not-a-uuid", command="ping")
    with pytest.raises(ValueError):
        RequestHeader.model_validate({"id": str(uuid.uuid4()), "command": "ping", "x": 1})


def test_request_id_is_canonical_uuid_text_in_either_case() -> None:
    rid = str(uuid.uuid4())
    assert RequestHeader(id=rid, command="ping").id == rid
    assert RequestHeader(id=rid.upper(), command="ping").id == rid.upper()
    for other in (rid.replace("-", ""), "{" + rid + "}", "urn:uuid:" + rid, rid + "\n",
                  " " + rid):
        with pytest.raises(ValueError, match="id"):
            RequestHeader(id=other, command="ping")
        with pytest.raises(ValueError, match="id"):
            wire.encode_request("ping", request_id=other)


def test_event_round_trip() -> None:
    frames = wire.encode_event("qacits.estimate.", {"tt_lod": [0.1, -0.2]}, seq=3,
                               array=np.ones(3, np.float64))
    raw = [bytes(memoryview(f).cast("B")) if isinstance(f, np.ndarray) else f for f in frames]
    header, arr = wire.decode_event(raw)
    assert raw[0] == b"qacits.estimate." and header.seq == 3
    assert header.data == {"tt_lod": [0.1, -0.2]} and arr is not None and arr.sum() == 3


# ------------------------------------------------------------------------------ server/client


class Harness:
    """A RequestServer on inproc:// with a few handlers, and helpers to talk to it."""

    def __init__(self, ctx: zmq.asyncio.Context, endpoint: str, **kwargs: Any) -> None:
        self.ctx = ctx
        self.endpoint = endpoint
        self.release = asyncio.Event()
        self.calls: list[str] = []
        self.ended: list[str] = []
        handlers = {
            "echo": self.echo,
            "slow": Command(self.slow, eta_s=lambda r: 0.0),
            "cancel_slow": self.cancel_slow,
            "sleepy": Command(self.sleepy, eta_s=lambda r: 0.5),
            "fail": self.fail,
            "bad_arg": self.bad_arg,
            "crash": self.crash,
        }
        self.server = RequestServer.bind(ctx, endpoint, handlers, name="test", **kwargs)
        self.task = asyncio.create_task(self.server.serve())

    async def echo(self, req: ServerRequest) -> Any:
        self.calls.append(req.id)
        if req.array is not None:
            return Result({"sum": float(req.array.sum())}, req.array * 2)
        return {"args": req.args}

    async def slow(self, req: ServerRequest) -> Any:
        self.calls.append(req.id)
        try:
            await self.release.wait()
        finally:
            self.ended.append(req.id)
        return {"done": True}

    async def cancel_slow(self, req: ServerRequest) -> Any:
        # no await: it runs whole in the server's receive callback, like the simulator's abort
        server = self.server
        return {"cancelled": [r for r in server.in_progress("slow") if server.cancel(r)]}

    async def sleepy(self, req: ServerRequest) -> Any:
        await asyncio.sleep(0)   # suspends once: the handler gets a task and an ack goes first
        return {"slept": True}

    async def fail(self, req: ServerRequest) -> Any:
        raise CommandError("busy", "try later")

    async def bad_arg(self, req: ServerRequest) -> Any:
        raise ValueError("itime_s must be > 0")

    async def crash(self, req: ServerRequest) -> Any:
        raise RuntimeError("boom")

    def raw(self) -> zmq.asyncio.Socket:
        sock = self.ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(self.endpoint)
        return sock

    async def close(self) -> None:
        self.task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await self.task
        await self.server.close()


@pytest.fixture
async def ctx() -> AsyncIterator[zmq.asyncio.Context]:
    context = zmq.asyncio.Context()
    yield context
    context.destroy(linger=0)


@pytest.fixture
async def harness(ctx: zmq.asyncio.Context) -> AsyncIterator[Harness]:
    h = Harness(ctx, f"inproc://wire-{uuid.uuid4()}", memory_size=4,
                max_message_bytes=1 << 20, max_header_bytes=4096)
    yield h
    await h.close()


async def recv(sock: zmq.asyncio.Socket) -> tuple[Any, np.ndarray | None]:
    frames = await asyncio.wait_for(sock.recv_multipart(copy=False), EVENT_TIMEOUT_S)
    return wire.decode_server_message(frames)


async def recv_reply(sock: zmq.asyncio.Socket) -> Any:
    """The next final reply, skipping acks."""
    while (msg := (await recv(sock))[0]).kind != "reply":
        pass
    return msg


async def test_ack_then_reply_and_zero_copy_array(harness: Harness, ctx: zmq.asyncio.Context
                                                  ) -> None:
    client = RequestClient(harness.endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S)
    arr = np.arange(16, dtype=np.float32).reshape(4, 4)
    reply = await client.request("echo", array=arr)
    assert reply.result == {"sum": float(arr.sum())}
    assert reply.array is not None and not reply.array.flags.owndata
    np.testing.assert_array_equal(reply.array, arr * 2)
    raw = harness.raw()
    rid, frames = wire.encode_request("sleepy", {"x": 1})
    await raw.send_multipart(frames)
    ack, _ = await recv(raw)
    final, _ = await recv(raw)
    assert (ack.kind, ack.id, ack.eta_s) == ("ack", rid, 0.5)
    assert (final.kind, final.ok, final.result) == ("reply", True, {"slept": True})
    # a handler that finishes without suspending: its final reply doubles as the ack
    rid, frames = wire.encode_request("echo", {"x": 1})
    await raw.send_multipart(frames)
    final, _ = await recv(raw)
    assert (final.kind, final.id, final.result) == ("reply", rid, {"args": {"x": 1}})
    client.close()
    raw.close()


async def test_repeated_finished_id_is_answered_from_memory(harness: Harness) -> None:
    raw = harness.raw()
    rid, frames = wire.encode_request("echo", {"n": 1})
    await raw.send_multipart(frames)
    first = await recv_reply(raw)
    await raw.send_multipart(frames)
    again, _ = await recv(raw)
    assert again.kind == "reply" and again.result == first.result
    assert harness.calls == [rid]
    raw.close()


async def test_repeated_in_progress_id_gets_the_reply_when_work_ends(harness: Harness) -> None:
    a, b = harness.raw(), harness.raw()
    rid, frames = wire.encode_request("slow")
    await a.send_multipart(frames)
    assert (await recv(a))[0].kind == "ack"
    await b.send_multipart(frames)   # e.g. a rebuilt socket re-sending the same id
    assert (await recv(b))[0].kind == "ack"
    harness.release.set()
    ra, _ = await recv(a)
    rb, _ = await recv(b)
    assert ra.ok and rb.ok and ra.result == rb.result == {"done": True}
    assert harness.calls == [rid] and harness.server.runs["slow"] == 1
    a.close()
    b.close()


async def test_same_id_other_command_is_refused(harness: Harness) -> None:
    raw = harness.raw()
    rid, frames = wire.encode_request("echo")
    await raw.send_multipart(frames)
    await recv_reply(raw)
    _, frames2 = wire.encode_request("fail", request_id=rid)
    await raw.send_multipart(frames2)
    reply, _ = await recv(raw)
    assert not reply.ok and reply.error.code == wire.ID_CONFLICT
    raw.close()


async def test_memory_is_bounded(harness: Harness, ctx: zmq.asyncio.Context) -> None:
    client = RequestClient(harness.endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S)
    first = await client.request("echo")
    for _ in range(6):
        await client.request("echo")
    assert len(harness.server._memory) <= 4
    again = await client.request("echo", request_id=first.id)   # forgotten: runs again
    assert again.result == first.result and harness.calls.count(first.id) == 2
    client.close()


@pytest.mark.parametrize(
    ("frames", "code"),
    [
        ([b"QACITS/1"], wire.BAD_MESSAGE),
        ([b"QACITS/1", b"{not json"], wire.BAD_MESSAGE),
        ([b"QACITS/1", b'{"id": "x", "command": "echo"}'], wire.BAD_MESSAGE),
        ([b"NOPE/1", b"{}"], wire.BAD_PROTOCOL),
        ([b"QACITS/1", b"{}", b"", b""], wire.BAD_MESSAGE),
    ],
)
async def test_malformed_messages_get_error_replies(harness: Harness, frames: list[bytes],
                                                    code: str) -> None:
    raw = harness.raw()
    await raw.send_multipart(frames)
    reply, _ = await recv(raw)
    assert reply.kind == "reply" and not reply.ok and reply.error.code == code
    raw.close()
    assert not harness.task.done()


async def test_wrong_version_reply_names_both_versions_and_keeps_id(harness: Harness) -> None:
    raw = harness.raw()
    rid, frames = wire.encode_request("echo")
    await raw.send_multipart([b"QACITS/99", frames[1]])
    reply, _ = await recv(raw)
    assert reply.id == rid and reply.error.code == wire.VERSION_MISMATCH
    assert "99" in reply.error.message and f"version {wire.PROTOCOL_VERSION}" in reply.error.message
    raw.close()


async def test_payload_not_matching_header_is_refused(harness: Harness) -> None:
    raw = harness.raw()
    rid = str(uuid.uuid4())
    header = {"id": rid, "command": "echo", "array": {"dtype": "<f4", "shape": [4]}}
    await raw.send_multipart([b"QACITS/1", json.dumps(header).encode(), b"\x00" * 3])
    reply, _ = await recv(raw)
    assert reply.id == rid and reply.error.code == wire.BAD_MESSAGE
    raw.close()


async def test_oversized_header_and_message_are_refused(harness: Harness) -> None:
    raw = harness.raw()
    rid, frames = wire.encode_request("echo", {"blob": "x" * 8000})   # header > 4096
    await raw.send_multipart(frames)
    reply, _ = await recv(raw)
    assert reply.error.code == wire.TOO_LARGE and reply.id == rid   # its id is still found
    big = np.zeros(300_000, np.float32)                              # 1.2 MB > 1 MiB total
    _, frames = wire.encode_request("echo", array=big)
    await raw.send_multipart([*frames[:2], big[:150000], big[150000:]])
    reply, _ = await recv(raw)
    assert reply.error.code == wire.TOO_LARGE
    _rid, frames = wire.encode_request("echo")
    await raw.send_multipart(frames)
    assert (await recv_reply(raw)).ok   # still serving
    raw.close()


@pytest.mark.parametrize(
    ("command", "code"),
    [("nosuch", wire.UNKNOWN_COMMAND), ("fail", "busy"), ("bad_arg", wire.INVALID_ARGUMENT),
     ("crash", wire.INTERNAL)],
)
async def test_errors_become_remote_errors(harness: Harness, ctx: zmq.asyncio.Context,
                                           command: str, code: str) -> None:
    client = RequestClient(harness.endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S)
    with pytest.raises(RemoteError) as err:
        await client.request(command)
    assert err.value.code == code and command in str(err.value) and "cli" in str(err.value)
    assert (await client.request("ping")).result["server"] == "test"
    client.close()


async def test_cancel_running_request_replies_aborted(harness: Harness,
                                                      ctx: zmq.asyncio.Context) -> None:
    client = RequestClient(harness.endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S)
    task = asyncio.create_task(client.request("slow"))
    await until(lambda: harness.server.in_progress("slow"))
    assert harness.server.cancel(harness.server.in_progress("slow")[0])
    with pytest.raises(RemoteError) as err:
        await asyncio.wait_for(task, EVENT_TIMEOUT_S)
    assert err.value.code == wire.ABORTED
    client.close()


async def test_a_cancel_that_comes_before_the_handler_s_task_has_run_still_reaches_it(
        harness: Harness) -> None:
    # both requests in one batch: the cancel's handler runs before the slow one's task has
    # taken its first step (the simulator's abort after a freeze); the slow handler must
    # still end (its finally) and answer `aborted`, not hang for ever
    sock = harness.raw()
    slow_id, slow = wire.encode_request("slow")
    cancel_id, cancel = wire.encode_request("cancel_slow")
    await sock.send_multipart(slow)
    await sock.send_multipart(cancel)
    replies = {}
    while len(replies) < 2:
        msg = await recv_reply(sock)
        replies[msg.id] = msg
    assert replies[cancel_id].ok and replies[cancel_id].result["cancelled"] == [slow_id]
    assert not replies[slow_id].ok and replies[slow_id].error.code == wire.ABORTED
    assert harness.ended == [slow_id]
    sock.close()


async def test_timeout_names_driver_endpoint_command_and_rebuilds(ctx: zmq.asyncio.Context
                                                                  ) -> None:
    client = RequestClient("tcp://127.0.0.1:9", name="camera", context=ctx, timeout_s=0.05,
                           retries=2)
    with pytest.raises(InstrumentTimeout) as err:
        await client.request("status")
    msg = str(err.value)
    assert "camera" in msg and "tcp://127.0.0.1:9" in msg and "'status'" in msg
    assert "no acknowledgement" in msg and err.value.attempts == 3 and not err.value.acked
    assert client.rebuilds == 3
    client.close()


async def test_lost_reply_is_recovered_by_resend_with_same_id(harness: Harness,
                                                              ctx: zmq.asyncio.Context) -> None:
    harness.server.drop_replies["echo"] = 1
    # the first reply is lost for sure: its attempt times out whatever the load; retries are
    # plenty, so a slow machine needs more attempts, never fails
    client = RequestClient(harness.endpoint, name="cli", context=ctx, timeout_s=0.2, retries=20)
    reply = await client.request("echo", {"k": 5})
    assert reply.attempts >= 2 and reply.result == {"args": {"k": 5}}
    assert harness.calls == [reply.id]        # ran once; the re-send was answered from memory
    client.close()


async def test_acked_but_slow_reports_acked(harness: Harness, ctx: zmq.asyncio.Context) -> None:
    # the ack must arrive within timeout_s: 1 s is generous for an inproc ack (the reply never
    # comes, so the test takes 2 x 1 s)
    client = RequestClient(harness.endpoint, name="cli", context=ctx, timeout_s=1.0, retries=1)
    with pytest.raises(InstrumentTimeout) as err:
        await client.request("slow")
    assert err.value.acked and "acknowledged" in str(err.value)
    assert harness.server.runs["slow"] == 1   # the re-send joined the running request
    harness.release.set()
    client.close()


async def test_rebuild_keeps_other_calls_in_flight(harness: Harness,
                                                   ctx: zmq.asyncio.Context) -> None:
    client = RequestClient(harness.endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S)
    slow = asyncio.create_task(client.request("slow", timeout_s=EVENT_TIMEOUT_S))
    await until(lambda: harness.server.in_progress("slow"))
    harness.server.drop_replies["echo"] = 1
    with pytest.raises(InstrumentTimeout):   # its reply is lost: it times out whatever the load
        await client.request("echo", timeout_s=0.1, retries=0)   # rebuilds the socket
    assert client.rebuilds == 1
    harness.release.set()
    reply = await asyncio.wait_for(slow, EVENT_TIMEOUT_S)   # re-sent on the new socket
    assert reply.result == {"done": True} and harness.server.runs["slow"] == 1
    client.close()


async def test_memory_byte_budget_bounds_stored_payloads(ctx: zmq.asyncio.Context) -> None:
    h = Harness(ctx, f"inproc://wire-{uuid.uuid4()}", memory_bytes=10_000)
    client = RequestClient(h.endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S)
    for _ in range(5):
        await client.request("echo", array=np.zeros(1000, np.float32))   # 4 kB stored each
    assert h.server._stored_bytes <= 10_000 and len(h.server._memory) == 2
    await client.request("ping")                  # immediate: answered, not remembered
    assert len(h.server._memory) == 2
    client.close()
    await h.close()


# ------------------------------------------------------------------------------ hot paths


def test_new_request_id_is_a_canonical_random_uuid4() -> None:
    ids = {wire.new_request_id() for _ in range(1000)}
    assert len(ids) == 1000
    for rid in list(ids)[:50]:
        parsed = uuid.UUID(rid)
        assert parsed.version == 4 and parsed.variant == uuid.RFC_4122 and str(parsed) == rid


@pytest.mark.parametrize(
    ("command", "args", "array", "token"),
    [
        ("expose", None, None, None),
        ("configure", {"itime_s": float("nan"), "b": [1, None], "t": (1, 2)}, None, "tok"),
        ("put", {"a": 1}, np.ones((2, 2), ">i4"), None),
        ("put", {}, np.ones(3), "t"),
    ],
)
def test_fast_request_encoding_matches_the_model(command: str, args: dict[str, Any] | None,
                                                 array: np.ndarray | None,
                                                 token: str | None) -> None:
    rid = str(uuid.uuid4())
    _, fast = wire.encode_request(command, args, request_id=rid, array=array, token=token)
    model = wire.encode(RequestHeader(id=rid, command=command, args=dict(args or {}),
                                      token=token), array)
    assert fast[:2] == model[:2]
    assert RequestHeader.model_validate_json(fast[1]).id == rid


@pytest.mark.parametrize("bad", [{"command": "Bad"}, {"command": "ok\n"},
                                 {"command": "ok", "request_id": "nope"},
                                 {"command": "ok", "token": "x" * 300}])
def test_invalid_requests_still_fail_validation(bad: dict[str, Any]) -> None:
    command = bad.pop("command")
    with pytest.raises(ValidationError):
        wire.encode_request(command, **bad)


@pytest.mark.parametrize(
    ("result", "array"),
    [
        ({"a": None, "n": float("nan"), "i": float("inf"), "t": (1, 2)}, None),
        (None, None),
        ({"x": [1]}, np.ones((2, 3), ">i4")),
        ("s", np.zeros(0, np.float32)),
    ],
)
def test_fast_reply_and_ack_encoding_match_the_model(result: Any,
                                                     array: np.ndarray | None) -> None:
    fast = wire.encode_reply("id1", result, array)
    model = wire.encode(wire.ReplyHeader.model_construct(id="id1", ok=True, result=result), array)
    assert fast[:2] == model[:2]
    for eta in (None, 2.5):
        assert wire.encode_ack("id1", "expose", eta) == wire.encode(
            wire.AckHeader.model_construct(id="id1", command="expose", eta_s=eta))


async def test_requests_queued_before_serve_and_bursts_are_all_answered(
        ctx: zmq.asyncio.Context) -> None:
    # ZMQ_FD is edge-triggered: messages already queued raise no new edge, and a burst longer
    # than one reader pass must be picked up on later passes
    endpoint = f"inproc://wire-{uuid.uuid4()}"

    async def echo(req: ServerRequest) -> Any:
        return req.args

    server = RequestServer.bind(ctx, endpoint, {"echo": echo}, name="test")
    raw = ctx.socket(zmq.DEALER)
    raw.setsockopt(zmq.LINGER, 0)
    raw.connect(endpoint)
    n = 3 * zmq_server._BATCH + 5
    sent = []
    for i in range(n):
        rid, frames = wire.encode_request("echo", {"i": i})
        sent.append(rid)
        await raw.send_multipart(frames)
    # queued at the server before it watches its FD: no edge will announce them
    await until(lambda: server.socket.getsockopt(zmq.EVENTS) & zmq.POLLIN)
    task = asyncio.create_task(server.serve())
    got = [await recv_reply(raw) for _ in range(n)]
    assert [g.id for g in got] == sent and [g.result["i"] for g in got] == list(range(n))
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    await server.close()
    raw.close()


async def test_first_step_runs_inline_and_suspending_handlers_get_a_task(
        ctx: zmq.asyncio.Context) -> None:
    import contextvars

    var: contextvars.ContextVar[str] = contextvars.ContextVar("var", default="unset")
    seen: list[Any] = []

    async def quick(req: ServerRequest) -> Any:
        seen.append(("quick", var.get(), asyncio.current_task()))
        var.set("changed by quick")   # must not leak into the next request
        return {"ok": 1}

    async def suspends(req: ServerRequest) -> Any:
        seen.append(("before", var.get()))
        var.set("mine")
        await asyncio.sleep(0)
        seen.append(("after", var.get(), asyncio.current_task() is not None))
        return {"ok": 2}

    async def status(req: ServerRequest) -> Any:
        await asyncio.sleep(0)   # an immediate command that suspends: no ack, still answered
        return {"ok": 3}

    endpoint = f"inproc://wire-{uuid.uuid4()}"
    server = RequestServer.bind(ctx, endpoint, {
        "quick": quick, "suspends": suspends, "status": Command(status, immediate=True)},
        name="test")
    task = asyncio.create_task(server.serve())
    raw = ctx.socket(zmq.DEALER)
    raw.setsockopt(zmq.LINGER, 0)
    raw.connect(endpoint)
    for command, kinds, result in [("quick", ["reply"], {"ok": 1}),
                                   ("suspends", ["ack", "reply"], {"ok": 2}),
                                   ("status", ["reply"], {"ok": 3}),
                                   ("quick", ["reply"], {"ok": 1})]:
        rid, frames = wire.encode_request(command)
        await raw.send_multipart(frames)
        msgs = [(await recv(raw))[0] for _ in kinds]
        assert [m.kind for m in msgs] == kinds and all(m.id == rid for m in msgs)
        assert msgs[-1].result == result
    assert seen[0] == ("quick", "unset", None)
    assert seen[1] == ("before", "unset") and seen[2] == ("after", "mine", True)
    assert seen[3] == ("quick", "unset", None)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    await server.close()
    raw.close()


async def test_send_at_the_high_water_mark_times_out(ctx: zmq.asyncio.Context) -> None:
    # nobody reads the peer: the DEALER's queue fills, and the send is bounded by the timeout
    endpoint = f"inproc://wire-{uuid.uuid4()}"
    sink = ctx.socket(zmq.ROUTER)
    sink.setsockopt(zmq.RCVHWM, 1)
    sink.bind(endpoint)
    client = RequestClient(endpoint, name="cli", context=ctx, timeout_s=0.1, retries=0, hwm=1)
    calls = [asyncio.create_task(client.request("echo", {"i": i})) for i in range(8)]
    results = await asyncio.gather(*calls, return_exceptions=True)
    assert all(isinstance(r, InstrumentTimeout) for r in results)
    assert all(not r.acked for r in results if isinstance(r, InstrumentTimeout))
    client.close()
    sink.close(0)


async def test_senders_waiting_at_the_high_water_mark_go_out_when_room_appears(
        ctx: zmq.asyncio.Context) -> None:
    endpoint = f"inproc://wire-{uuid.uuid4()}"
    sink = ctx.socket(zmq.ROUTER)
    sink.setsockopt(zmq.RCVHWM, 1)
    sink.bind(endpoint)
    client = RequestClient(endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S,
                           retries=0, hwm=1)
    calls = [asyncio.create_task(client.request("echo", {"i": i})) for i in range(8)]
    await until(lambda: client._writable)   # the queue is full: senders wait for room
    assert not any(c.done() for c in calls)

    async def answer() -> None:   # now the peer reads and answers each request
        for _ in range(8):
            envelope, _tag, raw = await sink.recv_multipart()
            req = RequestHeader.model_validate_json(raw)
            await sink.send_multipart([envelope, *wire.encode_reply(req.id, req.args)])

    await asyncio.wait_for(answer(), EVENT_TIMEOUT_S)
    replies = await asyncio.wait_for(asyncio.gather(*calls), EVENT_TIMEOUT_S)
    assert sorted(r.result["i"] for r in replies) == list(range(8))
    client.close()
    sink.close(0)


# ------------------------------------------------------------------------------ hardening


RID = "8c1e7a52-1b3f-4c55-9b0e-1d2f3a4b5c6d"


def _deep(depth: int) -> str:
    return "[" * depth + "]" * depth


def test_guess_id_survives_deep_nesting_and_garbage() -> None:
    # json.loads raised RecursionError here: the server then sent no reply at all
    deep = f'{{"id": "{RID}", "command": "echo", "args": {{"a": {_deep(1000)}}}}}'.encode()
    assert wire.guess_id(deep) == RID                   # found by the flat scan
    assert wire.guess_id(_deep(100_000).encode()) is None
    late = f'{{"pad": "{"x" * wire.GUESS_ID_BYTES}", "id": "{RID}"}}'.encode()
    assert wire.guess_id(late) is None                  # only the head is looked at
    assert wire.guess_id(f'{{"id": "{RID}", "pad": "{"x" * 10**6}"'.encode()) == RID
    assert wire.guess_id(b'{"a": {"id": "nested"}, "id": "top"}') == "top"
    assert wire.guess_id(b'{"args": {"id": "nested"') is None      # never a nested id
    assert wire.guess_id(b'{"id": "' + b"x" * 100 + b'"') is None  # longer than an id
    for junk in (b"", b"{not json", b'"' * 20_000, b"\xff\xfe", b'{"id": 5}', b"[1, 2]"):
        assert wire.guess_id(junk) is None


def test_json_depth_limit_of_the_header_parser() -> None:
    ok = f'{{"id": "{RID}", "command": "echo", "args": {{"a": {_deep(150)}}}}}'
    assert RequestHeader.model_validate_json(ok).command == "echo"
    limit = _deep(wire.JSON_DEPTH_LIMIT)
    too_deep = f'{{"id": "{RID}", "command": "echo", "args": {{"a": {limit}}}}}'
    with pytest.raises(ValidationError, match="recursion limit"):
        RequestHeader.model_validate_json(too_deep)


def test_client_decoder_bounds_header_size_and_depth() -> None:
    big = wire.encode_reply(RID, {"blob": "x" * 5000})
    with pytest.raises(ProtocolError) as err:
        wire.decode_server_message(big, max_header_bytes=4096)
    assert err.value.code == wire.TOO_LARGE and "4096" in err.value.message
    deep = [wire.TAG, f'{{"kind": "reply", "ok": true, "result": {_deep(1000)}}}'.encode()]
    with pytest.raises(ProtocolError) as err:
        wire.decode_server_message(deep)
    assert err.value.code == wire.BAD_MESSAGE


async def test_deeply_nested_headers_get_error_replies(harness: Harness) -> None:
    raw = harness.raw()
    for header, rid in [
        (f'{{"id": "{RID}", "command": "echo", "args": {{"a": {_deep(1000)}}}}}', RID),
        (_deep(1000), None),
        ('{"a":' * 600 + "1" + "}" * 600, None),
    ]:
        await raw.send_multipart([b"QACITS/1", header.encode()])
        reply, _ = await recv(raw)
        assert reply.kind == "reply" and reply.id == rid
        assert reply.error.code == wire.BAD_MESSAGE and "recursion" in reply.error.message
        assert reply.boot_id == harness.server.boot_id
    _rid, frames = wire.encode_request("echo")
    await raw.send_multipart(frames)
    assert (await recv_reply(raw)).ok   # still serving
    raw.close()


async def test_a_dispatch_bug_still_gets_a_reply(harness: Harness,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: Any) -> None:
        raise RecursionError("a bug in the server")

    monkeypatch.setattr(harness.server, "_accept", broken)
    raw = harness.raw()
    _rid, frames = wire.encode_request("echo")
    await raw.send_multipart(frames)
    reply, _ = await recv(raw)
    assert not reply.ok and reply.error.code == wire.INTERNAL
    assert "RecursionError" in reply.error.message and not harness.task.done()
    raw.close()


async def test_boot_id_in_every_ack_and_reply(harness: Harness,
                                              ctx: zmq.asyncio.Context) -> None:
    boot = harness.server.boot_id
    assert uuid.UUID(boot).version == 4
    raw = harness.raw()
    _rid, frames = wire.encode_request("sleepy")
    await raw.send_multipart(frames)
    ack, _ = await recv(raw)
    final, _ = await recv(raw)
    await raw.send_multipart(frames)            # answered from memory: the stored reply
    again, _ = await recv(raw)
    for frames_in in ([b"QACITS/1", b"{not json"], wire.encode_request("nosuch")[1],
                      wire.encode_request("fail")[1], wire.encode_request("echo")[1]):
        await raw.send_multipart(frames_in)
        msg, _ = await recv(raw)
        assert msg.boot_id == boot, msg
    assert [m.kind for m in (ack, final, again)] == ["ack", "reply", "reply"]
    assert ack.boot_id == final.boot_id == again.boot_id == boot
    client = RequestClient(harness.endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S)
    pong = await client.request("ping")
    assert pong.boot_id == boot and pong.result["boot_id"] == boot
    with pytest.raises(RemoteError) as err:
        await client.request("fail")
    assert err.value.boot_id == boot
    client.close()
    raw.close()


async def test_two_servers_draw_different_boot_ids_unless_given_one(
        ctx: zmq.asyncio.Context) -> None:
    a = RequestServer.bind(ctx, f"inproc://wire-{uuid.uuid4()}", {}, name="a")
    b = RequestServer.bind(ctx, f"inproc://wire-{uuid.uuid4()}", {}, name="b")
    c = RequestServer.bind(ctx, f"inproc://wire-{uuid.uuid4()}", {}, name="c", boot_id=RID)
    assert a.boot_id != b.boot_id and c.boot_id == RID
    for server in (a, b, c):
        await server.close()


async def test_same_id_with_other_arguments_is_an_id_conflict(harness: Harness) -> None:
    raw = harness.raw()
    rid, frames = wire.encode_request("echo", {"n": 1, "m": [1, 2]})
    await raw.send_multipart(frames)
    first = await recv_reply(raw)
    # the same arguments in another key order: the same request, answered from memory
    _, same = wire.encode_request("echo", {"m": [1, 2], "n": 1}, request_id=rid)
    await raw.send_multipart(same)
    again, _ = await recv(raw)
    assert again.ok and again.result == first.result
    for other in ({"n": 2, "m": [1, 2]}, {"n": True, "m": [1, 2]}, {"n": 1.0, "m": [1, 2]},
                  {"n": 1}, {}):
        _, frames2 = wire.encode_request("echo", other, request_id=rid)
        await raw.send_multipart(frames2)
        reply, _ = await recv(raw)
        assert not reply.ok and reply.error.code == wire.ID_CONFLICT, other
        assert "other arguments" in reply.error.message
    assert harness.calls == [rid]
    raw.close()


async def test_ids_of_immediate_commands_are_remembered(harness: Harness) -> None:
    raw = harness.raw()
    rid, frames = wire.encode_request("ping")
    for _ in range(2):   # repeated as it was: an immediate command simply runs again
        await raw.send_multipart(frames)
        assert (await recv(raw))[0].ok
    for command, args in (("echo", None), ("ping", {"x": 1})):
        _, frames2 = wire.encode_request(command, args, request_id=rid)
        await raw.send_multipart(frames2)
        reply, _ = await recv(raw)
        assert not reply.ok and reply.error.code == wire.ID_CONFLICT, command
    assert harness.calls == []   # echo never ran under the ping's id
    raw.close()


async def test_id_memory_is_bounded_and_outlives_forgotten_replies(
        ctx: zmq.asyncio.Context) -> None:
    h = Harness(ctx, f"inproc://wire-{uuid.uuid4()}", memory_size=2, id_memory_size=8)
    client = RequestClient(h.endpoint, name="cli", context=ctx, timeout_s=EVENT_TIMEOUT_S)
    first = await client.request("echo", {"n": 1})
    for _ in range(3):
        await client.request("echo", {"n": 0})
    assert first.id not in h.server._memory        # its reply is forgotten …
    with pytest.raises(RemoteError) as err:        # … its arguments are not
        await client.request("echo", {"n": 2}, request_id=first.id)
    assert err.value.code == wire.ID_CONFLICT
    for _ in range(20):
        await client.request("ping")
    assert len(h.server._seen) <= 8 and len(h.server._memory) <= 2
    client.close()
    await h.close()


def test_request_digest_is_canonical_and_type_exact() -> None:
    d = wire.request_digest
    assert d("a", {"x": 1, "y": [1, {"b": 2, "a": 1}]}) == d("a", {"y": [1, {"a": 1, "b": 2}],
                                                                 "x": 1})
    assert len({d("a", {"x": 1}), d("a", {"x": 1.0}), d("a", {"x": True}), d("b", {"x": 1}),
                d("a", {}), d("b", {})}) == 6
    assert d("a", {"x": float("nan")}) == d("a", {"x": float("nan")})
