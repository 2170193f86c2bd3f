"""Virtual time of the simulated observatory: scale 0 (jump event to event) … 1 (real time)."""

from __future__ import annotations

import asyncio
import time
from datetime import UTC, datetime, timedelta


class VirtualClock:
    """Virtual seconds since the scenario epoch; events advance it one at a time.

    time_scale 0 jumps at once, 1 waits the real duration, 0 < s < 1 waits s × dt.  Advances
    are serialised (one event at a time).  If an advance is cancelled (an aborted exposure)
    the clock keeps the time that had elapsed.
    """

    def __init__(self, time_scale: float = 0.0, *, epoch_utc: datetime | None = None,
                 start_s: float = 0.0) -> None:
        if time_scale < 0:
            raise ValueError(f"time_scale must be ≥ 0, got {time_scale}")
        self.time_scale = float(time_scale)
        self.epoch_utc = epoch_utc or datetime(2000, 1, 1, tzinfo=UTC)
        self._t_s = float(start_s)
        self._lock = asyncio.Lock()
        self._moving: tuple[float, float, float] | None = None  # (t0_s, dt_s, wall0)

    def now_s(self) -> float:
        """Current virtual time (s since the epoch), interpolated during a real-time advance."""
        if self._moving is not None:
            t0, dt, wall0 = self._moving
            return t0 + min(dt, (time.monotonic() - wall0) / self.time_scale)
        return self._t_s

    def utc(self, t_s: float | None = None) -> datetime:
        """UT of virtual time `t_s` (default now)."""
        return self.epoch_utc + timedelta(seconds=self.now_s() if t_s is None else t_s)

    async def advance(self, dt_s: float) -> float:
        """Let `dt_s` virtual seconds pass (waiting time_scale × dt_s); return the new time."""
        if dt_s < 0:
            raise ValueError(f"cannot advance by a negative time ({dt_s} s)")
        async with self._lock:
            if self.time_scale == 0 or dt_s == 0:
                self._t_s += dt_s
                await asyncio.sleep(0)
                return self._t_s
            self._moving = (self._t_s, dt_s, time.monotonic())
            try:
                await asyncio.sleep(dt_s * self.time_scale)
                self._t_s += dt_s
            except asyncio.CancelledError:
                self._t_s = self.now_s()
                raise
            finally:
                self._moving = None
            return self._t_s

    def reset(self, *, epoch_utc: datetime | None = None, start_s: float = 0.0) -> None:
        """Restart the clock (a new scenario)."""
        if epoch_utc is not None:
            self.epoch_utc = epoch_utc
        self._t_s = start_s
