"""Camera interface (async): configure, expose → Frame, abort."""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any

from instruments.frame import Frame

FULL_FRAME_PX = 1024
SUBARRAYS_PX = (128, 256, 512, 1024)


@dataclass(frozen=True)
class CameraSettings:
    """Settings in force after `configure`; origin_px is the sub-array's full-frame (x0, y0)."""

    itime_s: float
    coadds: int
    subarray: int
    sampmode: int
    origin_px: tuple[int, int]
    duration_s: float | None = None   # sky time one frame takes (integration + overheads)


def centered_origin(subarray: int, center_px: tuple[float, float] | None = None) -> tuple[int, int]:
    """Full-frame origin of a sub-array centred on `center_px` (default the detector centre)."""
    cx, cy = center_px if center_px is not None else ((FULL_FRAME_PX - 1) / 2,) * 2
    half = (subarray - 1) / 2
    # half-pixel ties round up, as the simulator and NIRC2's sub-array placement do
    x0 = min(max(math.floor(cx - half + 0.5), 0), FULL_FRAME_PX - subarray)
    y0 = min(max(math.floor(cy - half + 0.5), 0), FULL_FRAME_PX - subarray)
    return (int(x0), int(y0))


class Camera(abc.ABC):
    """An infrared camera (NIRC2 or the simulator) as the daemon sees it."""

    name: str = "camera"

    @abc.abstractmethod
    async def configure(
        self,
        itime_s: float,
        coadds: int,
        subarray: int,
        sampmode: int,
        subarray_center: tuple[float, float] | None = None,
    ) -> CameraSettings:
        """Set ITIME (per coadd), COADDS, sub-array size and sampling mode; centre optional."""

    @abc.abstractmethod
    async def expose(self) -> Frame:
        """Take one frame with the current settings and return it."""

    @abc.abstractmethod
    async def abort(self) -> None:
        """Abort the exposure in flight, if any (its `expose` raises InstrumentAborted)."""

    async def ping(self) -> dict[str, Any]:
        """Check the camera answers; returns whatever it reports about itself."""
        return {}

    async def close(self) -> None:
        """Release sockets or other resources."""
        return None
