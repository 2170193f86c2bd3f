"""Where a science frame's time goes: the simulator's render, the wire and the daemon's work.

Run: .venv/bin/python bench/frame_stages.py [--frames 12] [--kind science|optimization]

One process plays both sides of one frame, with the real code of each stage: the simulator's
World renders and reads frames (its stages timed by wrapping the functions a frame calls,
exclusive of the stages they call in turn), the reply travels as the camera server encodes it
over a real loopback ZeroMQ socket and is decoded as the camera driver does, then the daemon's
estimate (qacitsd.core.measure), the archive's FITS write with its fsyncs (a temporary folder
on the same disk as the demo's) and the telemetry message.  Prints a table of medians per
frame and writes bench/results/frame_stages.json.  docs/performance.md keeps the table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zmq

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

import sim.render as render_mod
import sim.world as world_mod
from instruments.wire import decode_server_message, encode_event, encode_reply
from instruments.zmq_camera import frame_from_reply
from qacitsd import events
from qacitsd.archive import Archive
from qacitsd.core.measure import FrameChecks, estimate_frame
from qacitsd.runtime.logs import configure_logging
from qacitsd.runtime.model_file import load_model
from qacitsd.runtime.paths import default_model_path, source_root
from qacitsd.settings import load_settings
from sim.config import load_scenario, load_sim_config
from sim.detector import Detector
from sim.optics import KeckVortexOptics
from sim.render import Renderer
from sim.servers import _json_safe
from sim.world import World

# (owner, attribute, stage): the functions a frame calls, outermost first.  A stage's time is
# exclusive: what it spends outside the stages it calls.
_STAGES: list[tuple[Any, str, str]] = [
    (World, "expose", "expose: the rest (frame counter, rng, float32 cast)"),
    (World, "render_rate", "truth: star, jitter, drift, vortex, sky state"),
    (Renderer, "rate", "render: patch cut-out and blend into the sub-array"),
    (Renderer, "sky_rate", "sky and vortex glow"),
    (render_mod, "_add_window", "far halo laid on the sub-array"),
    (render_mod, "_window", "far halo under the patch"),
    (Renderer, "star_patch", "render: speckle split (coherent, cross, halo) and NCPA"),
    (Renderer, "ao_screens", "render: AO residual screens"),
    (KeckVortexOptics, "speckle_terms", "render: coronagraphic propagations"),
    (KeckVortexOptics, "intensities", "render: coronagraphic propagations"),
    (KeckVortexOptics, "_mft_stack", "render: detector MFT matrices (one pair per wavelength)"),
    (Detector, "read", "detector read-out (photon + read noise, coadds, bad pixels)"),
    (world_mod, "frame_header", "FITS header keywords"),
]


class StageClock:
    """Exclusive wall and CPU time (the process's) per stage label, accumulated while the
    wrapped functions run (all threads: the archive writes in a worker thread, the socket's
    I/O thread moves the frame).  CPU time is less inflated by other work on a shared
    machine; wall time is what counts for stages that wait (the fsyncs, the transfer)."""

    def __init__(self) -> None:
        self.totals: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
        self._stack: list[list[float]] = []

    def _add(self, label: str, wall: float, cpu: float) -> None:
        t = self.totals[label]
        t[0] += wall
        t[1] += cpu

    def wrap(self, fn: Callable[..., Any], label: str) -> Callable[..., Any]:
        """fn, its time charged to label less the time of the stages it calls."""
        def timed(*args: Any, **kwargs: Any) -> Any:
            self._stack.append([0.0, 0.0])
            wall0, cpu0 = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
                children = self._stack.pop()
                self._add(label, wall - children[0], cpu - children[1])
                if self._stack:
                    self._stack[-1][0] += wall
                    self._stack[-1][1] += cpu
        return timed

    @contextmanager
    def stage(self, label: str) -> Iterator[None]:
        """Time a block as one stage."""
        wall0, cpu0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self._add(label, time.perf_counter() - wall0, time.process_time() - cpu0)


@contextmanager
def instrumented(clock: StageClock) -> Iterator[None]:
    """Wrap the simulator's stage functions for the block's duration."""
    saved = []
    for owner, name, label in _STAGES:
        fn = getattr(owner, name)
        saved.append((owner, name, fn))
        setattr(owner, name, clock.wrap(fn, label))
    try:
        yield
    finally:
        for owner, name, fn in reversed(saved):
            setattr(owner, name, fn)


def _transfer(parts: list[Any], pair: tuple[zmq.Socket[Any], zmq.Socket[Any]]) -> list[Any]:
    """Send parts over the loopback pair and receive them (zero copy, as the drivers do)."""
    tx, rx = pair
    tx.send_multipart(parts, copy=False)
    return rx.recv_multipart(copy=False)


def main(argv: list[str] | None = None) -> int:
    """Time the stages of --frames frames, print the table, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12, help="timed frames (after one warm-up)")
    ap.add_argument("--kind", default="science", choices=("science", "optimization"))
    ap.add_argument("--scenario", default="keck-oct2015")
    ap.add_argument("--profile", default="full")
    ap.add_argument("--out", type=Path,
                    default=source_root() / "bench" / "results" / "frame_stages.json")
    args = ap.parse_args(argv)
    configure_logging("warning")
    settings = load_settings()
    params = (settings.sequence.science if args.kind == "science"
              else settings.sequence.optimization)
    cfg = load_sim_config()
    world = World(cfg, load_scenario(args.scenario), profile=args.profile)
    s = world.configure(params.itime_s, params.coadds, params.subarray, params.sampmode)
    world.prepare()
    model = load_model(default_model_path())
    plate = settings.plate.plate()
    mask_full = world.detector.bad_pixel_map
    sky_rate = world.sky_rate(s, 0.0)
    sky = world.detector.read(sky_rate, s.itime_s, s.coadds, s.sampmode,
                              np.random.default_rng(0), origin_px=s.origin_px)
    ctx = zmq.Context()
    rx = ctx.socket(zmq.PULL)
    port = rx.bind_to_random_port("tcp://127.0.0.1")
    tx = ctx.socket(zmq.PUSH)
    tx.connect(f"tcp://127.0.0.1:{port}")
    clock = StageClock()
    per_frame: list[dict[str, float]] = []
    tmp = tempfile.TemporaryDirectory(prefix="qacits-stages-")
    archive = Archive(Path(tmp.name) / "data", plate=plate)
    sid = "00000000-0000-4000-8000-000000000018"
    loop = asyncio.new_event_loop()
    loop.run_until_complete(archive.handle(events.Event(events.SEQUENCE, {
        "event": "start", "sequence_id": sid, "kind": "sequence", "params": {}})))
    t = 0.0
    try:
        for i in range(args.frames + 1):
            clock.totals.clear()
            wall0, cpu0 = time.perf_counter(), time.process_time()
            with instrumented(clock):
                exposure = world.expose(t, s)
            with clock.stage("serialisation: encode, loopback transfer, decode"):
                result = {"origin_px": list(s.origin_px), "itime_s": s.itime_s,
                          "coadds": s.coadds, "subarray": s.subarray, "sampmode": s.sampmode,
                          "start_s": exposure.start_s, "start_utc": world.epoch.isoformat(),
                          "duration_s": exposure.duration_s,
                          "header": _json_safe(exposure.header)}
                parts = encode_reply(sid, result, exposure.pixels)
                reply, pixels = decode_server_message(_transfer(parts, (tx, rx)))
                assert reply.result is not None
                frame = frame_from_reply(sid, reply.result, pixels, source="camera",
                                         mask=mask_full)
            with clock.stage("daemon: estimate"):
                center = frame.from_full_frame(*world.vortex_center_px(t))
                est = estimate_frame(
                    frame.pixels, sky=sky, mask=frame.mask, center_px=center,
                    lod_px=plate.lod_px, psf_flux_dn=3e7 * s.itime_s * s.coadds, model=model,
                    coadds=frame.coadds, combine=settings.sequence.estimator,
                    checks=FrameChecks(linear_limit_dn=cfg.detector.linear_limit_dn))
                record = est.as_dict(plate.lod_mas)
            data = {"sequence_id": sid, "frame_number": i + 1, "kind": args.kind,
                    "phase": args.kind, "state": args.kind, "index": i + 1, "of": None,
                    "t_s": frame.start_s, "date_obs": frame.header.get("DATE-OBS"),
                    "vortex_center_px": list(world.vortex_center_px(t)),
                    "psf_flux_dn_per_s": 3e7, "estimate": record, "correction": None,
                    "controller": None}
            with clock.stage("daemon: archive (FITS, telemetry row, fsyncs)"):
                loop.run_until_complete(archive.handle(events.Event(events.FRAME, data,
                                                                    frame=frame)))
            with clock.stage("daemon: telemetry message"):
                encode_event(f"{events.TELEMETRY_PREFIX}frame.", dict(data), seq=i)
            totals = {k: tuple(v) for k, v in clock.totals.items()}
            totals["whole frame"] = (time.perf_counter() - wall0, time.process_time() - cpu0)
            if i > 0:   # the first frame builds the simulator's caches
                per_frame.append(totals)
            t += exposure.duration_s
    finally:
        loop.close()
        tx.close(0)
        rx.close(0)
        ctx.term()
        tmp.cleanup()
    labels = list(dict.fromkeys(lbl for f in per_frame for lbl in f))
    wall = {lbl: statistics.median(f.get(lbl, (0.0, 0.0))[0] for f in per_frame)
            for lbl in labels}
    cpu = {lbl: statistics.median(f.get(lbl, (0.0, 0.0))[1] for f in per_frame)
           for lbl in labels}
    whole_wall, whole_cpu = wall.pop("whole frame"), cpu.pop("whole frame")
    doc = {"kind": args.kind, "scenario": args.scenario, "profile": args.profile,
           "frames": len(per_frame), "setup": {"itime_s": s.itime_s, "coadds": s.coadds,
                                               "subarray": s.subarray},
           "realisations": world.realisations_for(s),
           "stage_wall_median_ms": {k: v * 1e3 for k, v in wall.items()},
           "stage_cpu_median_ms": {k: v * 1e3 for k, v in cpu.items()},
           "whole_frame_wall_median_ms": whole_wall * 1e3,
           "whole_frame_cpu_median_ms": whole_cpu * 1e3,
           "machine": {"python": platform.python_version(), "nproc": os.cpu_count(),
                       "load_average_1min": os.getloadavg()[0]}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print(f"{args.kind} frame ({s.subarray} px, {s.itime_s:g} s × {s.coadds}, "
          f"{doc['realisations']} AO realisations), {len(per_frame)} frames, medians:")
    print(f"  {'stage':<62} {'wall ms':>8} {'CPU ms':>8} {'of CPU':>7}")
    for label in sorted(wall, key=lambda k: -cpu[k]):
        print(f"  {label:<62} {wall[label] * 1e3:8.1f} {cpu[label] * 1e3:8.1f} "
              f"{100 * cpu[label] / whole_cpu:6.1f} %")
    print(f"  {'whole frame':<62} {whole_wall * 1e3:8.1f} {whole_cpu * 1e3:8.1f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
