"""Run qacitsd with probes of its own latency: event-loop lag, GC pauses, memory by frame.

bench/soak.py starts the daemon as `python bench/tools/daemon_probe.py [--tracemalloc]
PROBE_JSON <qacitsd.app arguments>` when asked to (--probe).  The probes:

* loop lag: a thread asks the event loop, 2 ms after its previous sample ran, to run a
  callback and records how late it ran — what a `status` request arriving then waits before
  its handler starts;
* GC pauses: gc.callbacks times every collection, by generation;
* memory (--tracemalloc, which slows every allocation: not for latency figures): tracemalloc
  is started (4 frames deep); SIGUSR1 writes a snapshot next to PROBE_JSON (`<PROBE_JSON
  stem>.snap<N>`), for a diff between two frames of a long run.

SIGUSR2 restarts the lag and GC statistics (the soak sends it when science begins: start-up,
its imports and the simulator's first frames are not what a request during the night meets).
At exit (SIGTERM) the summary goes to PROBE_JSON.  The probes cost the daemon a few per cent
of its time: latency figures with and without them are not to be mixed.
"""

from __future__ import annotations

import asyncio
import atexit
import gc
import json
import runpy
import signal
import sys
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

LAG_PERIOD_S = 0.002


class _Probe:
    def __init__(self, out: Path) -> None:
        self.out = out
        self.lags_ms: list[float] = []
        self.gc_ms: dict[int, list[float]] = {0: [], 1: [], 2: []}
        self._gc_start = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._snapshots = 0

    def on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._gc_start = time.perf_counter()
        else:
            self.gc_ms[int(info["generation"])].append(
                (time.perf_counter() - self._gc_start) * 1e3)

    def lag_thread(self) -> None:
        ran = threading.Event()
        while True:
            time.sleep(LAG_PERIOD_S)
            loop = self._loop
            if loop is None or loop.is_closed():
                continue
            sent = time.perf_counter()
            ran.clear()
            try:
                loop.call_soon_threadsafe(self._late, sent, ran)
            except RuntimeError:   # the loop closed meanwhile
                return
            ran.wait(5.0)   # one sample in flight: a slow loop is not also flooded by them

    def reset(self) -> None:
        self.lags_ms = []
        self.gc_ms = {0: [], 1: [], 2: []}

    def _late(self, sent: float, ran: threading.Event) -> None:
        self.lags_ms.append((time.perf_counter() - sent) * 1e3)
        ran.set()

    def snapshot(self) -> None:
        self._snapshots += 1
        gc.collect()
        tracemalloc.take_snapshot().dump(str(self.out.with_suffix(f".snap{self._snapshots}")))

    def write(self) -> None:
        lags = sorted(self.lags_ms)

        def q(p: float) -> float | None:
            return lags[min(len(lags) - 1, int(p * len(lags)))] if lags else None

        doc = {"loop_lag_samples": len(lags), "loop_lag_p50_ms": q(0.5),
               "loop_lag_p99_ms": q(0.99), "loop_lag_max_ms": lags[-1] if lags else None,
               "loop_lag_over_5ms": sum(1 for v in lags if v > 5.0),
               "gc": {str(g): {"count": len(v), "total_ms": sum(v),
                               "max_ms": max(v) if v else 0.0,
                               "over_5ms": sum(1 for x in v if x > 5.0)}
                      for g, v in self.gc_ms.items()}}
        self.out.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")


def main() -> None:
    """Install the probes, then run qacitsd.app with the remaining arguments."""
    args = sys.argv[1:]
    trace = args[:1] == ["--tracemalloc"]
    if trace:
        args = args[1:]
        tracemalloc.start(4)   # sites and their callers: deeper tracebacks slow it far more
        signal.signal(signal.SIGUSR1, lambda *_: probe.snapshot())
    probe = _Probe(Path(args[0]))
    gc.callbacks.append(probe.on_gc)
    signal.signal(signal.SIGUSR2, lambda *_: probe.reset())
    atexit.register(probe.write)
    real_new_loop = asyncio.events.new_event_loop

    def new_loop() -> asyncio.AbstractEventLoop:
        probe._loop = real_new_loop()
        return probe._loop

    asyncio.events.new_event_loop = new_loop   # asyncio.run makes the daemon's loop with it
    threading.Thread(target=probe.lag_thread, name="lag-probe", daemon=True).start()
    sys.argv = ["qacitsd.app", *args[1:]]
    runpy.run_module("qacitsd.app", run_name="__main__")


if __name__ == "__main__":
    main()
