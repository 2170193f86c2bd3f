"""The `qacits` command line without a daemon: KEY=VALUE parsing, bad usage, --help texts."""

from __future__ import annotations

import pathlib

import pytest

from qacitsd import cli, observer
from qacitsd.cli import (
    EXIT_USAGE,
    UsageError,
    WatchView,
    event_line,
    parse_assignments,
    parse_value,
    status_lines,
    status_terse,
)


@pytest.fixture(autouse=True)
def _private_runtime_dir(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # bad usage must fail before any token is made; if one were, it must not land in $HOME
    run = tmp_path / "run"
    run.mkdir()
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(run))


# ------------------------------------------------------------------------- KEY=VALUE values


@pytest.mark.parametrize(("raw", "value"), [
    ("30", 30),
    ("-3", -3),
    ("0.25", 0.25),
    ("1e-3", 0.001),
    ("true", True),
    ("false", False),
    ("null", None),
    ("[35, -35]", [35, -35]),
    ("[35.0,-35.0]", [35.0, -35.0]),
    ('"x"', "x"),
    ('"30"', "30"),
    ('"true"', "true"),
    ("outer", "outer"),
    ("True", "True"),          # not JSON: a string, and the daemon says it is not a bool
    ("30abc", "30abc"),
    ("0x10", "0x10"),
    (" 30", 30),
    ('{"a": [1, 2]}', {"a": [1, 2]}),
])
def test_values_are_json_literals_else_plain_strings(raw: str, value: object) -> None:
    got = parse_value(raw)
    assert got == value
    assert type(got) is type(value)   # no coercion: 30 is an int, true a bool, "30" a str


def test_a_boolean_stays_a_boolean_and_an_int_an_int() -> None:
    params = parse_assignments(["reuse_calibration=true", "science.frames=30",
                                "science.gain_p=0.3", "science.set_point_lod=[0, 0.1]"])
    assert params == {"reuse_calibration": True, "science.frames": 30, "science.gain_p": 0.3,
                      "science.set_point_lod": [0, 0.1]}
    assert type(params["reuse_calibration"]) is bool
    assert type(params["science.frames"]) is int


@pytest.mark.parametrize("raw", ["nan", "NaN", "inf", "-inf", "+inf", "Infinity", "-Infinity",
                                 "infinity", "1e999", "-1e999", "[1, NaN]", "[1e999, 0]",
                                 '{"a": Infinity}'])
def test_non_finite_numbers_are_refused(raw: str) -> None:
    with pytest.raises(ValueError, match="finite"):
        parse_value(raw)


@pytest.mark.parametrize(("raw", "why"), [
    ("", "empty value"),
    ("[" * 6 + "]" * 6, "nested deeper"),
    ("[" * 3000 + "]" * 3000, "characters long"),
    ("[" * 2000 + "]" * 2000, "nested deeper"),
    ("9" * 5000, "characters long"),
    ("9" * 4000, "out of range"),
    (str(2**63), "out of range"),
    (str(-(2**63)), "out of range"),
    ("[" + ",".join(["1"] * 300) + "]", "more than"),
    ("[35, -35", "not valid JSON"),
    ('{"a": 1', "not valid JSON"),
    ('"unterminated', "not valid JSON"),
    ('{"a": 1, "a": 2}', "appears twice"),
])
def test_huge_deep_or_broken_values_are_refused(raw: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        parse_value(raw)


def test_largest_int64_and_depth_four_pass() -> None:
    assert parse_value(str(2**63 - 1)) == 2**63 - 1
    assert parse_value("[[[[1]]]]") == [[[[1]]]]


# ------------------------------------------------------------------------- KEY=VALUE lists


def test_assignments_split_at_the_first_equals_sign() -> None:
    assert parse_assignments(["object=a=b"]) == {"object": "a=b"}
    assert parse_assignments([]) == {}


@pytest.mark.parametrize(("args", "message"), [
    (["frames"], r"argument 1 \('frames'\): missing '='"),
    (["science.frames=3", "gain"], r"argument 2 \('gain'\): missing '='"),
    (["=3"], r"argument 1 \('=3'\): empty key"),
    (["science.frames=3", "science.frames=4"],
     r"argument 2 .*given twice \(also argument 1\)"),
    (["science frames=3"], r"argument 1 .*is not a parameter key"),
    (["science..frames=3"], r"argument 1 .*is not a parameter key"),
    (["1st=3"], r"argument 1 .*is not a parameter key"),
    (["science.frames="], r"argument 1 .*empty value"),
    (["science.gain_p=nan"], r"argument 1 .*'nan' is not a finite number"),
    (["a=1", "b=inf"], r"argument 2 .*not a finite number"),
    (["a=" + "[" * 10 + "]" * 10], r"argument 1 .*nested deeper"),
    ([f"k{i}=1" for i in range(65)], r"65 KEY=VALUE arguments \(at most 64\)"),
])
def test_bad_assignments_name_the_argument(args: list[str], message: str) -> None:
    with pytest.raises(UsageError, match=message):
        parse_assignments(args)


# ------------------------------------------------------------------------- exit status 2


@pytest.mark.parametrize("argv", [
    ["start", "frames"],
    ["start", "science.frames=nan"],
    ["start", "a=1", "a=2"],
    ["calibrate", "=1"],
    ["calibrate-matrix", "matrix.step_lod=[0.3"],
    ["modify"],
    ["modify", "science.gain_p"],
    ["show", "a..b"],
    ["offset", "1"],
    ["offset", "inf", "0"],
    ["offset", "1", "x"],
    ["status", "extra"],
    ["bogus"],
    ["--timeout", "0", "status"],
    ["--timeout", "-1", "status"],
    ["--timeout", "nan", "status"],
    ["--endpoint", "localhost:5570", "status"],
    ["--telemetry", "5571", "watch"],
    ["--json", "--terse", "status"],
    ["status", "--json", "--terse"],
    ["--json", "status", "--terse"],
    ["watch", "--topic", "no such topic"],
    ["--config", "/nonexistent/qacitsd.toml", "status"],
    ["abort", "x" * 501],   # the daemon takes 500 characters: refused here, nothing sent
    [],
])
def test_bad_usage_exits_2_without_a_daemon(argv: list[str],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    try:
        status = cli.main(argv)
    except SystemExit as exc:   # argparse's own errors
        status = exc.code
    assert status == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.strip(), "bad usage must say what is wrong"


def test_bad_usage_of_an_observer_command_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert observer.qacits_start(["science.frames=3", "gain"]) == EXIT_USAGE
    assert "qacits_start: error: argument 2 ('gain'): missing '='" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        observer.qacits_stop(["now"])
    assert exc.value.code == EXIT_USAGE


def test_bad_usage_with_json_also_prints_a_json_error(
        capsys: pytest.CaptureFixture[str]) -> None:
    import json

    assert cli.main(["--json", "start", "frames"]) == EXIT_USAGE
    out = json.loads(capsys.readouterr().out)
    assert out["exit_code"] == EXIT_USAGE and out["error"]["code"] == "usage"
    assert "missing '='" in out["error"]["message"]


# ------------------------------------------------------------------------- --help


def _help(call: object, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        call(argv)  # type: ignore[operator]
    assert exc.value.code == 0
    return capsys.readouterr().out


EXIT_LINES = ["0    ok", "1    error reply", "2    bad usage", "3    daemon unreachable",
              "4    timeout"]


@pytest.mark.parametrize("argv", [
    ["--help"], ["start", "--help"], ["stop", "--help"], ["pause", "--help"],
    ["resume", "--help"], ["abort", "--help"], ["status", "--help"], ["show", "--help"],
    ["modify", "--help"], ["calibrate", "--help"], ["calibrate-matrix", "--help"],
    ["offset", "--help"], ["watch", "--help"], ["ping", "--help"], ["unlock", "--help"],
])
def test_help_lists_the_exit_codes(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(cli.main, argv, capsys)
    assert "exit codes:" in text
    for line in EXIT_LINES:
        assert line in text


@pytest.mark.parametrize("name", sorted(observer.OBSERVER_COMMANDS))
def test_observer_help_lists_the_exit_codes_and_its_arguments(
        name: str, capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(observer.OBSERVER_COMMANDS[name], ["--help"], capsys)
    assert text.startswith(f"usage: {name} ")
    for line in EXIT_LINES:
        assert line in text
    for option in ("--json", "--terse", "--endpoint", "--timeout"):
        assert option in text
    if name == "qacits_start":
        assert "KEY=VALUE" in text


def test_main_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(cli.main, ["--help"], capsys)
    for name in ("start", "stop", "pause", "resume", "abort", "status", "show", "modify",
                 "calibrate", "calibrate-matrix", "offset", "watch", "estimate"):
        assert f"    {name}" in text


# ------------------------------------------------------------------------- rendering


@pytest.mark.parametrize("snapshot", [
    {},
    {"state": None, "frame": "x", "last_estimate": [1, 2], "fault": "boom"},
    {"state": "science", "frame": {"in_phase": True, "of": "3"},
     "last_estimate": {"tt_lod": [1, "a"], "tt_mas": [float("nan"), 1.0], "valid": "yes"},
     "last_correction": {"u_lod": None, "offset_px": [1, 2, 3]},
     "calibration": {"vortex_center_px": "?"}, "instruments": {"camera": {"ok": False}},
     "lock": {"holder": "bob@host", "lease_remaining_s": 540.0}, "uptime_s": -1,
     "something_new": {"deep": [1, {"x": 2}]}},
])
def test_status_rendering_takes_any_snapshot(snapshot: dict[str, object]) -> None:
    lines = status_lines(snapshot)
    assert lines and lines[0].startswith("state")
    assert status_terse(snapshot)
    view = WatchView()
    view.apply_status(snapshot)
    view.render()


def test_status_rendering_names_the_lock_holder_and_failed_instruments() -> None:
    text = "\n".join(status_lines({
        "state": "idle", "instruments": {"camera": {"ok": False, "error": "timeout"},
                                         "telescope": {"ok": True}},
        "lock": {"holder": "bob@host", "sequence": True, "lease_remaining_s": None}}))
    assert "camera: FAILED (timeout)  telescope: ok" in text
    assert "held by bob@host (for its sequence)" in text


def test_status_says_an_instrument_is_down_how_long_and_an_overdue_exposure() -> None:
    snapshot = {
        "state": "science",
        "instruments": {
            "camera": {"state": "ok", "ok": True, "last_answer_age_s": 0.4,
                       "exposure": {"elapsed_s": 70.0, "expected_s": 46.0, "overdue_s": 24.0}},
            "telescope": {"state": "down", "ok": False, "down_for_s": 12.3,
                          "error": "no answer to ping within 3 s", "restarts": 1}},
        "moves": {"net_px": [0.4, -0.3], "by_kind": {"sky_nod": {"n": 1, "net_px": [600, 600]}},
                  "away": {"opened_by": "sky_nod", "away_px": [600.0, 600.0]},
                  "returned": {"outcome": "not_returned", "reason": "the telescope restarted"}},
        "transparency": {"ratio": 0.62}}
    text = "\n".join(status_lines(snapshot))
    assert "camera: ok (answered 0.4 s ago), exposure OVERDUE by 24 s" in text
    assert "telescope: DOWN for 12 s (no answer to ping within 3 s), restarted ×1" in text
    assert "STAR AWAY since the sky_nod by (+600.0, +600.0) px: `qacits return`" in text
    assert "return: not_returned (the telescope restarted)" in text
    assert "region flux 0.62 ×" in text
    terse = status_terse(snapshot)
    assert "DOWN=telescope" in terse and "star=AWAY" in terse
    view = WatchView()
    view.apply_status(snapshot)
    view.apply("heartbeat", {"instruments": "not a mapping"})   # ignored, not a crash
    view.apply("heartbeat", {"state": "science", "instruments": {
        "camera": {"state": "down", "age_s": 7.0}, "telescope": {"state": "ok", "age_s": 0.2}}})
    assert view.instruments["camera"]["state"] == "down"
    view.apply("health", {"instrument": "telescope", "state": "down", "previous": "ok"})
    assert view.instruments["telescope"]["state"] == "down"
    view.render()
    line = event_line("health", {"instrument": "camera", "state": "down", "previous": "ok",
                                 "down_for_s": 3.0, "error": "no answer"})
    assert line is not None and "camera ok -> DOWN for 3 s (no answer)" in line


@pytest.mark.parametrize(("topic", "data"), [
    ("state", {}), ("frame", {"index": "x"}), ("fault", {"code": 3}), ("sequence", {}),
    ("estimate", {"estimate": "no"}), ("whatever", {"a": 1}), ("health", {"state": 3}),
])
def test_event_lines_take_any_data(topic: str, data: dict[str, object]) -> None:
    line = event_line(topic, data)
    assert line
    view = WatchView()
    view.apply(topic, data)
    view.render()


def test_watch_view_follows_a_sequence_to_its_end() -> None:
    view = WatchView()
    view.apply_status({"state": "science", "frame": {"in_phase": 1, "of": 3}})
    assert view.finished() is None
    view.apply("frame", {"index": 3, "of": 3})
    assert (view.k, view.of) == (3, 3)   # index counts the phase's frames from 1
    view.apply("state", {"state": "fault", "reason": "star lost"})
    assert view.finished() == 1 and view.fault == {"reason": "star lost"}
    view.apply("state", {"state": "optimizing"})
    assert view.finished() is None
    view.apply("sequence", {"event": "end"})
    assert view.finished() == 0
