"""How a sequence ends: the ending its work's exception means, and the camera abort sent at once.

`ending_of` turns however the work stopped (completed, a stop, a refusal of the gates, a phase
fault, an instrument error, a bug) into the (outcome, reason, fault) the engine winds down
with.  `CameraAbort` sends the camera its abort in a task of its own, bounded, and only logs
the answer however late it comes: an abort is never held up by the camera.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from instruments.camera import Camera
from instruments.errors import InstrumentError
from qacitsd import phases
from qacitsd.health import ExposureRefused
from qacitsd.moves import MoveRefused

ABORT_CAMERA_TIMEOUT_S = 10.0

Ending = tuple[str, str, tuple[str, str] | None]   # outcome, reason, (fault code, reason)

_INSTRUMENT_CODES = {"InstrumentTimeout": "instrument_timeout",
                     "OffsetOutcomeUnknown": "offset_outcome_unknown",
                     "InstrumentRestarted": "instrument_restarted",
                     "RemoteError": "instrument_error",
                     "InstrumentAborted": "instrument_aborted"}


def ending_of(exc: BaseException | None, *, stopping: bool, log: Any) -> Ending:
    """The ending of a work that raised `exc` (None: it completed); a bug is logged with its
    traceback."""
    if exc is None:
        return ("completed", "", None)
    if isinstance(exc, asyncio.CancelledError):
        return ("aborted", "cancelled", None)
    if isinstance(exc, phases.StopRequested):
        return ("stopped", "operator", None)
    if isinstance(exc, MoveRefused | ExposureRefused):
        return ("stopped", "operator", None) if stopping else ("aborted", str(exc), None)
    if isinstance(exc, phases.PhaseFault):
        return ("fault", exc.reason, (exc.code, exc.reason))
    if isinstance(exc, InstrumentError):
        code = _INSTRUMENT_CODES.get(type(exc).__name__, "instrument_error")
        return ("fault", str(exc), (code, str(exc)))
    # the archive (disk full) or a bug: stop moving, tell
    log.error("sequence_failed", error=str(exc), exc_info=exc)
    reason = f"{type(exc).__name__}: {exc}"
    return ("fault", reason, (str(getattr(exc, "code", None) or type(exc).__name__), reason))


class CameraAbort:
    """The camera's abort, sent at once in its own task; its answer is only logged."""

    def __init__(self, camera: Camera, log: Any) -> None:
        self.camera = camera
        self.log = log
        self.task: asyncio.Task[None] | None = None

    @property
    def pending(self) -> bool:
        """Sent and not answered yet."""
        return self.task is not None and not self.task.done()

    def send(self) -> None:
        """Send it now (once while one is pending)."""
        if not self.pending:
            self.task = asyncio.create_task(self._abort(), name="qacitsd-camera-abort")

    async def wait(self, timeout_s: float) -> None:
        """Wait for the answer, at most `timeout_s`."""
        if self.task is not None and self.pending:
            await asyncio.wait([self.task], timeout=timeout_s)

    async def _abort(self) -> None:
        t0 = time.monotonic()
        try:
            await asyncio.wait_for(self.camera.abort(), ABORT_CAMERA_TIMEOUT_S)
        except Exception as exc:
            self.log.error("camera_abort_failed", error=f"{type(exc).__name__}: {exc}",
                           after_s=round(time.monotonic() - t0, 3))
        else:
            self.log.info("camera_abort_answered", after_s=round(time.monotonic() - t0, 3))
