"""Telescope over ZeroMQ (DEALER): relative offsets applied once, position, status."""

from __future__ import annotations

from instruments.errors import InstrumentTimeout, OffsetOutcomeUnknown
from instruments.telescope import OffsetResult, Telescope
from instruments.zmq_driver import ZmqDriver


class ZmqTelescope(ZmqDriver, Telescope):
    """A telescope server reached over ZeroMQ; every call bounded by a timeout.

    status/position are re-sent freely.  A relative offset is re-sent only under its original
    id, to learn its outcome: the server's request memory answers it without moving again.
    If no answer comes at all, OffsetOutcomeUnknown says the move may or may not have happened.
    """

    kind = "telescope"

    async def offset(self, dx_px: float, dy_px: float) -> OffsetResult:
        """Relative offset in detector pixels; returns once settled, applied exactly once."""
        try:
            reply = await self.client.request("offset", {"dx_px": float(dx_px),
                                                         "dy_px": float(dy_px)})
        except InstrumentTimeout as exc:
            raise OffsetOutcomeUnknown(
                self.name, self.endpoint, "offset", exc.timeout_s, attempts=exc.attempts,
                acked=exc.acked,
                detail=f"offset ({dx_px:+.3f}, {dy_px:+.3f}) px outcome unknown: "
                       "check position() before moving again",
            ) from exc
        r = reply.result
        pos = r.get("position_px", [float("nan"), float("nan")])
        return OffsetResult(dx_px=float(r.get("dx_px", dx_px)), dy_px=float(r.get("dy_px", dy_px)),
                            settle_s=float(r.get("settle_s", 0.0)),
                            position_px=(float(pos[0]), float(pos[1])))

    async def position(self) -> tuple[float, float]:
        """Accumulated commanded offset (x, y) px."""
        pos = (await self.client.request("position")).result["position_px"]
        return (float(pos[0]), float(pos[1]))
