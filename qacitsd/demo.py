"""`make demo`: the simulator and the daemon as processes, one full sequence through the client.

It starts `qacits-sim serve` (keck-oct2015, time scale 0: virtual time jumps from event to
event) and `qacitsd` on free loopback ports, as the service runs them: CURVE on every link, with
key pairs made for the run in its folder (the daemon's, the simulator's, the observer's).  It
asks the daemon for a sequence — calibration,
optimisation and N science frames — through the same client the observer commands use, follows
its telemetry, then reads the archive the daemon wrote and prints what happened: the time each
phase took in sky time, the true residual (from the simulator's truth keywords, which the
daemon copies into its archive and never reads), the frames written and where.  Exits 0 when
the sequence completed, 1 when it ended in a fault or could not run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from qacitsd import launch
from qacitsd.cli import UsageError, finite_json, parse_assignments, printable
from qacitsd.client import DaemonClient, DaemonClientError, client_token
from qacitsd.settings import load_settings

SEQUENCE_TIMEOUT_S = 1800.0


def build_parser() -> argparse.ArgumentParser:
    """Arguments of the demo (`make demo ARGS=...`)."""
    p = argparse.ArgumentParser(prog="qacitsd.demo", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="keck-oct2015", help="simulator scenario")
    p.add_argument("--profile", default="full", choices=("fast", "full"),
                   help="simulator fidelity (default full)")
    p.add_argument("--frames", type=int, default=30, help="science frames (1-10000)")
    p.add_argument("--out", type=Path, help="folder for the data and logs (default: a new "
                   "temporary folder)")
    p.add_argument("--json", action="store_true",
                   help="print exactly one JSON line on stdout (progress goes to stderr)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a sequence parameter for this run (JSON value), repeatable")
    return p


def _say(stream: TextIO, text: str) -> None:
    stream.write(text + "\n")
    stream.flush()


async def _follow(client: DaemonClient, start_args: dict[str, Any], say: Any,
                  started: list[float]) -> dict[str, Any]:
    """Start the sequence, print its progress from telemetry, return its end event.

    `started` gets the wall clock (time.perf_counter) at which the `start` command went out.
    """
    sub = client.subscribe(["state", "frame", "fault", "sequence", "calibration"])
    try:
        started.append(time.perf_counter())
        reply = await client.request("start", {"params": start_args})
        sequence_id = reply["sequence_id"]
        say(f"  sequence {sequence_id} started")
        deadline = time.monotonic() + SEQUENCE_TIMEOUT_S
        while time.monotonic() < deadline:
            got = await sub.next(timeout_s=5.0)
            if got is None:   # telemetry is lossy: ask for the state outright
                status = await client.request("status")
                last = status.get("last_outcome") or {}
                if status["state"] == "fault" and status["sequence_id"] == sequence_id:
                    return {"outcome": "fault", "reason": (status.get("fault") or {})
                            .get("reason", ""), "final_state": "fault"}
                if last.get("sequence_id") == sequence_id:
                    return dict(last)
                continue
            topic, data = got[0], printable(got[1])
            if data.get("sequence_id") not in (None, sequence_id):
                continue
            if topic == "state":
                say(f"  → {data['state']} ({data.get('reason', '')})")
                if data["state"] == "fault":
                    return {"outcome": "fault", "reason": data.get("reason", ""),
                            "final_state": "fault"}
            elif topic == "calibration":
                c = data.get("vortex_center_px") or [math.nan, math.nan]
                s = data.get("vortex_center_sigma_px") or [math.nan, math.nan]
                say(f"    vortex centre ({c[0]:.2f} ± {s[0]:.2f}, {c[1]:.2f} ± {s[1]:.2f}) px, "
                    f"F_psf {data.get('psf_flux_dn_per_s', math.nan):.4g} DN/s")
            elif topic == "frame" and data.get("estimate"):
                est = data["estimate"]
                tt = est.get("tt_mas") or [math.nan, math.nan]
                of = f"/{data['of']}" if data.get("of") else ""
                valid = "" if est.get("valid") else f"  invalid: {est.get('reason', '')}"
                say(f"    {data['kind']:>12} {data.get('index', '?')}{of}: estimate "
                    f"({_num(tt[0])}, {_num(tt[1])}) mas{valid}")
            elif topic == "sequence" and data.get("event") == "end":
                return dict(data)
        raise TimeoutError(f"the sequence did not end within {SEQUENCE_TIMEOUT_S:g} s")
    finally:
        sub.close()


def _num(v: Any) -> str:
    return "  nan" if v is None or not math.isfinite(v) else f"{v:+5.1f}"


def summarize(data_dir: Path, *, mas_per_lod: float, t_end_s: float) -> dict[str, Any]:
    """Phase times (sky time), the true residual over the science frames, files written."""
    from astropy.table import Table

    table = Table.read(data_dir / "telemetry.ecsv", format="ascii.ecsv")
    kinds = [str(k) for k in table["kind"]]
    t = np.asarray(table["t_s"], dtype=float)

    def first(kind: str) -> float:
        idx = [i for i, k in enumerate(kinds) if k == kind]
        return float(t[idx[0]]) if idx else math.nan

    t_opt, t_sci = first("optimization"), first("science")
    sci = np.array([k == "science" for k in kinds])
    truth = np.column_stack([np.asarray(table["sim_tt_x_lod"], float),
                             np.asarray(table["sim_tt_y_lod"], float)])[sci] * mas_per_lod
    n = int(sci.sum())
    summary: dict[str, Any] = {
        "converged": n > 0,   # science begins only once optimisation has converged
        "calibration_s": t_opt,
        "optimization_s": t_sci - t_opt,
        "science_s": t_end_s - t_sci,
        "science_frames": n,
        "optimization_frames": kinds.count("optimization"),
        "frames_written": len(list(data_dir.glob("*.fits"))),
        "data_dir": str(data_dir),
    }
    if n:
        mean = truth.mean(axis=0)
        summary.update({
            # PHYSICS.md: total rms about zero, accuracy |mean|, stability rms about the mean
            "residual_rms_mas": float(math.sqrt(float((truth**2).sum()) / (2 * n))),
            "residual_mean_mas": float(math.hypot(*mean)),
            "residual_mean_xy_mas": [float(mean[0]), float(mean[1])],
            "stability_mas": float(math.sqrt(float(truth.var(axis=0).sum()) / 2)),
            "estimate_minus_truth_rms_mas": float(math.sqrt(np.nanmean(
                (np.column_stack([np.asarray(table["tt_x_lod"], float),
                                  np.asarray(table["tt_y_lod"], float)])[sci] * mas_per_lod
                 - truth) ** 2))),
        })
    return summary


async def run(args: argparse.Namespace, say: Any) -> dict[str, Any]:
    """The whole demo; returns the result document."""
    out = args.out or Path(tempfile.mkdtemp(prefix="qacits-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    settings = load_settings()
    plate = settings.plate.plate()
    say(f"qacits demo: scenario {args.scenario!r} ({args.profile} profile), {args.frames} "
        f"science frames, data and logs in {out}")
    keys = launch.make_curve_keys(_fresh(out / "curve"))
    config = launch.write_daemon_config(out / "qacitsd.toml", keys.daemon_config())
    sim = launch.start("qacits-sim", launch.sim_argv(scenario=args.scenario,
                                                      profile=args.profile,
                                                      extra=keys.sim_args()),
                       out / "qacits-sim.log")
    daemon = None
    try:
        say(f"  qacits-sim up (pid {sim.pid}, CURVE): camera {sim.ready['camera']}, telescope "
            f"{sim.ready['telescope']}")
        daemon = launch.start("qacitsd", launch.daemon_argv(
            camera=sim.ready["camera"], telescope=sim.ready["telescope"],
            data_root=out / "data", config=str(config)), out / "qacitsd.log")
        say(f"  qacitsd up (pid {daemon.pid}, CURVE): commands {daemon.ready['command']}, "
            f"telemetry {daemon.ready['telemetry']}; keys in {keys.root}")
        client = DaemonClient(daemon.ready["command"], token=client_token(), timeout_s=30.0,
                              telemetry_endpoint=daemon.ready["telemetry"],
                              curve=keys.to_daemon())
        try:
            params = {"science.frames": args.frames, **args.params}
            t_sky0 = await _virtual_time(sim.ready["control"], keys)
            started: list[float] = []
            end = await _follow(client, params, say, started)
            wall_s = time.perf_counter() - started[0]
            status = await client.request("status")
        finally:
            client.close()
        t_end = await _virtual_time(sim.ready["control"], keys)
        data_dir = Path(status["data_dir"]) if status.get("data_dir") else None
        result: dict[str, Any] = {
            "scenario": args.scenario, "profile": args.profile,
            "outcome": end.get("outcome"), "reason": end.get("reason", ""),
            "converged": False,   # summarize says: science frames were taken
            "calibration": status.get("calibration"),
            # from the `start` command to the sequence's end (process start-up excluded),
            # the daemon's estimates, archive and telemetry included
            "sequence_wall_s": wall_s,
            "sequence_sky_s": t_end - t_sky0,
            "speedup": (t_end - t_sky0) / wall_s if wall_s > 0 else math.nan,
        }
        if data_dir is not None:
            result.update(summarize(data_dir, mas_per_lod=plate.lod_mas, t_end_s=t_end))
        return result
    finally:
        if daemon is not None:
            daemon.stop()
        sim.stop()


def _fresh(directory: Path) -> Path:
    """`directory` emptied of an earlier run's keys (an --out folder used twice)."""
    import shutil

    if directory.exists():
        shutil.rmtree(directory)
    return directory


async def _virtual_time(control_endpoint: str, keys: launch.CurveKeys) -> float:
    """The simulator's virtual clock now (its control port): the end of the last event."""
    from instruments.zmq_client import RequestClient

    client = RequestClient(control_endpoint, name="sim-control", timeout_s=10.0,
                           curve=keys.to_sim())
    try:
        return float((await client.request("truth")).result["t_s"])
    finally:
        client.close()


def _report(result: dict[str, Any], say: Any) -> None:
    say("")
    say(f"outcome: {result.get('outcome')} {result.get('reason') or ''}".rstrip())
    if "calibration_s" in result:
        say(f"sky time: calibration {result['calibration_s']:.0f} s, optimisation "
            f"{result['optimization_s']:.0f} s ({result['optimization_frames']} frames), "
            f"science {result['science_s']:.0f} s ({result['science_frames']} frames)")
    if "residual_rms_mas" in result:
        mx, my = result["residual_mean_xy_mas"]
        say(f"true residual over the science frames: rms {result['residual_rms_mas']:.2f} mas, "
            f"mean ({mx:+.2f}, {my:+.2f}) mas = {result['residual_mean_mas']:.2f} mas "
            f"(accuracy), stability {result['stability_mas']:.2f} mas rms "
            f"(Keck Oct 2015: 2.4 mas stability, 4.5 mas accuracy)")
    if "data_dir" in result:
        say(f"{result['frames_written']} frames written to {result['data_dir']}")
    say(f"the sequence took {result['sequence_wall_s']:.1f} s of wall time for "
        f"{result['sequence_sky_s']:.0f} s of sky time: {result['speedup']:.0f}× real time")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the demo; 0 when the sequence completed."""
    args = build_parser().parse_args(argv)
    if not 1 <= args.frames <= 10_000:
        sys.stderr.write("qacitsd.demo: --frames must be within 1-10000\n")
        return 2
    try:   # the observer commands' KEY=VALUE parser: checked before anything starts
        args.params = parse_assignments(args.set)
    except UsageError as exc:
        sys.stderr.write(f"qacitsd.demo: --set: {exc}\n")
        return 2
    progress = sys.stderr if args.json else sys.stdout

    def say(text: str) -> None:
        _say(progress, text)

    try:
        result = asyncio.run(run(args, say))
    except (RuntimeError, DaemonClientError, OSError, TimeoutError) as exc:
        sys.stderr.write(f"qacitsd.demo: {type(exc).__name__}: {exc}\n")
        if args.json:
            sys.stdout.write(json.dumps({"outcome": "error", "error": str(exc),
                                         "converged": False}) + "\n")
        return 1
    if args.json:
        sys.stdout.write(json.dumps(finite_json(result), allow_nan=False) + "\n")
    else:
        _report(result, say)
    return 0 if result.get("outcome") == "completed" else 1


if __name__ == "__main__":
    raise SystemExit(main())
