"""Soak: ≥ 2 h of sky time of science while 20 clients poll and 2 watch; nothing may be lost.

Run: .venv/bin/python bench/soak.py [--sky-hours 2 | --frames 1000] [--clients 20] [--rate 10]
     [--profile full] [--time-scale 0] [--wall-limit S] [--probe [--tracemalloc]]

`qacits-sim serve` (keck-oct2015, time scale 0 unless --time-scale) and `qacitsd` run as
processes.  Once science has begun, 20 clients each send `status` and `get` alternately at
≥ 10 requests per second and 2 more follow the telemetry (`watch`), until the sequence has
covered the sky time (or the science frames) asked for, or --wall-limit seconds have passed
(the sequence is then stopped: a paced run, --time-scale 1, covers a few frames only).
Reports frames lost (science frames the sequence took that are not in the archive: must be
0), command errors (must be 0), the p99 latency of those requests (target ≤ 10 ms) and the
daemon's memory: its RSS every 10 science frames, and its growth after warm-up in KB per
frame (target ≤ 1), a least-squares slope over the frames after warm-up.  Warm-up is the first
100 science frames, and longer if the daemon's command server has not yet filled its bounded
memory of request ids (instruments.wire.DEFAULT_ID_MEMORY ids, ≈ 4 MB): that fill, at ≈ 250
bytes a request, is what an unbounded-looking growth of ≈ 20 KB a frame was in a short soak.
--probe runs the daemon under bench/tools/daemon_probe.py: its event-loop lag and GC pauses go
into the JSON (and with --tracemalloc, snapshots of its allocations 20 frames after warm-up and 10
before the end, diffed into the JSON's top growth sites; tracemalloc slows the daemon: no latency
figures then).  Writes bench/results/soak.json (or --out).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import platform
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

from instruments.wire import DEFAULT_ID_MEMORY
from qacitsd import launch
from qacitsd.archive import verify_archive
from qacitsd.client import DaemonClient, DaemonClientError
from qacitsd.demo import summarize
from qacitsd.runtime.paths import source_root
from qacitsd.settings import load_settings

# 0.5 s × 50 + overheads + the 3 s settle of its correction: 48.7 s measured; sized low so
# that the run covers at least the sky time asked for
SCIENCE_FRAME_SKY_S = 48.0
WARMUP_FRAMES = 100
PROBE = Path(__file__).resolve().parent / "tools" / "daemon_probe.py"


def growth_kb_per_frame(series: list[tuple[int, float]], first_frame: int) -> float:
    """Least-squares slope (KB per frame) of RSS (MB) against the frame, from first_frame on."""
    pts = [(k, mb) for k, mb in series if k >= first_frame]
    if len(pts) < 3:
        return math.nan
    n = len(pts)
    mk = sum(k for k, _ in pts) / n
    mm = sum(mb for _, mb in pts) / n
    var = sum((k - mk) ** 2 for k, _ in pts)
    return 1024.0 * sum((k - mk) * (mb - mm) for k, mb in pts) / var if var else math.nan


def top_growth(before: Path, after: Path, limit: int = 8) -> list[dict[str, Any]]:
    """The allocation sites that grew most between two tracemalloc snapshots."""
    import tracemalloc

    diff = tracemalloc.Snapshot.load(str(after)).compare_to(
        tracemalloc.Snapshot.load(str(before)), "traceback")
    return [{"size_diff_kb": d.size_diff / 1024.0, "count_diff": d.count_diff,
             "traceback": [f"{f.filename}:{f.lineno}" for f in d.traceback][-6:]}
            for d in diff[:limit]]


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MB), from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


async def poller(endpoint: str, rate_hz: float, stop: asyncio.Event, times_ms: list[float],
                 errors: list[str], index: int) -> int:
    """One client: status and get, alternately, at `rate_hz`, until stopped."""
    client = DaemonClient(endpoint, token=f"soak@localhost/{index}", timeout_s=10.0)
    n = 0
    period = 1.0 / rate_hz
    next_t = time.monotonic()
    try:
        while not stop.is_set():
            command, args = (("status", None) if n % 2 == 0
                             else ("get", {"key": "science.gain_p"}))
            t0 = time.perf_counter()
            try:
                await client.request(command, args)
                times_ms.append((time.perf_counter() - t0) * 1e3)
            except DaemonClientError as exc:
                errors.append(f"client {index}: {command}: {exc}")
            n += 1
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
    finally:
        client.close()
    return n


async def watcher(client: DaemonClient, stop: asyncio.Event, frames: set[int]) -> int:
    """One `watch`: count the science frames the telemetry announced."""
    n = 0
    async with client.subscribe() as sub:
        while not stop.is_set():
            got = await sub.next(timeout_s=0.5)
            if got is None:
                continue
            n += 1
            topic, data = got
            if topic == "frame" and data.get("kind") == "science":
                frames.add(int(data["frame_number"]))
    return n


async def soak(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """Run it all; the result document."""
    n_frames = args.frames or math.ceil(args.sky_hours * 3600.0 / SCIENCE_FRAME_SKY_S)
    sim = launch.start("qacits-sim", launch.sim_argv(
        scenario="keck-oct2015", profile=args.profile, time_scale=args.time_scale),
        work / "sim.log")
    argv = launch.daemon_argv(camera=sim.ready["camera"], telescope=sim.ready["telescope"],
                              data_root=work / "data")
    probe_json = work / "probe.json"
    if args.probe:   # python -m qacitsd.app … → python bench/tools/daemon_probe.py … JSON …
        argv = [argv[0], str(PROBE), *(["--tracemalloc"] if args.tracemalloc else []),
                str(probe_json), *argv[3:]]
    daemon = launch.start("qacitsd", argv, work / "qacitsd.log")
    snapshot_at: list[int] = []   # the science frames of the tracemalloc snapshots
    control = DaemonClient(daemon.ready["command"], token="soak@localhost/control",
                           timeout_s=30.0, telemetry_endpoint=daemon.ready["telemetry"])
    stop = asyncio.Event()
    times_ms: list[float] = []
    errors: list[str] = []
    watched: list[set[int]] = [set(), set()]
    science_t_s: list[float] = []   # the frames' own times (the simulator's sky clock)
    rss_series: list[tuple[int, float]] = []   # (science frame, daemon RSS MB): growth or leak?
    try:
        async with control.subscribe(["state", "sequence", "frame"]) as sub:
            started = await control.request("start", {"params": {"science.frames": n_frames}})
            while True:
                got = await sub.next(timeout_s=120.0)
                if got is None or got[1].get("state") == "fault":
                    raise RuntimeError(f"no science: {got}")
                if got[1].get("state") == "science":
                    break
            rss0 = rss_mb(daemon.pid)
            if args.probe:
                os.kill(daemon.pid, signal.SIGUSR2)   # the probe's statistics start now
            wall0 = time.monotonic()
            pollers = [asyncio.create_task(poller(daemon.ready["command"], args.rate, stop,
                                                  times_ms, errors, i))
                       for i in range(args.clients)]
            watchers = [asyncio.create_task(watcher(control, stop, watched[i]))
                        for i in range(2)]
            end: dict[str, Any] = {}
            stopping = False
            id_memory_full_at = 0   # the first science frame after the id memory filled
            while True:   # until the sequence ends
                got = await sub.next(timeout_s=600.0)
                if got is None:
                    raise RuntimeError("no telemetry for 600 s")
                topic, data = got
                if topic == "frame" and data.get("kind") == "science":
                    science_t_s.append(float(data.get("t_s") or math.nan))
                    k = int(data.get("index") or 0)
                    if len(times_ms) < DEFAULT_ID_MEMORY:
                        id_memory_full_at = k + 1
                    # snapshots: once warmed up (20 frames past the later of frame 100 and
                    # the id memory's fill), and 10 frames before the end
                    first = max(WARMUP_FRAMES, id_memory_full_at) + 20
                    if args.tracemalloc and ((k == first and not snapshot_at)
                                             or (k == n_frames - 10 and snapshot_at)):
                        snapshot_at.append(k)
                        os.kill(daemon.pid, signal.SIGUSR1)
                    if (args.wall_limit and not stopping
                            and time.monotonic() - wall0 > args.wall_limit):
                        stopping = True
                        await control.request("stop")
                    if k % 10 == 0:   # progress on stderr: a long run is not silent
                        rss_series.append((k, rss_mb(daemon.pid)))
                        sys.stderr.write(f"soak: science frame {k}/{n_frames}, "
                                         f"{time.monotonic() - wall0:.0f} s wall, "
                                         f"{len(times_ms)} requests, "
                                         f"{len(errors)} errors, daemon RSS "
                                         f"{rss_series[-1][1]:.0f} MB\n")
                    continue
                if topic == "sequence" and data.get("event") == "end" and \
                        data.get("sequence_id") == started["sequence_id"]:
                    end = dict(data)
                    break
                if topic == "state" and data.get("state") == "fault":
                    end = {"outcome": "fault", "reason": data.get("reason")}
                    break
            wall = time.monotonic() - wall0
            rss1 = rss_mb(daemon.pid)
            stop.set()
            sent = await asyncio.gather(*pollers)
            await asyncio.gather(*watchers)
        status = await control.request("status")
    finally:
        stop.set()
        control.close()
        daemon.stop()
        sim.stop()
    data_dir = Path(status["data_dir"])
    archived = verify_archive(data_dir.parent.parent)
    science_files = sum(1 for p in data_dir.glob("*.fits") if p.stem.split("_", 1)[1] == "science")
    done = int(status["science_frames"])
    # the true residual over the whole run, the demo's figures (PHYSICS.md's definitions)
    lod_mas = load_settings().plate.plate().lod_mas
    table = summarize(data_dir, mas_per_lod=lod_mas, t_end_s=math.nan)
    times_ms.sort()
    n = len(times_ms)
    warmup = max(WARMUP_FRAMES, id_memory_full_at)
    extra: dict[str, Any] = {}
    if args.probe and probe_json.exists():
        extra["probe"] = json.loads(probe_json.read_text(encoding="utf-8"))
        snaps = sorted(work.glob("probe.snap*"))
        if len(snaps) >= 2:
            extra["tracemalloc_top_growth"] = top_growth(snaps[0], snaps[-1])
            extra["tracemalloc_frames"] = snapshot_at
    return {
        "frames_lost": done - science_files,
        "command_errors": len(errors),
        "p99_ms": times_ms[min(n - 1, int(0.99 * n))] if n else math.nan,
        "p50_ms": statistics.median(times_ms) if n else math.nan,
        "max_ms": times_ms[-1] if n else math.nan,
        "rss_growth_mb": rss1 - rss0,
        "rss_growth_after_warmup_kb_per_frame": growth_kb_per_frame(rss_series, warmup),
        "rss_growth_from_frame_100_kb_per_frame": growth_kb_per_frame(rss_series,
                                                                     WARMUP_FRAMES),
        "warmup_frames": warmup,
        "id_memory_full_at_frame": id_memory_full_at,
        "rss_start_mb": rss0, "rss_end_mb": rss1, "rss_mb_by_frame": rss_series,
        "science_frames": done, "science_frames_asked": n_frames,
        # first to last frame start, plus one frame's period: the sky time science covered
        "sky_time_s": ((science_t_s[-1] - science_t_s[0]) * len(science_t_s)
                       / (len(science_t_s) - 1)) if len(science_t_s) > 1 else math.nan,
        "wall_s": wall,
        **{k: table.get(k) for k in ("stability_mas", "residual_mean_mas",
                                      "residual_rms_mas")},
        "requests": sum(sent), "requests_per_s": sum(sent) / wall if wall else math.nan,
        "clients": args.clients, "rate_per_client_hz": args.rate,
        "watchers_missed_frames": [done - len(w) for w in watched],
        "outcome": end.get("outcome"), "fault": status.get("fault"),
        "archive_problems": archived["problems"][:10],
        "errors": errors[:10], "profile": args.profile, "time_scale": args.time_scale,
        "wall_limit_s": args.wall_limit, **extra,
        "machine": {"python": platform.python_version(), "nproc": os.cpu_count(),
                    "load_average_1min": os.getloadavg()[0]},
    }


def main(argv: list[str] | None = None) -> int:
    """Run the soak, print a table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sky-hours", type=float, default=2.0)
    ap.add_argument("--frames", type=int, default=0,
                    help="science frames (instead of --sky-hours)")
    ap.add_argument("--time-scale", type=float, default=0.0,
                    help="the simulator's time scale: 0 event to event, 1 real time")
    ap.add_argument("--wall-limit", type=float, default=0.0, metavar="S",
                    help="stop the sequence after S s of wall time in science (0: never)")
    ap.add_argument("--probe", action="store_true",
                    help="run the daemon under bench/tools/daemon_probe.py (loop lag, GC)")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="with --probe: tracemalloc snapshots of the daemon (slows it)")
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--rate", type=float, default=10.0, help="requests per second per client")
    ap.add_argument("--profile", default="full", choices=("fast", "full"))
    ap.add_argument("--out", type=Path, default=source_root() / "bench" / "results" / "soak.json")
    ap.add_argument("--keep", type=Path, metavar="DIR",
                    help="run in DIR and keep the logs and the archive (default: a temp dir)")
    args = ap.parse_args(argv)
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        result = asyncio.run(soak(args, args.keep))
    else:
        with tempfile.TemporaryDirectory(prefix="qacits-soak-") as tmp:
            result = asyncio.run(soak(args, Path(tmp)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(f"soak: {result['science_frames']} science frames = {result['sky_time_s'] / 3600:.2f} h "
          f"of sky time in {result['wall_s']:.0f} s wall, {args.clients} clients at "
          f"{args.rate:g} req/s + 2 watchers ({result['requests_per_s']:.0f} req/s in all)")
    for key, target in (("frames_lost", "0"), ("command_errors", "0"), ("p99_ms", "≤ 10"),
                        ("p50_ms", ""), ("rss_growth_mb", ""),
                        ("rss_growth_after_warmup_kb_per_frame", "≤ 1")):
        value = result[key]
        print(f"  {key:<16} {value:10.3f}  {target}" if isinstance(value, float)
              else f"  {key:<16} {value:10d}  {target}")
    print(f"  true residual over the run: stability {result['stability_mas']:.2f} mas, "
          f"accuracy {result['residual_mean_mas']:.2f} mas, rms {result['residual_rms_mas']:.2f}"
          " mas")
    print(f"  watchers missed {result['watchers_missed_frames']} science frame events; "
          f"archive problems: {len(result['archive_problems'])}; outcome {result['outcome']}"
          + (f" ({result['fault']['code']}: {result['fault']['reason']})" if result["fault"]
             else ""))
    print(f"wrote {args.out}")
    if "probe" in result:
        pr = result["probe"]
        print(f"  daemon event-loop lag p99 {pr['loop_lag_p99_ms']:.2f} ms, max "
              f"{pr['loop_lag_max_ms']:.1f} ms; GC: "
              + ", ".join(f"gen{g} {v['count']}× max {v['max_ms']:.1f} ms"
                          for g, v in pr["gc"].items()))
    ok = (result["frames_lost"] == 0 and result["command_errors"] == 0
          and result["outcome"] in ("completed", "stopped" if args.wall_limit else "completed"))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
