"""Fuzzing the daemon's command handler: a real DaemonServer over an Engine on mock instruments.

The server is bound on inproc:// (real ZeroMQ, one process) and fed raw request headers by a
DEALER: every command and unknown ones, arguments of any JSON shape written as text (NaN and
Infinity literals, 1e400, huge integers, booleans and strings for numbers, deep nesting, huge
strings), dotted parameter keys valid and not, and a few client tokens that fight over the
control lock.  The mock camera sends zeros, so a sequence that starts faults in its
calibration, a few frames later: pause, stop, abort and resume meet sequences in flight.

Properties, for every request: exactly one final reply that a client can read, never
`internal` (a handler crashed), a stable error code; a value of the wrong type (a boolean for
a number above all) is never accepted; a refused `set` changes no parameter; every state
change of the engine is a transition of core/states.py's table; `status` answers after each
batch, and memory stays bounded.  The bugs it found in the server and the settings are
regression tests at the end.
"""

from __future__ import annotations

import asyncio
import gc
import json
import math
import random
import tracemalloc
import uuid
from collections import Counter, deque
from collections.abc import Iterator
from typing import Any

import pydantic_core
import pytest
import zmq
import zmq.asyncio
from hypothesis import given, settings
from hypothesis import strategies as st

from instruments import wire
from instruments.mock import MockCamera, MockTelescope
from qacitsd.core.states import PREVIOUS, TRANSITIONS, State, Trigger
from qacitsd.runtime.model_file import load_model
from qacitsd.sequence import Engine
from qacitsd.server import DaemonServer
from qacitsd.settings import SequenceParams, Settings, flatten, with_overrides
from tests.unit.test_fuzz_wire import (
    DEEP_TEXT,
    FUZZ,
    HUGE_STRING_TEXT,
    OBJECT_TEXT,
    SCALAR_TEXT,
    VALUE_TEXT,
    WIRE_CODES,
    Peer,
    deep_text,
    request_header_text,
    weighted,
)

pytestmark = pytest.mark.timeout(300)

TRIED: Counter[str] = Counter()   # requests sent, per command
ANSWERS: Counter[str] = Counter()   # their replies: ok, or the error code

COMMANDS = ["ping", "status", "get", "set", "start", "calibrate", "calibrate_matrix", "pause",
            "resume", "stop", "abort", "offset", "return", "unlock"]
PARAMS_COMMANDS = {"set", "start", "calibrate", "calibrate_matrix"}
NO_ARGS = {"ping", "status", "pause", "resume", "stop", "return"}
# error codes the daemon answers with (the wire's, the lock's and the engine's); `internal`
# means a handler crashed, and is never among them
CODES = WIRE_CODES | {"locked", "forbidden", "illegal_transition", "no_calibration",
                      "offset_refused", "instrument", "aborted", "busy", "no_sequence",
                      "star_away"}
DEFAULTS = flatten(SequenceParams())
PARAM_KEYS = sorted(DEFAULTS)
ALICE, BOB = "alice@lab/0001", "bob@lab/0002"


# --------------------------------------------------------------------------------------------
# The harness


class Daemon:
    """An Engine on mock instruments and its DaemonServer on inproc://, in one event loop."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.ctx = zmq.asyncio.Context()
        base = Settings()
        # small frames: a sequence started by the fuzzer costs milliseconds, not a second
        settings_ = base.model_copy(update={"sequence": with_overrides(base.sequence, {
            "calibration.psf_subarray": 128, "optimization.subarray": 128,
            "science.subarray": 128})})
        self.camera, self.telescope = MockCamera(), MockTelescope()
        # exposures take real (short) time, so commands arrive while a sequence runs
        self.camera.set_delay("expose", 0.002)
        self.engine = Engine(camera=self.camera, telescope=self.telescope, settings=settings_,
                             model=load_model(settings_.model_path), version="fuzz")
        tag = uuid.uuid4().hex
        self.server = DaemonServer(self.engine, command_endpoint=f"inproc://qacitsd-{tag}",
                                   telemetry_endpoint=f"inproc://qacitsd-telemetry-{tag}",
                                   context=self.ctx)
        self.engine.subscribers.append(self.server)
        self.transitions: Counter[tuple[str, str, str]] = Counter()
        self.changes = 0                      # state changes so far
        self.recent: deque[tuple[int, str]] = deque(maxlen=256)   # (change number, state)
        self.illegal: list[dict[str, Any]] = []
        self.engine.state_listeners.append(self._on_state)
        self.server.bind()
        self.peer = Peer(self.ctx, self.server.bound_command)
        self.serving = self.loop.create_task(self.server.serve())

    def _on_state(self, state: State, data: Any) -> None:
        before, trigger = State(data["previous"]), Trigger(data["trigger"])
        target = TRANSITIONS.get((before, trigger))
        legal = target is not None and (target is state or (
            target is PREVIOUS and state in (State.CALIBRATING, State.OPTIMIZING,
                                             State.SCIENCE)))
        if not legal:
            self.illegal.append(dict(data))
        self.transitions[(before.value, trigger.value, state.value)] += 1
        self.changes += 1
        self.recent.append((self.changes, state.value))

    def run(self, coro: Any) -> Any:
        return self.loop.run_until_complete(coro)

    async def request(self, command: str, args: dict[str, Any] | None = None,
                      token: str | None = ALICE) -> wire.ReplyHeader:
        """A well-formed request (the client's encoding)."""
        _, frames = wire.encode_request(command, args, token=token)
        return await self.exchange(frames)

    async def exchange(self, frames: list[bytes]) -> wire.ReplyHeader:
        """Exactly one final reply a client can read (an ack may come first), never internal."""
        reply, acks = await self.peer.exchange(frames)
        assert acks <= 1
        assert self.server.requests is not None
        assert reply.boot_id == self.server.requests.boot_id
        if not reply.ok:
            assert reply.error is not None and reply.error.code in CODES, reply.error
        return reply

    async def check_status(self) -> dict[str, Any]:
        """`status` answers, and agrees with the engine; every transition so far was legal."""
        state, since = self.engine.state.value, self.changes
        reply = await self.request("status", token=None)
        assert reply.ok and isinstance(reply.result, dict), reply
        # the sequence task may move on while the reply travels: the state it reports is the
        # one before, or one the engine passed through since
        passed = {state} | {s for n, s in self.recent if n > since}
        assert reply.result["state"] in passed, (reply.result["state"], passed)
        assert not self.illegal, self.illegal
        return reply.result

    def close(self) -> None:
        async def down() -> None:
            await self.engine.close()
            self.serving.cancel()
            await asyncio.gather(self.serving, return_exceptions=True)
            await self.server.close()

        self.run(down())
        self.peer.close()
        self.ctx.destroy(linger=0)
        self.loop.close()


@pytest.fixture(scope="module")
def daemon() -> Iterator[Daemon]:
    d = Daemon()
    yield d
    d.close()


@pytest.fixture
def fresh() -> Iterator[Daemon]:
    """A daemon of its own: idle, lock free (for cases whose answer depends on the state)."""
    d = Daemon()
    yield d
    d.close()


# --------------------------------------------------------------------------------------------
# Requests as text
#
# Hypothesis draws the hostile pieces (numbers, strings, deep and huge values, broken JSON)
# and a seed; a seeded builder composes a dozen requests from them with set odds.  Drawing
# every request field by field costs ms per request, and hypothesis, which seeks novel
# choices, would not keep the odds: most requests would be refused before any handler ran.


HOSTILE = [
    "true", "false", "null", '"1"', '"0.5"', '""', "1.0", "2.0", "512.0", "[]", "{}", "[true, 0]",
    "[0, false]", '["1", 0]', "[NaN, 0]", "[0, Infinity]", "[1e400, 0]", "[1, 2, 3]", "[1]",
    "[[1, 2]]", '{"a": 1}', "NaN", "Infinity", "-Infinity", "1e400", "-1e400", "-0", "9" * 400,
    "-" + "9" * 4000, '"outer"', '"combined"', '"science"', '"optimization"', "128", "3",
    "1e-400", "0", "-1", "1000001", "0.0"]
LITERALS = ['"outer"', '"combined"', '"paper"', '"off"', '"science"', '"optimization"',
            '"geometry"', '"response"']
UNKNOWN = ["nope", "Start", "START", "set.params", "ping ", "", "statu", "_ping", "get_all"]
PIECE = weighted((6, SCALAR_TEXT), (3, VALUE_TEXT), (1, OBJECT_TEXT), (1, DEEP_TEXT),
                 (1, HUGE_STRING_TEXT))


def valid_value(rng: random.Random, key: str) -> str:
    """A value of the parameter's own type, as JSON text (some out of range)."""
    default = DEFAULTS[key]
    if isinstance(default, bool):
        return rng.choice(["true", "false"])
    if isinstance(default, int):
        return str(rng.choice([default, rng.randint(-2, 2000)]))
    if isinstance(default, float):
        return rng.choice([repr(default), repr(rng.uniform(-10, 1000)), str(rng.randint(0, 5))])
    if isinstance(default, list):
        return f"[{rng.uniform(-100, 100)!r}, {rng.uniform(-100, 100)!r}]"
    return rng.choice([*LITERALS, json.dumps(default)])


def _object(pairs: list[tuple[str, str]]) -> str:
    return "{" + ",".join(f"{k}:{v}" for k, v in pairs) + "}"


def _some(rng: random.Random, pieces: list[str], good: str, p_hostile: float = 0.3,
          p_piece: float = 0.1) -> str:
    """`good`, or a hostile value, or one of hypothesis's pieces."""
    r = rng.random()
    if r < p_piece:
        return rng.choice(pieces)
    if r < p_piece + p_hostile:
        return rng.choice(HOSTILE)
    return good


def typed_args(rng: random.Random, command: str, pieces: list[str]) -> str:
    """Arguments shaped like the command's own, with any of their values wrong."""
    if command in PARAMS_COMMANDS:
        items = []
        for _ in range(rng.randint(command == "set", 4)):
            key = rng.choice(PARAM_KEYS)
            r = rng.random()
            if r < 0.06:
                key = rng.choice([key + "x", key.upper(), key.split(".")[-1], key.split(".")[0],
                                  key + ".", "." + key, key.replace(".", "..")])
            key_text = rng.choice(pieces) if r > 0.98 else json.dumps(key)
            value = valid_value(rng, key) if key in DEFAULTS else rng.choice(HOSTILE)
            items.append((key_text, _some(rng, pieces, value, 0.4, 0.1)))
        return _object([('"params"', _object(items))])
    if command == "offset":
        return _object([(f'"{name}"', _some(rng, pieces, repr(rng.uniform(-50, 50))))
                        for name in ("dx_px", "dy_px")])
    if command == "get":
        return _object([('"key"', _some(rng, pieces, json.dumps(rng.choice(PARAM_KEYS)), 0.1,
                                        0.2))])
    if command == "abort":
        pairs = [('"reason"', _some(rng, pieces, json.dumps(f"fuzz {rng.random()}"), 0.1, 0.2))]
        if rng.random() < 0.3:
            pairs.append(('"leave"', _some(rng, pieces, rng.choice(["true", "false"]), 0.1,
                                           0.1)))
        return _object(pairs)
    if command == "unlock":
        return _object([('"force"', _some(rng, pieces, rng.choice(["true", "false"]), 0.1,
                                          0.1))])
    return "{}" if rng.random() < 0.85 else _object([('"x"', rng.choice(pieces))])


def build_request(rng: random.Random, pieces: list[str]) -> tuple[str, str | None, str]:
    """(command, args as JSON text or None when absent, whole header text with an id slot)."""
    command = rng.choice(COMMANDS) if rng.random() < 0.94 else rng.choice(UNKNOWN)
    r = rng.random()
    args: str | None
    if r < 0.82:
        args = typed_args(rng, command, pieces)
    elif r < 0.92:
        args = rng.choice(pieces)
    elif r < 0.96:
        args = None
    else:
        args = "{}"
    r = rng.random()
    token = (json.dumps(ALICE) if r < 0.6 else json.dumps(BOB) if r < 0.85
             else None if r < 0.95 else rng.choice(pieces))
    pairs = [('"id"', '"@ID@"'), ('"command"', json.dumps(command))]
    if args is not None:
        pairs.append(('"args"', args))
    if token is not None:
        pairs.append(('"token"', token))
    rng.shuffle(pairs)
    return command, args, _object(pairs)


# --------------------------------------------------------------------------------------------
# The type oracle


def must_refuse_param(key: str, value: Any) -> bool:
    """Is `value` of a type that the parameter `key` must never take?"""
    default = DEFAULTS.get(key)
    if default is None and key not in DEFAULTS:
        return True   # an unknown key
    if isinstance(default, bool):
        return type(value) is not bool
    if isinstance(default, int):
        return type(value) is not int
    if isinstance(default, float):
        return type(value) not in (int, float) or not math.isfinite(value)
    if isinstance(default, list):
        if type(value) is not list or len(value) != 2:
            return True
        return any(type(v) not in (int, float) or not math.isfinite(v) for v in value)
    return type(value) is not str


def must_refuse(command: str, args: Any) -> bool:
    """Does the type oracle say this request can never be accepted?"""
    if not isinstance(args, dict):
        return True
    if command in NO_ARGS:
        return bool(args)
    if command in PARAMS_COMMANDS:
        params = args.get("params", {})
        if set(args) - {"params"} or not isinstance(params, dict):
            return True
        if command == "set" and not params:
            return True
        return any(must_refuse_param(k, v) for k, v in params.items())
    if command == "offset":
        if set(args) != {"dx_px", "dy_px"}:
            return True
        return any(type(v) not in (int, float) or not math.isfinite(v)
                   or abs(v) > 1e300 for v in args.values())
    if command == "get":
        return set(args) - {"key"} != set() or not isinstance(args.get("key"), str | None)
    if command == "abort":
        return (set(args) - {"reason", "leave"} != set()
                or not isinstance(args.get("reason", ""), str)
                or type(args.get("leave", False)) is not bool)
    if command == "unlock":
        return set(args) - {"force"} != set() or type(args.get("force", False)) is not bool
    return False


def parsed_args(args_text: str | None) -> Any:
    """The arguments as the daemon's JSON parser reads them (None: unreadable)."""
    if args_text is None:
        return {}
    try:
        return pydantic_core.from_json(args_text)
    except ValueError:
        return None


async def send_fuzzed(d: Daemon, command: str, args_text: str | None, header_text: str) -> None:
    """One request: its reply obeys the oracle, and a refused `set` changes nothing."""
    TRIED[command if command in COMMANDS else "unknown command"] += 1
    before = flatten(d.engine.params) if command == "set" else None
    rid = str(uuid.uuid4())   # fresh ids: hypothesis would repeat its own
    reply = await d.exchange([wire.TAG, header_text.replace("@ID@", rid).encode(
        "utf-8", "surrogatepass")])
    ANSWERS["ok" if reply.ok else reply.error.code if reply.error else "?"] += 1
    args = parsed_args(args_text)
    if reply.ok:
        assert command in COMMANDS
        assert args is not None and not must_refuse(command, args), (command, args_text)
    if command == "set" and not reply.ok:
        assert flatten(d.engine.params) == before
    if command == "set" and reply.ok:
        assert set(reply.result["params"]) == set(args["params"])


@settings(FUZZ, max_examples=300)
@given(pieces=st.lists(PIECE, min_size=1, max_size=6), seed=st.integers(0, 2**32),
       hostile=st.lists(request_header_text(COMMANDS), max_size=1))
def test_every_request_gets_one_reply_and_no_handler_crashes(
        daemon: Daemon, pieces: list[str], seed: int, hostile: list[str]) -> None:
    rng = random.Random(seed)
    # exposures that take no time (a sequence runs on to its fault at once) or 2 ms (commands
    # meet it in flight)
    daemon.camera.set_delay("expose", rng.choice([0.0, 0.0, 0.002]))

    async def go() -> None:
        for _ in range(14):
            await send_fuzzed(daemon, *build_request(rng, pieces))
        for text in hostile:   # a header broken anywhere, now and then
            TRIED["hostile header"] += 1
            await daemon.exchange([wire.TAG, text.encode("utf-8", "surrogatepass")])
        await daemon.check_status()

    daemon.run(go())


def test_the_fuzzer_met_sequences_in_flight(daemon: Daemon) -> None:
    # a check of the fuzzer itself: its commands moved the engine through the table
    if sum(TRIED.values()) < 1000:
        pytest.skip("run with the whole module")
    seen = {t for t, _, _ in daemon.transitions} | {s for _, _, s in daemon.transitions}
    assert {"idle", "calibrating", "fault", "aborting"} <= seen, daemon.transitions
    assert daemon.camera.calls_of("expose") and daemon.telescope.calls_of("offset")


# --------------------------------------------------------------------------------------------
# The tester's cases: booleans where numbers are expected, deep nesting


@pytest.mark.parametrize(("command", "args", "field"), [
    ("set", {"params": {"science.frames": True}}, "science.frames"),
    ("start", {"params": {"science.frames": True}}, "science.frames"),
    ("calibrate", {"params": {"calibration.psf_coadds": False}}, "calibration.psf_coadds"),
    ("calibrate_matrix", {"params": {"matrix.step_lod": True}}, "matrix.step_lod"),
    ("set", {"params": {"science.gain_p": True}}, "science.gain_p"),
    ("set", {"params": {"science.set_point_lod": [True, 0]}}, "science.set_point_lod"),
    ("set", {"params": {"science.itime_s": "0.5"}}, "science.itime_s"),
    ("set", {"params": {"science.coadds": 10.0}}, "science.coadds"),
    ("set", {"params": {"reuse_calibration": 1}}, "reuse_calibration"),
    ("offset", {"dx_px": True, "dy_px": 0}, "dx_px"),
    ("offset", {"dx_px": 0, "dy_px": False}, "dy_px"),
    ("offset", {"dx_px": "1", "dy_px": 0}, "dx_px"),
    ("get", {"key": True}, "key"),
    ("abort", {"reason": 5}, "reason"),
])
def test_booleans_and_strings_are_not_numbers(fresh: Daemon, command: str, args: dict[str, Any],
                                              field: str) -> None:
    async def go() -> None:
        before = flatten(fresh.engine.params)
        reply = await fresh.request(command, args)
        assert reply.error is not None and reply.error.code == wire.INVALID_ARGUMENT, reply
        assert field in reply.error.message
        assert fresh.engine.state is State.IDLE and flatten(fresh.engine.params) == before
        assert not fresh.telescope.calls_of("offset") and not fresh.camera.calls_of("expose")
        await fresh.check_status()

    fresh.run(go())


@pytest.mark.parametrize("key", [k for k in PARAM_KEYS if not isinstance(DEFAULTS[k], str)])
def test_no_parameter_takes_a_boolean_for_its_number_or_the_reverse(fresh: Daemon, key: str
                                                                     ) -> None:
    async def go() -> None:
        wrong: list[Any] = [1] if isinstance(DEFAULTS[key], bool) else [True, False, "1"]
        if isinstance(DEFAULTS[key], list):
            wrong += [[True, 0.0], [0.0, False], ["1", 0.0]]
        for value in wrong:
            reply = await fresh.request("set", {"params": {key: value}})
            assert reply.error is not None and reply.error.code == wire.INVALID_ARGUMENT, value
            assert key in reply.error.message
        await fresh.check_status()

    fresh.run(go())


def test_deep_nesting_gets_an_error_reply_and_the_daemon_keeps_serving(fresh: Daemon) -> None:
    async def go() -> None:
        for depth in (150, 199, 200, 1000, 100_000):
            for pattern in ("list", "object", "open"):
                for command, wrap in (("set", '{{"params": {{"science.frames": {}}}}}'),
                                      ("offset", '{{"dx_px": {}, "dy_px": 0}}'),
                                      ("ping", '{{"a": {}}}')):
                    rid = str(uuid.uuid4())
                    args = wrap.format(deep_text(pattern, depth))
                    header = (f'{{"id": "{rid}", "command": "{command}", "args": {args}, '
                              f'"token": "{ALICE}"}}')
                    reply = await fresh.exchange([wire.TAG, header.encode()])
                    assert reply.error is not None and reply.id == rid, (depth, pattern)
                    parses = parsed_args(header) is not None   # within pydantic's depth limit
                    assert reply.error.code == (wire.INVALID_ARGUMENT if parses
                                                else wire.BAD_MESSAGE), reply.error
        assert fresh.engine.state is State.IDLE
        await fresh.check_status()

    fresh.run(go())


def test_huge_numbers_and_nan_are_refused_where_numbers_are_expected(fresh: Daemon) -> None:
    async def go() -> None:
        for number in ("NaN", "Infinity", "-Infinity", "1e400", "9" * 4000, "-" + "9" * 400,
                       "1e308", "9" * 5000):
            for command, args in (("offset", f'{{"dx_px": {number}, "dy_px": 0}}'),
                                  ("set", f'{{"params": {{"science.gain_p": {number}}}}}'),
                                  ("set", f'{{"params": {{"science.frames": {number}}}}}'),
                                  ("start", f'{{"params": {{"optimization.gain": {number}}}}}')):
                header = (f'{{"id": "{uuid.uuid4()}", "command": "{command}", "args": {args},'
                          f' "token": "{ALICE}"}}')
                reply = await fresh.exchange([wire.TAG, header.encode()])
                assert reply.error is not None, (command, number)
                assert reply.error.code in (wire.INVALID_ARGUMENT, wire.BAD_MESSAGE,
                                            "offset_refused")
                # a reply a client can read, however long the number it names
                assert len(reply.error.message) <= wire.MAX_ERROR_MESSAGE_CHARS + 100
        assert fresh.engine.state is State.IDLE and not fresh.telescope.calls_of("offset")
        await fresh.check_status()

    fresh.run(go())


def test_an_echoed_huge_value_still_gives_a_reply_a_client_can_read(fresh: Daemon) -> None:
    # the daemon's message repeats the value it refuses as a repr, which doubles every
    # backslash: without the wire's bound on error messages this reply was ~1.6 MiB, past
    # every client's 1 MiB header limit, so the client never learnt why it was refused
    async def go() -> None:
        value = json.dumps("\\" * 400_000)
        for command, args in (("set", f'{{"params": {{"science.frames": {value}}}}}'),
                              ("offset", f'{{"dx_px": {value}, "dy_px": 0}}')):
            header = (f'{{"id": "{uuid.uuid4()}", "command": "{command}", "args": {args}, '
                      f'"token": "{ALICE}"}}')
            reply = await fresh.exchange([wire.TAG, header.encode()])
            assert reply.error is not None and reply.error.code == wire.INVALID_ARGUMENT
            assert reply.error.message.endswith("characters in all)")   # cut to fit
        await fresh.check_status()

    fresh.run(go())


# --------------------------------------------------------------------------------------------
# Memory


def worst_requests(rng: random.Random, n: int) -> Iterator[list[bytes]]:
    """A reproducible batch of large and nasty requests to the daemon."""
    for i in range(n):
        rid = str(uuid.UUID(int=rng.getrandbits(128), version=4))
        command = rng.choice(COMMANDS)
        kind = i % 6
        if kind == 0:
            args = '{"params": {"science.frames": ' + deep_text("list", rng.choice(
                [150, 250, 5000])) + "}}"
        elif kind == 1:
            args = '{"params": {"estimator": "' + "\\\\" * rng.randrange(1, 200_000) + '"}}'
        elif kind == 2:
            args = '{"params": {' + ",".join(
                f'"{rng.choice(PARAM_KEYS)}": {rng.choice(["true", "NaN", "1e400", "[1, 2]"])}'
                for _ in range(64)) + "}}"
        elif kind == 3:
            args = '{"dx_px": ' + "9" * rng.randrange(1, 4300) + ', "dy_px": 0}'
        elif command in PARAMS_COMMANDS:
            # never a valid start: a sequence in flight would calibrate in a worker thread
            # while the memory is measured
            args = '{"params": {"science.frames": true}}'
        else:
            args = "{}"
        token = rng.choice([ALICE, BOB, "x" * 300])
        header = f'{{"id": "{rid}", "command": "{command}", "args": {args}, "token": "{token}"}}'
        yield [wire.TAG, header.encode()]


def test_memory_stays_bounded_over_a_batch_of_the_worst_requests(daemon: Daemon) -> None:
    rng = random.Random(11)

    async def batch(n: int) -> None:
        for frames in worst_requests(rng, n):
            TRIED["worst request"] += 1
            await daemon.exchange(frames)
        await daemon.check_status()

    async def settle() -> None:
        # no sequence in flight: what the batch leaves behind is the server's, not a frame's
        daemon.camera.set_delay("expose", 0.0)
        await daemon.request("unlock", {"force": True})
        await daemon.request("abort", {"reason": "memory test"})
        if daemon.engine._task is not None:
            await asyncio.gather(daemon.engine._task, return_exceptions=True)

    daemon.run(settle())
    daemon.run(batch(200))
    requests = daemon.server.requests
    assert requests is not None
    gc.collect()
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        stored_before = requests._stored_bytes
        daemon.run(batch(400))
        gc.collect()
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # what the request memory keeps is bounded by its own budgets (1024 replies, 64 MiB): the
    # replies of refused requests are stored too (a re-send is answered from memory), up to
    # 16 kB each now that error messages are cut
    stored = requests._stored_bytes - stored_before
    assert requests._stored_bytes <= requests.memory_bytes
    # peak: a refused request leaves a reference cycle (its ValidationError's traceback holds
    # the frame that holds the arguments) until the cyclic collector runs, so the garbage of a
    # few of the largest (≈ 3.5 MB each, for 400 kB of backslashes) adds up; retained: the
    # request memory's entries (≤ 1024 replies and ≤ 16 384 ids, a few hundred bytes each)
    assert peak - before < 64 * 1024 * 1024, peak - before
    assert after - before - stored < 2 * 1024 * 1024, (after - before, stored)
    assert len(requests._memory) <= requests.memory_size
    assert len(requests._seen) <= requests.id_memory_size


# --------------------------------------------------------------------------------------------
# What this fuzzer found in qacitsd/server.py and qacitsd/settings.py (fixed there since)


# UnlockArgs.force was a lax `bool`: 1, 1.0, "yes" and "true" were taken as true, 0 as false
@pytest.mark.parametrize("force", [1, 1.0, "yes", "true", 0])
def test_unlock_force_is_a_boolean(fresh: Daemon, force: Any) -> None:
    async def go() -> None:
        reply = await fresh.request("unlock", {"force": force})
        assert reply.error is not None and reply.error.code == wire.INVALID_ARGUMENT

    fresh.run(go())


# The sub-array sizes and sampling modes were Literal[...] validated in lax mode: 512.0 and
# 2.0 were taken as ints
@pytest.mark.parametrize(("key", "value"), [("science.subarray", 512.0),
                                            ("science.sampmode", 2.0),
                                            ("calibration.psf_subarray", 256.0),
                                            ("optimization.sampmode", 3.0)])
def test_a_float_is_not_a_sub_array_size_or_a_sampling_mode(fresh: Daemon, key: str,
                                                           value: float) -> None:
    async def go() -> None:
        reply = await fresh.request("set", {"params": {key: value}})
        assert reply.error is not None and reply.error.code == wire.INVALID_ARGUMENT

    fresh.run(go())


# The pairs had no finiteness check and check_nods compared with NaN (always false): NaN and
# Infinity were taken
@pytest.mark.parametrize(("key", "value"), [("science.set_point_lod", "[NaN, 0]"),
                                            ("science.set_point_lod", "[Infinity, 0]"),
                                            ("calibration.psf_offset_px", "[NaN, 0]"),
                                            ("calibration.sky_offset_px", "[0, NaN]"),
                                            ("science.set_point_lod", "[1e400, 0]")])
def test_a_pair_of_numbers_is_finite(fresh: Daemon, key: str, value: str) -> None:
    async def go() -> None:
        header = (f'{{"id": "{uuid.uuid4()}", "command": "set", "args": {{"params": '
                  f'{{"{key}": {value}}}}}, "token": "{ALICE}"}}')
        reply = await fresh.exchange([wire.TAG, header.encode()])
        assert reply.error is not None and reply.error.code == wire.INVALID_ARGUMENT

    fresh.run(go())


def test_inputs_tried(capsys: pytest.CaptureFixture[str]) -> None:
    if sum(TRIED.values()) < 1000:
        pytest.skip("run with the whole module to count its inputs")
    with capsys.disabled():
        print(f"\nfuzz daemon: {sum(TRIED.values())} requests: {dict(TRIED)}; fuzzed "
              f"replies: {dict(ANSWERS)}")
    assert sum(TRIED.values()) >= 3_000
