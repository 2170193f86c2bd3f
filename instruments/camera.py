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


def centered_origin(
    subarray: int,
    center_px: tuple[float, float] | None = None,
    *,
    full_frame_px: int = FULL_FRAME_PX,
    clamp: bool = True,
) -> tuple[int, int]:
    """Full-frame origin of a sub-array centred on `center_px` (default the detector centre).

    The one placement rule of the project (camera drivers, mocks and the simulator share it):
    half-pixel ties round up; with clamp the sub-array is kept on the detector.
    """
    cx, cy = center_px if center_px is not None else ((full_frame_px - 1) / 2,) * 2
    half = (subarray - 1) / 2
    x0, y0 = math.floor(cx - half + 0.5), math.floor(cy - half + 0.5)
    if clamp:
        x0 = min(max(x0, 0), full_frame_px - subarray)
        y0 = min(max(y0, 0), full_frame_px - subarray)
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
