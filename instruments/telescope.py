"""Telescope interface (async): relative offsets in detector pixels, position, status."""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class OffsetResult:
    """Outcome of one settled relative offset."""

    dx_px: float
    dy_px: float
    settle_s: float
    position_px: tuple[float, float]   # accumulated commanded offset after this move


class Telescope(abc.ABC):
    """The telescope pointing as the daemon sees it: offsets commanded in detector pixels."""

    name: str = "telescope"

    @abc.abstractmethod
    async def offset(self, dx_px: float, dy_px: float) -> OffsetResult:
        """Move the star by (dx_px, dy_px) on the detector (relative); return once settled."""

    @abc.abstractmethod
    async def position(self) -> tuple[float, float]:
        """Accumulated commanded offset (x, y) in detector pixels."""

    @abc.abstractmethod
    async def status(self) -> dict[str, Any]:
        """Free-form state (tracking, settled, …) as a JSON-able dict."""

    async def ping(self) -> dict[str, Any]:
        """Check the telescope answers."""
        return await self.status()

    async def close(self) -> None:
        """Release sockets or other resources."""
        return None
