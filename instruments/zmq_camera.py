"""Camera over ZeroMQ (DEALER): configure, expose → Frame (zero-copy pixels, mask), abort."""

from __future__ import annotations

import asyncio
from datetime import datetime
from typing import Any

import numpy as np
import zmq.asyncio

from instruments.camera import Camera, CameraLimits, CameraSettings, plain_number
from instruments.errors import InstrumentRestarted, InstrumentTimeout, ProtocolError, RemoteError
from instruments.frame import Frame, subarray_mask
from instruments.wire import (
    BAD_MESSAGE,
    DEFAULT_HWM,
    DEFAULT_MAX_MESSAGE_BYTES,
    UNKNOWN_COMMAND,
    new_request_id,
)
from instruments.zmq_client import Reply
from instruments.zmq_curve import CurveClient
from instruments.zmq_driver import ZmqDriver
from qacitsd.runtime.logs import get_logger

# how many times in a row one expose() re-prepares after finding its frame came from a
# restarted server, before it gives up (a server restarting that often is not usable)
MAX_RESTART_RECOVERIES = 2


def settings_from_result(result: dict[str, Any]) -> CameraSettings:
    """CameraSettings from a `configure` reply."""
    return CameraSettings(
        itime_s=float(result["itime_s"]),
        coadds=int(result["coadds"]),
        subarray=int(result["subarray"]),
        sampmode=int(result["sampmode"]),
        origin_px=(int(result["origin_px"][0]), int(result["origin_px"][1])),
        duration_s=None if result.get("duration_s") is None else float(result["duration_s"]),
    )


def frame_from_reply(rid: str, result: dict[str, Any], pixels: Any, *, source: str,
                     mask: np.ndarray | None = None, boot_id: str | None = None) -> Frame:
    """The Frame of an `expose` reply: its result fields and its payload (kept as a view).

    `mask` is the full-frame bad-pixel mask (or None): the frame carries its sub-array's cut.
    """
    if pixels is None:
        raise ProtocolError(BAD_MESSAGE, f"{source}: expose reply carried no pixels",
                            request_id=rid)
    start_utc = result.get("start_utc")
    origin = (int(result["origin_px"][0]), int(result["origin_px"][1]))
    cut = None
    if mask is not None:
        try:
            cut = subarray_mask(mask, origin, pixels.shape)
        except ValueError as exc:
            raise ProtocolError(BAD_MESSAGE, f"{source}: expose reply does not fit the "
                                             f"bad-pixel mask: {exc}", request_id=rid) from None
    return Frame(
        pixels=pixels,
        origin_px=origin,
        itime_s=float(result["itime_s"]),
        coadds=int(result["coadds"]),
        # the decoded dict is this reply's own: no copy needed
        header=header if isinstance(header := result.get("header"), dict) else {},
        start_s=float(result.get("start_s", 0.0)),
        start_utc=datetime.fromisoformat(start_utc) if start_utc else None,
        duration_s=None if result.get("duration_s") is None else float(result["duration_s"]),
        sampmode=None if result.get("sampmode") is None else int(result["sampmode"]),
        request_id=rid,
        mask=cut,
        boot_id=boot_id,
    )


def mask_from_reply(reply: Reply, *, source: str) -> np.ndarray:
    """The bool full-frame mask of a `bad_pixels` reply (uint8 payload, 1 = bad), read-only."""
    arr = reply.array
    if arr is None or arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.dtype != np.uint8:
        what = None if arr is None else f"{arr.dtype} {arr.shape}"
        raise ProtocolError(BAD_MESSAGE, f"{source}: bad_pixels reply must carry a square "
                                         f"uint8 full-frame payload, got {what}",
                            request_id=reply.id)
    if arr.size and int(arr.max()) > 1:
        raise ProtocolError(BAD_MESSAGE, f"{source}: bad_pixels payload holds values other "
                                         "than 0 and 1", request_id=reply.id)
    mask = arr != 0   # a bool copy: the mask outlives the message buffer
    mask.setflags(write=False)
    return mask


class ZmqCamera(ZmqDriver, Camera):
    """A camera server reached over ZeroMQ; every call bounded by a timeout.

    configure/status/ping and expose (an exposure moves nothing) are re-sent under their own
    id after a timeout without ack.  An exposure that was acknowledged and then stalled is
    aborted and started afresh under a new id.

    The bad-pixel mask is fetched before the first exposure (or by `bad_pixels()`) and again
    after the server restarts; every Frame carries its sub-array's cut.  When a reply shows a
    new boot id (the server restarted and forgot its settings), the next exposure first
    re-sends the last `configure` and re-fetches the mask; a frame that a restarted server took
    with its default settings is discarded and taken again.
    """

    kind = "camera"

    def __init__(
        self,
        endpoint: str,
        *,
        name: str | None = None,
        timeout_s: float = 5.0,
        retries: int = 2,
        expose_restarts: int = 1,
        context: zmq.asyncio.Context | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        hwm: int = DEFAULT_HWM,
        curve: CurveClient | None = None,
    ) -> None:
        super().__init__(endpoint, name=name, timeout_s=timeout_s, retries=retries,
                         context=context, max_message_bytes=max_message_bytes, hwm=hwm,
                         curve=curve)
        self.expose_restarts = expose_restarts
        self.settings: CameraSettings | None = None
        self.log = get_logger("instruments.zmq_camera", driver=self.name, endpoint=endpoint)
        self._configure_args: dict[str, Any] | None = None   # re-sent after a restart
        self._settings_boot: str | None = None               # boot the settings were set on
        self._mask: np.ndarray | None = None
        self._mask_known = False                              # fetched (or found absent)
        self._mask_boot: str | None = None
        self._mask_lock = asyncio.Lock()
        self.mask_fetches = 0   # bad-pixel masks fetched (first need, then once per restart)

    # ------------------------------------------------------------------ boot ids and the mask
    def _mask_stale(self) -> bool:
        return not self._mask_known or self._mask_boot != self.boot_id

    async def _on_restart(self, old_boot_id: str, new_boot_id: str, command: str,
                          reply: Reply | None) -> None:
        if self._configure_args is not None:
            self.log.warning("camera_restarted", old_boot_id=old_boot_id,
                             new_boot_id=new_boot_id, command=command,
                             action="re-configure and re-fetch the mask before the next "
                                    "exposure")

    async def _fetch_mask(self) -> None:
        async with self._mask_lock:
            if not self._mask_stale():
                return   # another call fetched it meanwhile
            try:
                reply = await self._call("bad_pixels")
            except RemoteError as exc:
                if exc.code != UNKNOWN_COMMAND:
                    raise
                # a camera without the command: frames carry no mask (None = unknown)
                self.log.warning("no_bad_pixel_mask", reason=exc.message)
                self._mask, self._mask_known, self._mask_boot = None, True, exc.boot_id
                return
            mask = mask_from_reply(reply, source=self.name)
            self._mask, self._mask_known, self._mask_boot = mask, True, reply.boot_id
            self.mask_fetches += 1
            self.log.info("bad_pixels_fetched", n_bad=int(mask.sum()), shape=list(mask.shape),
                          boot_id=reply.boot_id, request_id=reply.id)

    async def bad_pixels(self) -> np.ndarray:
        """The full-frame mask (bool, True = bad, read-only), fetched if not known yet.

        Raises ProtocolError if the camera provides none.
        """
        if self._mask_stale():
            await self._fetch_mask()
        if self._mask is None:
            raise ProtocolError(BAD_MESSAGE, f"{self.name} ({self.endpoint}) provides no "
                                             "bad-pixel mask")
        return self._mask

    # ------------------------------------------------------------------ commands
    async def configure(
        self,
        itime_s: float,
        coadds: int,
        subarray: int,
        sampmode: int,
        subarray_center: tuple[float, float] | None = None,
    ) -> CameraSettings:
        """Set the exposure parameters; returns what the camera actually set."""
        args: dict[str, Any] = {"itime_s": plain_number(itime_s),
                                "coadds": plain_number(coadds),
                                "subarray": plain_number(subarray),
                                "sampmode": plain_number(sampmode)}
        if subarray_center is not None:
            args["subarray_center"] = [plain_number(subarray_center[0]),
                                       plain_number(subarray_center[1])]
        return await self._configure(args)

    async def _configure(self, args: dict[str, Any]) -> CameraSettings:
        reply = await self._call("configure", args)
        self.settings = settings_from_result(reply.result)
        self._configure_args, self._settings_boot = args, reply.boot_id
        return self.settings

    async def _prepare(self) -> None:
        """Before an exposure: re-send the settings and fetch the mask a restart lost."""
        if self._configure_args is not None and self._settings_boot != self.boot_id:
            self.log.warning("reconfiguring_after_restart", boot_id=self.boot_id,
                             settings=self._configure_args)
            await self._configure(self._configure_args)
        if self._mask_stale():
            await self._fetch_mask()

    def _prepared_for(self, boot_id: str | None) -> bool:
        """True if the settings and the mask in force belong to the boot `boot_id`."""
        settings_ok = self._configure_args is None or self._settings_boot == boot_id
        return settings_ok and self._mask_known and self._mask_boot == boot_id

    async def expose(self) -> Frame:
        """Take one frame; its pixels view the received message buffer (zero copy)."""
        for recoveries in range(MAX_RESTART_RECOVERIES + 1):
            await self._prepare()
            prepared_boot = self.boot_id
            reply = await self._expose_reply()
            if reply.boot_id == prepared_boot and self._prepared_for(reply.boot_id):
                return frame_from_reply(reply.id, reply.result, reply.array, source=self.name,
                                        mask=self._mask, boot_id=reply.boot_id)
            # the server restarted between our preparation and this frame: it was taken with
            # the restarted server's defaults, so it is dropped and taken again
            self.log.warning("frame_dropped_after_restart", request_id=reply.id,
                             prepared_boot_id=prepared_boot, frame_boot_id=reply.boot_id,
                             recovery=recoveries + 1)
        raise InstrumentRestarted(self.name, self.endpoint, str(prepared_boot),
                                  str(reply.boot_id), command="expose")

    async def _expose_reply(self) -> Reply:
        """One exposure's reply: re-sent if never acknowledged, restarted if it stalled."""
        rid = new_request_id()
        resends = restarts = 0
        while True:
            try:
                return await self._call("expose", request_id=rid, retries=0)
            except InstrumentTimeout as exc:
                if not exc.acked:
                    # never acknowledged: maybe lost; the same id is safe to re-send
                    resends += 1
                    if resends > self.retries:
                        raise InstrumentTimeout(
                            self.name, self.endpoint, "expose", exc.timeout_s,
                            attempts=resends + restarts, acked=False) from exc
                    continue
                # acknowledged then stalled: abort it and start afresh under a new id
                restarts += 1
                self.log.warning("exposure_stalled", request_id=rid, restart=restarts)
                try:
                    await self.client.request("abort", {"request_id": rid}, retries=0)
                except Exception as abort_exc:  # best effort: the fresh start is what matters
                    self.log.error("abort_failed", request_id=rid, error=str(abort_exc))
                if restarts > self.expose_restarts:
                    raise InstrumentTimeout(
                        self.name, self.endpoint, "expose", exc.timeout_s,
                        attempts=resends + restarts, acked=True,
                        detail=f"exposure stalled {restarts} time(s); aborted") from exc
                rid = new_request_id()

    async def abort(self) -> None:
        """Abort the exposure in flight (no-op if none)."""
        await self._call("abort")

    async def limits(self) -> CameraLimits:
        """What the camera reports it can take (its `status` carries `limits`)."""
        status = await self.status()
        try:
            return CameraLimits.from_dict(status["limits"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(BAD_MESSAGE, f"{self.name}: status carries no valid limits "
                                             f"({type(exc).__name__}: {exc})") from exc
