"""Telescope over ZeroMQ (DEALER): relative offsets applied once, position, status, restarts."""

from __future__ import annotations

import math
from typing import Any

from instruments.errors import InstrumentRestarted, InstrumentTimeout, OffsetOutcomeUnknown
from instruments.telescope import OffsetResult, Telescope
from instruments.zmq_client import Reply
from instruments.zmq_driver import ZmqDriver


def _finite_px(name: str, value: float) -> float:
    # float(True) is 1.0: a bool here is a caller's bug, not a one-pixel move
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a number of pixels, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


class ZmqTelescope(ZmqDriver, Telescope):
    """A telescope server reached over ZeroMQ; every call bounded by a timeout.

    status/position are re-sent freely.  A relative offset is re-sent only under its original
    id, to learn its outcome: the server's request memory answers it without moving again.
    If no answer comes at all, OffsetOutcomeUnknown says the move may or may not have happened.

    A restarted server has lost the offsets accumulated before: the first call that sees its
    new boot id raises InstrumentRestarted (with the position the server now reports), so
    the daemon faults instead of trusting them; the call after that works normally.
    """

    kind = "telescope"

    async def _on_restart(self, old_boot_id: str, new_boot_id: str, command: str,
                          reply: Reply | None) -> None:
        position: tuple[float, float] | None = None
        result = reply.result if reply is not None else None
        if isinstance(result, dict) and "position_px" in result:
            position = _pair(result["position_px"])
        else:   # ping (or an error reply) does not say: ask, best effort
            try:
                pos = (await self.client.request("position")).result["position_px"]
                position = _pair(pos)
            except Exception as exc:  # best effort: the restart is what must be reported
                self._driver_log.error("position_after_restart_unknown", error=str(exc))
        raise InstrumentRestarted(self.name, self.endpoint, old_boot_id, new_boot_id,
                                  position_px=position, command=command)

    async def offset(self, dx_px: float, dy_px: float) -> OffsetResult:
        """Relative offset in detector pixels; returns once settled, applied exactly once."""
        dx, dy = _finite_px("dx_px", dx_px), _finite_px("dy_px", dy_px)
        try:
            reply = await self._call("offset", {"dx_px": dx, "dy_px": dy})
        except InstrumentTimeout as exc:
            raise OffsetOutcomeUnknown(
                self.name, self.endpoint, "offset", exc.timeout_s, attempts=exc.attempts,
                acked=exc.acked,
                detail=f"offset ({dx:+.3f}, {dy:+.3f}) px outcome unknown: "
                       "check position() before moving again",
            ) from exc
        r = reply.result
        pos = r.get("position_px", [float("nan"), float("nan")])
        return OffsetResult(dx_px=float(r.get("dx_px", dx)), dy_px=float(r.get("dy_px", dy)),
                            settle_s=float(r.get("settle_s", 0.0)),
                            position_px=(float(pos[0]), float(pos[1])))

    async def position(self) -> tuple[float, float]:
        """Accumulated commanded offset (x, y) px."""
        return _pair((await self._call("position")).result["position_px"])


def _pair(value: Any) -> tuple[float, float]:
    return (float(value[0]), float(value[1]))
