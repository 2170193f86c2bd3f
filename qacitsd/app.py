"""`qacitsd`: builds the drivers, archive, engine and sockets from the settings, and runs them."""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import signal
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zmq.asyncio

from instruments.camera import Camera
from instruments.telescope import Telescope
from instruments.wire import is_local_endpoint
from instruments.zmq_curve import (
    CurveClient,
    CurveError,
    load_keypair,
    load_public_key,
    start_authenticator,
)
from instruments.zmq_guard import BindRefusedError, prepare_ipc, process_budget, raise_fd_limit
from qacitsd import __version__
from qacitsd.runtime.logs import configure_logging, get_logger
from qacitsd.runtime.model_file import ModelFileError, load_model
from qacitsd.runtime.sdnotify import Notifier, watchdog_pings
from qacitsd.settings import InstrumentSection, Settings, load_settings

# Threads (FITS writes, fits, estimates) hold the GIL in bursts; the default 5 ms switch
# interval would let one burst delay a `status` reply by that much.
if TYPE_CHECKING:
    from qacitsd.sequence import Engine

SWITCH_INTERVAL_S = 0.0005


def build_parser() -> argparse.ArgumentParser:
    """Arguments of `qacitsd`."""
    p = argparse.ArgumentParser(
        prog="qacitsd",
        description=("The QACITS pointing-control daemon: serves commands (`qacits`, the "
                     "qacits_* observer commands) and telemetry, runs observing sequences "
                     "against the camera and telescope named in the config. Prints one JSON "
                     "'ready' line on stdout once its sockets are bound; logs JSON on stderr."))
    p.add_argument("--config", help="qacitsd.toml (default: the config directory's)")
    p.add_argument("--command-endpoint", help="override [daemon] command_endpoint")
    p.add_argument("--telemetry-endpoint", help="override [daemon] telemetry_endpoint")
    p.add_argument("--camera-endpoint", help="override [camera] endpoint")
    p.add_argument("--telescope-endpoint", help="override [telescope] endpoint")
    p.add_argument("--data-root", help="override [daemon] data_root")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    return p


def _with_overrides(settings: Settings, args: argparse.Namespace) -> Settings:
    doc = settings.model_dump()
    for section, key, value in (
            ("daemon", "command_endpoint", args.command_endpoint),
            ("daemon", "telemetry_endpoint", args.telemetry_endpoint),
            ("daemon", "data_root", args.data_root), ("daemon", "log_level", args.log_level),
            ("camera", "endpoint", args.camera_endpoint),
            ("telescope", "endpoint", args.telescope_endpoint)):
        if value is not None:
            doc[section][key] = value
    return Settings.model_validate(doc).model_copy(update={"source": settings.source})


def instrument_curve(section: InstrumentSection, settings: Settings) -> CurveClient | None:
    """CURVE towards an instrument server that requires it (the daemon's own key pair)."""
    if not section.server_public_key_file:
        return None
    if not settings.auth.secret_key_file:
        raise CurveError(f"{section.endpoint} needs CURVE: set [auth] secret_key_file")
    return CurveClient(load_keypair(settings.auth.secret_key_file),
                       load_public_key(section.server_public_key_file))


def build_camera(section: InstrumentSection, settings: Settings) -> Camera:
    """The camera driver the settings name."""
    if section.driver == "mock":
        from instruments.mock import MockCamera

        return MockCamera()
    from instruments.zmq_camera import ZmqCamera

    # the engine retries a stalled exposure once itself and reports it; the driver must not
    # hide a stall behind its own restart
    return ZmqCamera(section.endpoint, timeout_s=section.timeout_s, retries=section.retries,
                     expose_restarts=0, curve=instrument_curve(section, settings))


def build_telescope(section: InstrumentSection, settings: Settings) -> Telescope:
    """The telescope driver the settings name."""
    if section.driver == "mock":
        from instruments.mock import MockTelescope

        return MockTelescope()
    from instruments.zmq_telescope import ZmqTelescope

    return ZmqTelescope(section.endpoint, timeout_s=section.timeout_s, retries=section.retries,
                        curve=instrument_curve(section, settings))


def status_line(state: str, engine_status: Mapping[str, Any]) -> str:
    """The STATUS= text systemd shows: the state and, in a sequence, the frame."""
    frame = engine_status.get("frame") or {}
    if frame.get("number"):
        of = f"/{frame['of']}" if frame.get("of") else ""
        return f"{state}; frame {frame['number']} ({frame.get('in_phase')}{of} in phase)"
    return state


async def run(settings: Settings) -> int:
    """Serve until SIGTERM/SIGINT; 0 on a clean stop."""
    from qacitsd.archive import Archive
    from qacitsd.sequence import Engine
    from qacitsd.server import DaemonServer

    log = get_logger("qacitsd.app")
    try:
        model = load_model(settings.model_path)
    except ModelFileError as exc:
        sys.stderr.write(f"qacitsd: {exc}\n")
        return 2
    try:
        camera = build_camera(settings.camera, settings)
        telescope = build_telescope(settings.telescope, settings)
    except CurveError as exc:
        sys.stderr.write(f"qacitsd: {exc}\n")
        return 1
    try:
        archive = Archive.from_settings(settings)
    except OSError as exc:   # the data root cannot be made: nothing could be kept
        sys.stderr.write(f"qacitsd: data root {settings.daemon.data_root}: {exc}\n")
        return 1
    engine = Engine(camera=camera, telescope=telescope, settings=settings, model=model,
                    version=__version__)
    auth = settings.auth
    keys = authenticator = None
    if auth.curve:
        # The authenticator first, or nothing binds: the daemon never runs open by accident.
        try:
            keys = load_keypair(auth.secret_key_file)
            authenticator = await start_authenticator(zmq.asyncio.Context.instance(),
                                                      auth.allowed_clients_dir, server="qacitsd")
        except CurveError as exc:
            sys.stderr.write(f"qacitsd: CURVE is on and cannot be set up: {exc}\n")
            return 1
    try:
        for endpoint in (settings.daemon.command_endpoint, settings.daemon.telemetry_endpoint):
            prepare_ipc(endpoint, curve=auth.curve)
    except BindRefusedError as exc:
        sys.stderr.write(f"qacitsd: {exc}\n")
        if authenticator is not None:
            authenticator.stop()
        return 1
    _warn_about(settings, log)
    server = DaemonServer(engine, command_endpoint=settings.daemon.command_endpoint,
                          telemetry_endpoint=settings.daemon.telemetry_endpoint,
                          heartbeat_s=settings.daemon.heartbeat_s,
                          lock_lease_s=settings.daemon.lock_lease_s, curve=keys,
                          allow=authenticator.allow if authenticator is not None else None,
                          operators=auth.operators)
    engine.subscribers = [archive, server]
    notifier = Notifier.from_env()
    if notifier.enabled:   # a status snapshot per state change only when systemd listens
        engine.state_listeners.append(
            lambda state, _data: notifier.status(status_line(state.value, engine.status())))
    engine.data_dir_source = lambda: str(archive.current_dir) if archive.current_dir else None
    try:
        server.bind()
    except OSError as exc:
        sys.stderr.write(f"qacitsd: {exc}\n")
        await server.close()
        return 1

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    serving = asyncio.create_task(server.serve(), name="qacitsd-serve")
    # Ready means bound and the instruments tried: a missing one is in `status`, not fatal.
    instruments = await engine.check_instruments()
    budget = process_budget()
    # From now on both instruments are pinged, idle or running: status, watch and the
    # heartbeat say what answered and when; a sequence whose instrument is lost faults.
    health = asyncio.create_task(_pinger(engine), name="qacitsd-health")
    ready: dict[str, Any] = {
        "event": "ready", "command": server.bound_command, "telemetry": server.bound_telemetry,
        "pid": os.getpid(), "data_root": str(Path(settings.daemon.data_root).resolve()),
        "instruments": {k: v.get("ok", False) for k, v in instruments.items()},
        "curve": auth.curve, "fd_limit": budget.limit, "fd_reserve": budget.reserve,
        "config": settings.source, "version": __version__}
    # Start-up leaves ≈ 10⁶ objects (numpy, scipy, astropy, pydantic): each full collection
    # traversed them all, a 100-250 ms pause of every request (measured, bench/soak.py
    # --probe).  Frozen, they are never traversed again; what the night allocates still is.
    gc.collect()
    gc.freeze()
    sys.stdout.write(json.dumps(ready) + "\n")
    sys.stdout.flush()
    log.info("ready", **{k: v for k, v in ready.items() if k != "event"})
    missing = [k for k, v in instruments.items() if not v.get("ok")]
    notifier.ready(status="idle" + (f"; not answering: {', '.join(missing)}" if missing else ""))
    interval = notifier.watchdog_interval_s()
    pinger = (asyncio.create_task(watchdog_pings(notifier, interval,
                                                 lambda: not serving.done()),
                                  name="qacitsd-watchdog") if interval else None)
    stopper = asyncio.create_task(stop.wait())
    done, _ = await asyncio.wait([stopper, serving], return_when=asyncio.FIRST_COMPLETED)
    code = 0
    if serving in done and serving.exception() is not None:
        log.error("server_died", error=repr(serving.exception()))
        code = 1
    log.info("stopping", state=engine.state.value)
    notifier.stopping()
    if pinger is not None:
        pinger.cancel()
    await engine.close()   # the health pings go on meanwhile: the wind-down asks them
    health.cancel()
    await asyncio.gather(health, return_exceptions=True)
    serving.cancel()
    await asyncio.gather(serving, return_exceptions=True)
    await server.close()
    for inst in (camera, telescope):
        await inst.close()
    await archive.close()
    if authenticator is not None:
        authenticator.stop()
    notifier.close()
    log.info("stopped", code=code)
    return code


def _warn_about(settings: Settings, log: Any) -> None:
    """What start-up accepts but an operator should know (docs/security.md)."""
    auth = settings.auth
    if not auth.curve:
        tcp = [e for e in (settings.daemon.command_endpoint, settings.daemon.telemetry_endpoint)
               if e.startswith("tcp://")]
        if tcp:
            log.warning("unauthenticated_endpoint", endpoints=tcp,
                        why="CURVE is off: every user of this machine can connect, command "
                            "and fill the daemon's memory (use ipc:// or CURVE)")
        if auth.operators:
            log.warning("operators_without_curve", operators=list(auth.operators),
                        why="without CURVE an operator's name is only what a client claims")
    for name, section in (("camera", settings.camera), ("telescope", settings.telescope)):
        if (section.driver == "zmq" and not section.server_public_key_file
                and not is_local_endpoint(section.endpoint)):
            log.warning("unauthenticated_instrument", instrument=name,
                        endpoint=section.endpoint,
                        why="no server_public_key_file: the link is neither authenticated "
                            "nor encrypted")


async def _pinger(engine: Engine) -> None:
    """The instrument health pings, for the daemon's life; a bug in them is logged, not fatal
    (status then shows the instruments' answers growing old, never `ok` for ever)."""
    log = get_logger("qacitsd.app")
    while True:
        try:
            await engine.health.run()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.error("health_pinger_failed", error=f"{type(exc).__name__}: {exc}",
                      exc_info=True)
            await asyncio.sleep(engine.health.interval_s)


def main(argv: list[str] | None = None) -> int:
    """Entry point of `qacitsd`."""
    args = build_parser().parse_args(argv)
    try:
        settings = _with_overrides(load_settings(args.config), args)
    except ValueError as exc:   # SettingsError, or an override that fails validation
        sys.stderr.write(f"qacitsd: {exc}\n")
        return 2
    configure_logging(settings.daemon.log_level)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    raise_fd_limit()   # towards 65 536 within the hard limit; the guard keeps a reserve of it
    return asyncio.run(run(settings))


if __name__ == "__main__":
    raise SystemExit(main())
