"""The archive: every frame as FITS, one telemetry ECSV row per frame, a summary per sequence."""

from __future__ import annotations

import asyncio
import datetime as dt
import errno
import io
import json
import math
import os
import re
import secrets
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from astropy.io import fits
from astropy.table import Column, Table

from instruments.frame import Frame, to_fits_px
from qacitsd.core.plate import Plate
from qacitsd.events import CALIBRATION, FRAME, SEQUENCE, Event
from qacitsd.runtime.logs import get_logger
from qacitsd.settings import Settings

ARCHIVE_FORMAT = 1
TELEMETRY_NAME = "telemetry.ecsv"
SUMMARY_NAME = "summary.json"
CALIBRATION_NAME = "calibration.json"
# Temporary files are hidden and carry this mark: `.NAME.tmp-<random>` (recover() looks for it).
TMP_MARK = ".tmp-"
_TMP_RE = re.compile(r"^\..+\.tmp-[A-Za-z0-9_-]+$")
_DATE_DIR_RE = re.compile(r"^\d{8}$")
_SEQ_DIR_RE = re.compile(r"^\d{4,}$")

# The bad-pixel mask goes only into calibration frames: it is the same for every frame of a
# sequence, and science files stay at the size of their pixels.
CALIBRATION_KINDS = frozenset({"psf_sky", "sky_optimization", "sky_science", "psf"})

# FITS: keywords are ≤ 8 of A–Z 0–9 _ -; structural ones belong to astropy, never the camera.
_KEY_RE = re.compile(r"^[A-Z0-9_-]{1,8}$")
_STRUCTURAL = frozenset({"SIMPLE", "BITPIX", "EXTEND", "BZERO", "BSCALE", "BLANK", "END",
                         "XTENSION", "PCOUNT", "GCOUNT", "EXTNAME", "CHECKSUM", "DATASUM",
                         "CONTINUE"})
_NAXIS_RE = re.compile(r"^NAXIS\d*$")
_FITS_STR_MAX = 68          # longer strings would need CONTINUE cards; we cut instead
_REASON_MAX = 60
_INT64 = 2**63
_MAX_NAME_TRIES = 10_000
_TAIL_BYTES = 1 << 16       # far more than one telemetry row
_ASCII = str.maketrans({"λ": "lam", "Δ": "d", "σ": "sig", "≤": "<=", "≥": ">=", "–": "-",
                        "—": "-", "×": "x", "·": "*", "µ": "u", "°": "deg", "±": "+-",
                        "→": "->", "≈": "~"})
_CONTROL_RE = re.compile(r"[\x00-\x1f\x7f]")

_log = get_logger("qacitsd.archive")


class ArchiveError(RuntimeError):
    """A file of the archive could not be written; `path` and the OS `error` say which and why."""

    def __init__(self, path: Path | str, error: OSError, action: str = "write") -> None:
        self.path = Path(path)
        self.error = error
        self.errno = error.errno
        reason = error.strerror or str(error) or type(error).__name__
        super().__init__(f"archive: cannot {action} {self.path}: {reason}"
                         + (f" [{errno.errorcode.get(error.errno, error.errno)}]"
                            if error.errno else ""))


# --------------------------------------------------------------------------------------------
# Telemetry columns: (name, dtype, unit, description).  Missing: NaN, "" or -1 (ints).

_FULL = "full-frame 0-based px"
TELEMETRY_COLUMNS: tuple[tuple[str, str, str, str], ...] = (
    ("frame_number", "int64", "", "frame number in the sequence, 1-based"),
    ("kind", "str", "", "frame kind (psf_sky, psf, optimization, science, ...)"),
    ("phase", "str", "", "phase of the sequence"),
    ("index", "int64", "", "index of the frame in its phase, 1-based (-1 unknown)"),
    ("state", "str", "", "daemon state when the frame was taken"),
    ("date_obs", "str", "", "DATE-OBS of the frame (UT, the frame's own time)"),
    ("t_s", "float64", "s", "frame start, seconds since the sequence's first frame start"),
    ("itime_s", "float64", "s", "integration time per coadd"),
    ("coadds", "int64", "", "coadds summed on the detector (-1 unknown)"),
    ("exptime_s", "float64", "s", "total integration ITIME x COADDS"),
    ("valid", "bool", "", "estimate valid"),
    ("reason", "str", "", "why the estimate is invalid"),
    ("source", "str", "", "estimator used (outer, combined, ...)"),
    ("tt_x_lod", "float64", "", "tip-tilt used, x (star - vortex) [lambda/D_L]"),
    ("tt_y_lod", "float64", "", "tip-tilt used, y (star - vortex) [lambda/D_L]"),
    ("tt_x_mas", "float64", "mas", "tip-tilt used, x"),
    ("tt_y_mas", "float64", "mas", "tip-tilt used, y"),
    ("tt_outer_x_lod", "float64", "", "outer-annulus estimate, x [lambda/D_L]"),
    ("tt_outer_y_lod", "float64", "", "outer-annulus estimate, y [lambda/D_L]"),
    ("tt_inner_x_lod", "float64", "", "inner-disk estimate, x [lambda/D_L]"),
    ("tt_inner_y_lod", "float64", "", "inner-disk estimate, y [lambda/D_L]"),
    ("tt_combined_x_lod", "float64", "", "combined estimate, x [lambda/D_L]"),
    ("tt_combined_y_lod", "float64", "", "combined estimate, y [lambda/D_L]"),
    ("di_outer_x", "float64", "", "differential intensity, outer annulus, x (/F_psf)"),
    ("di_outer_y", "float64", "", "differential intensity, outer annulus, y (/F_psf)"),
    ("di_inner_x", "float64", "", "differential intensity, inner disk, x (/F_psf)"),
    ("di_inner_y", "float64", "", "differential intensity, inner disk, y (/F_psf)"),
    ("bad_fraction", "float64", "", "fraction of bad pixels in the regions"),
    ("flux_inner", "float64", "", "inner-disk flux / F_psf"),
    ("flux_outer", "float64", "", "outer-annulus flux / F_psf"),
    ("vortex_x_px", "float64", "pix", f"vortex centre x, {_FULL}"),
    ("vortex_y_px", "float64", "pix", f"vortex centre y, {_FULL}"),
    ("origin_x_px", "float64", "pix", f"x of the frame's pixel [0, 0], {_FULL}"),
    ("origin_y_px", "float64", "pix", f"y of the frame's pixel [0, 0], {_FULL}"),
    ("psf_flux_dn_per_s", "float64", "DN/s", "F_psf, rate per coadd"),
    ("applied", "bool", "", "a correction was sent to the telescope"),
    ("u_x_lod", "float64", "", "correction, x [lambda/D_L]"),
    ("u_y_lod", "float64", "", "correction, y [lambda/D_L]"),
    ("offset_x_px", "float64", "pix", "telescope offset commanded, x (detector px)"),
    ("offset_y_px", "float64", "pix", "telescope offset commanded, y (detector px)"),
    ("error_x_lod", "float64", "", "controller error, x [lambda/D_L]"),
    ("error_y_lod", "float64", "", "controller error, y [lambda/D_L]"),
    ("integral_x_lod", "float64", "", "controller integral, x [lambda/D_L]"),
    ("integral_y_lod", "float64", "", "controller integral, y [lambda/D_L]"),
    ("in_deadband", "bool", "", "error inside the deadband"),
    ("clamped", "bool", "", "correction clamped"),
    ("refused", "str", "", "why an offset was refused"),
    ("sim_tt_x_lod", "float64", "", "simulator truth SIMTTX (NaN on the sky) [lambda/D_L]"),
    ("sim_tt_y_lod", "float64", "", "simulator truth SIMTTY (NaN on the sky) [lambda/D_L]"),
    ("file", "str", "", "FITS file of the frame, in this folder"),
)
_COLUMN_NAMES = tuple(c[0] for c in TELEMETRY_COLUMNS)
_COLUMN_DTYPES = {c[0]: c[1] for c in TELEMETRY_COLUMNS}


# --------------------------------------------------------------------------------------------
# Value helpers: everything from an event is untrusted in shape; nothing here raises.


def _f(value: Any) -> float:
    """A float, or NaN for anything that is not a real number (None, bool, str, …)."""
    if isinstance(value, bool) or value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        return math.nan


def _pair(value: Any) -> tuple[float, float]:
    """(x, y) floats from a 2-sequence, else (NaN, NaN)."""
    if isinstance(value, list | tuple | np.ndarray) and len(value) == 2:
        return _f(value[0]), _f(value[1])
    return math.nan, math.nan


def _i(value: Any, default: int = -1) -> int:
    """An int, or `default` for anything that is not an integral number."""
    if isinstance(value, bool) or value is None:
        return default
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        return default
    if not math.isfinite(number) or number != int(number) or abs(number) >= _INT64:
        return default
    return int(number)


def _b(value: Any) -> bool:
    """True only for a real True (a missing flag reads as False)."""
    return value is True or (isinstance(value, np.bool_) and bool(value))


def _s(value: Any) -> str:
    """A one-line string ("" for None)."""
    if value is None:
        return ""
    return _CONTROL_RE.sub(" ", str(value))


def _ascii(text: str) -> str:
    """Printable ASCII for FITS: the project's Greek and symbols spelled out, others '?'."""
    text = _CONTROL_RE.sub(" ", text.translate(_ASCII))
    return text.encode("ascii", "replace").decode("ascii")


def _mapping(value: Any) -> Mapping[str, Any]:
    """`value` if it is a mapping, else an empty one."""
    return value if isinstance(value, Mapping) else {}


def _json_safe(value: Any) -> Any:
    """Strict JSON: NaN/inf → null, numpy → Python, tuples → lists, unknown → str."""
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dt.datetime):
        return value.isoformat()
    if isinstance(value, Path):
        return str(value)
    return str(value)


def _utc(when: dt.datetime) -> dt.datetime:
    """An aware UTC datetime (a naive one is taken to be UTC already, as frames are)."""
    return when.replace(tzinfo=dt.UTC) if when.tzinfo is None else when.astimezone(dt.UTC)


def _parse_utc(text: Any) -> dt.datetime | None:
    """An ISO date-time string as UTC, or None."""
    if not isinstance(text, str):
        return None
    try:
        return _utc(dt.datetime.fromisoformat(text.strip().replace("Z", "+00:00")))
    except ValueError:
        return None


def _vortex_and_fpsf(data: Mapping[str, Any], cal: Mapping[str, Any]
                     ) -> tuple[tuple[float, float], float]:
    """A frame event's vortex centre and F_psf, each from the calibration when it has none."""
    vortex = _pair(data.get("vortex_center_px"))
    if math.isnan(vortex[0]):
        vortex = _pair(cal.get("vortex_center_px"))
    fpsf = _f(data.get("psf_flux_dn_per_s"))
    if math.isnan(fpsf):
        fpsf = _f(cal.get("psf_flux_dn_per_s"))
    return vortex, fpsf


def _frame_utc(frame: Frame | None) -> dt.datetime | None:
    """The frame's own start time: Frame.start_utc, else its DATE-OBS keyword."""
    if frame is None:
        return None
    if isinstance(frame.start_utc, dt.datetime):
        return _utc(frame.start_utc)
    return _parse_utc(frame.header.get("DATE-OBS") if isinstance(frame.header, Mapping)
                      else None)


def _date_obs(when: dt.datetime) -> str:
    """FITS DATE-OBS: UT, millisecond precision, no zone suffix (as the camera writes it)."""
    when = _utc(when)
    return when.strftime("%Y-%m-%dT%H:%M:%S.") + f"{when.microsecond // 1000:03d}"


def _origin(frame: Frame) -> tuple[float, float]:
    """The frame's full-frame 0-based origin; integers stay integers (SUBX0 is an integer)."""
    x0, y0 = _pair(frame.origin_px)
    return (int(x0) if x0.is_integer() else x0), (int(y0) if y0.is_integer() else y0)


def _safe_kind(kind: str) -> str:
    """A frame kind usable in a file name."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", kind)[:40] or "frame"


# --------------------------------------------------------------------------------------------
# Atomic files: temp in the same folder, fsync, hard link under a free final name, unlink.

# Out of file descriptors (EMFILE: this process; ENFILE: the system) is a passing state — a
# burst of connections the socket guard has not shed yet — never a reason to fault a sequence:
# the open is tried again, for up to EMFILE_WAIT_S, before it counts as a write failure.
EMFILE_WAIT_S = 300.0
_EMFILE_FIRST_PAUSE_S = 0.01
_EMFILE_MAX_PAUSE_S = 0.5


def _open(path: Path, flags: int, mode: int = 0o777) -> int:
    """os.open, waiting while the process (or the system) is out of file descriptors."""
    pause, waited = _EMFILE_FIRST_PAUSE_S, 0.0
    while True:
        try:
            return os.open(path, flags, mode)
        except OSError as exc:
            if exc.errno not in (errno.EMFILE, errno.ENFILE) or waited >= EMFILE_WAIT_S:
                raise
            _log.warning("archive_out_of_descriptors", path=str(path), waited_s=round(waited, 3),
                         error=errno.errorcode.get(exc.errno, str(exc.errno)), rate_limit=True)
        # the worker thread's own pause: the event loop, and the sequence with it, waits on
        # this write as on a slow disk
        time.sleep(pause)
        waited += pause
        pause = min(pause * 2, _EMFILE_MAX_PAUSE_S)


def _fsync_dir(folder: Path) -> None:
    """Make a new directory entry durable; some filesystems refuse, which costs only that."""
    try:
        fd = _open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_new(folder: Path, names: Iterable[str], write: Callable[[IO[bytes]], None]) -> Path:
    """Write a file atomically under the first name of `names` that does not exist yet.

    The content goes to `.NAME.tmp-<random>` in `folder`, is fsynced, then hard-linked to its
    final name (a link fails if the name exists, so nothing is ever overwritten) and the temp
    unlinked.  Any OSError removes the temp and raises ArchiveError; no partial file remains.
    """
    candidates = iter(names)
    first = next(candidates)
    tmp = folder / f".{first}{TMP_MARK}{secrets.token_hex(4)}"
    final = folder / first
    try:
        fd = _open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        for name in (first, *candidates):
            final = folder / name
            try:
                os.link(tmp, final)
            except FileExistsError:
                continue
            except OSError as exc:
                # a filesystem without hard links: rename, after checking the name is free
                if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP):
                    raise
                if final.exists():
                    continue
                os.rename(tmp, final)
            break
        else:
            raise FileExistsError(errno.EEXIST, "no free file name", str(final))
    except OSError as exc:
        _discard(tmp)
        raise ArchiveError(final, exc) from exc
    except BaseException:
        _discard(tmp)
        raise
    _discard(tmp)
    _fsync_dir(folder)
    return final


def _discard(path: Path) -> None:
    """Remove a temp file if it is there (one that cannot be removed is left to recover())."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        return
    except OSError as exc:
        _log.error("archive_temp_not_removed", path=str(path), error=str(exc),
                   then="recover() removes it at the next start")


def _numbered(name: str, start: int = 2) -> Iterator[str]:
    """`name`, then `stem-2.ext`, `stem-3.ext`, …: the names tried so nothing is overwritten."""
    stem, dot, ext = name.partition(".")
    yield name
    for n in range(start, start + _MAX_NAME_TRIES):
        yield f"{stem}-{n}{dot}{ext}"


def _json_bytes(doc: Any) -> bytes:
    """Indented, strict JSON with a final newline."""
    return (json.dumps(_json_safe(doc), indent=2, allow_nan=False, ensure_ascii=False)
            + "\n").encode("utf-8")


def _writer(content: bytes | memoryview) -> Callable[[IO[bytes]], None]:
    """A writer for _write_new that writes `content`."""
    def write(fh: IO[bytes]) -> None:
        fh.write(content)
    return write


# --------------------------------------------------------------------------------------------
# FITS header


def _fits_value(value: Any) -> bool | int | float | str | None:
    """A value FITS can hold in one card (finite number, bool, short ASCII string) or None."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return value if abs(value) < _INT64 else None
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, str):
        return _ascii(value)[:_FITS_STR_MAX]
    return None


def _put(header: fits.Header, key: str, value: Any, comment: str = "") -> bool:
    """Set one card if the value fits FITS, the comment cut to fit 80 columns; never raises."""
    v = _fits_value(value)
    if v is None:
        return False
    try:
        used = len(fits.Card(key, v).image.rstrip())
        room = 80 - used - 3
        text = _ascii(comment)[:room] if room > 0 else ""
        header[key] = (v, text) if text else v
    except (ValueError, TypeError, KeyError, fits.VerifyError):
        return False
    return True


def _put_pair(header: fits.Header, keys: tuple[str, str], pair: tuple[float, float],
              comment: str) -> None:
    """Two cards (x, y); NaN components are left out."""
    _put(header, keys[0], pair[0], f"{comment}, x")
    _put(header, keys[1], pair[1], f"{comment}, y")


# Known controller parameters and their keywords; others get QC + their name, if it fits.
_CONTROLLER_KEYS = {"gain_p": ("QCGAINP", "proportional gain"),
                    "gain_i": ("QCGAINI", "integral gain"),
                    "gain": ("QCGAIN", "optimisation gain"),
                    "deadband_lod": ("QCDBAND", "deadband [lambda/D_L]"),
                    "max_step_lod": ("QCMAXSTP", "max step [lambda/D_L]"),
                    "integral_limit_lod": ("QCILIM", "integral limit [lambda/D_L]"),
                    "threshold_lod": ("QCTHRESH", "convergence threshold [lambda/D_L]"),
                    "n_converged": ("QCNCONV", "frames to converge"),
                    "max_iterations": ("QCMAXIT", "max optimisation iterations")}


@dataclass
class _Sequence:
    """What the archive remembers of one sequence: small, never a frame."""

    sequence_id: str
    start: dict[str, Any] = field(default_factory=dict)
    folder: Path | None = None
    relative: str = ""
    ended: bool = False
    frames_by_kind: Counter[str] = field(default_factory=Counter)
    files: list[str] = field(default_factory=list)
    calibration: dict[str, Any] | None = None
    calibration_files: list[str] = field(default_factory=list)
    calibration_pending: bool = False
    first_frame_utc: dt.datetime | None = None
    last_frame_utc: dt.datetime | None = None
    first_start_s: float | None = None
    last_frame_number: int = 0
    telemetry_fd: int | None = None
    telemetry_rows: int = 0


class Archive:
    """Event subscriber that keeps every frame, estimate and correction on disk.

    Layout: `<root>/YYYYMMDD/NNNN/` per sequence (UT date of its first frame, the frame's own
    time; NNNN the next free number of that date), holding `NNNN_<kind>.fits` per frame,
    `telemetry.ecsv` (one row per frame), `calibration.json` (later ones `calibration-2.json`,
    …) and `summary.json` at the end.  Nothing written is ever overwritten.  All I/O runs in a
    worker thread, one event at a time; `handle` returns once the event is on disk.  A
    calibration that comes before the sequence's first frame (a reused one) is kept in memory
    and written when that frame creates the folder, so the folder's date stays the frames'.
    """

    def __init__(self, data_root: str | Path, *, instrument: str = "NIRC2",
                 plate: Plate | None = None, fsync_telemetry: bool = False) -> None:
        """Archive under `data_root` (created now), after recover()ing it.

        `instrument` fills INSTRUME when the camera does not send it (OBJECT stays empty);
        `plate` converts the outer and inner estimates to mas (the used one comes in mas).
        The root is only created here: a root that disappears later is an ArchiveError.
        """
        self.root = Path(data_root)
        self.instrument = instrument
        self.plate = plate
        self.fsync_telemetry = fsync_telemetry
        self.current_dir: Path | None = None
        self.last_files: tuple[Path, ...] = ()
        self.telemetry_path: Path | None = None
        self.summary_path: Path | None = None
        self._seq: _Sequence | None = None
        self._last_frame_utc: dt.datetime | None = None
        self._order = asyncio.Lock()       # events reach the worker in the order handed in
        self._io = threading.Lock()        # one worker at a time, even after a cancel
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ArchiveError(self.root, exc, "create") from exc
        self.recover(self.root)

    @classmethod
    def from_settings(cls, settings: Settings, **kwargs: Any) -> Archive:
        """The archive the daemon's settings describe (data root relative to the cwd)."""
        return cls(settings.daemon.data_root, instrument=settings.daemon.instrument,
                   plate=settings.plate.plate(), **kwargs)

    # ---------------------------------------------------------------------------- public

    async def handle(self, event: Event) -> None:
        """Archive one event (frame, calibration, sequence start/end); others are ignored.

        Returns when the event is on disk.  Raises ArchiveError on any OS failure, having
        removed what it had begun writing.
        """
        if event.topic not in (SEQUENCE, CALIBRATION, FRAME):
            return
        async with self._order:
            await asyncio.to_thread(self._handle_sync, event)

    async def close(self) -> None:
        """Release the open telemetry file (the daemon is shutting down)."""
        async with self._order:
            await asyncio.to_thread(self._close_sync)

    @staticmethod
    def recover(root: str | Path) -> list[Path]:
        """Make the archive under `root` complete after a crash; return what was removed.

        Removes leftover `.NAME.tmp-*` files (a write that never reached its final name) and
        cuts a telemetry table back to its last full row (only a power cut can tear one; a
        kill cannot, each row is one write).  Folders and complete files are left alone.
        """
        removed: list[Path] = []
        base = Path(root)
        try:
            dates = [d for d in base.iterdir() if _DATE_DIR_RE.match(d.name) and d.is_dir()]
        except OSError:
            return removed
        for date_dir in dates:
            try:
                folders = [d for d in date_dir.iterdir()
                           if _SEQ_DIR_RE.match(d.name) and d.is_dir()]
            except OSError as exc:
                _log.warning("archive_recover_failed", path=str(date_dir), error=str(exc))
                continue
            for folder in folders:
                removed.extend(_recover_folder(folder))
        return removed

    # ----------------------------------------------------------------------- the worker

    def _handle_sync(self, event: Event) -> None:
        """The whole of one event, in the worker thread, under the I/O lock."""
        with self._io:
            data = _mapping(event.data)
            written: list[Path] = []
            try:
                if event.topic == SEQUENCE:
                    kind = data.get("event")
                    if kind == "start":
                        self._start(data)
                    elif kind == "end":
                        written = self._end(data)
                elif event.topic == CALIBRATION:
                    written = self._calibration(data)
                elif event.topic == FRAME:
                    written = self._frame(data, event.frame)
            except ArchiveError as exc:
                _log.error("archive_write_failed", sequence_id=self._seq_id(), topic=event.topic,
                           frame_number=data.get("frame_number"), path=str(exc.path),
                           error=str(exc))
                raise
            self.last_files = tuple(written)

    def _seq_id(self) -> str | None:
        return self._seq.sequence_id if self._seq else None

    def _start(self, data: Mapping[str, Any]) -> None:
        sid = _s(data.get("sequence_id"))
        old = self._seq
        if old is not None and not old.ended:
            if old.sequence_id == sid and old.folder is None:
                old.start = dict(data)         # a repeated start before any frame
                return
            self._finish(old, {"outcome": "interrupted",
                               "reason": f"a new sequence {sid!r} started before this one ended"})
        self._seq = _Sequence(sequence_id=sid, start=dict(data))
        self.current_dir = None
        self.telemetry_path = None
        self.summary_path = None
        _log.info("archive_sequence_start", sequence_id=sid, kind=data.get("kind"))

    def _end(self, data: Mapping[str, Any]) -> list[Path]:
        seq = self._seq
        sid = data.get("sequence_id")
        if seq is None or seq.ended or (sid is not None and _s(sid) != seq.sequence_id):
            _log.warning("archive_end_unknown_sequence", sequence_id=sid,
                         current=self._seq_id())
            return []
        return self._finish(seq, data)

    def _finish(self, seq: _Sequence, end: Mapping[str, Any]) -> list[Path]:
        """Close a sequence: telemetry closed, summary written if it has a folder."""
        seq.ended = True
        self._close_telemetry(seq)
        if seq.folder is None:
            _log.info("archive_sequence_end_empty", sequence_id=seq.sequence_id)
            return []
        summary = self._summary(seq, end)
        path = _write_new(seq.folder, _numbered(SUMMARY_NAME),
                          _writer(_json_bytes(summary)))
        if seq is self._seq:
            self.summary_path = path
        _log.info("archive_sequence_end", sequence_id=seq.sequence_id, folder=str(seq.folder),
                  outcome=end.get("outcome"), frames=sum(seq.frames_by_kind.values()))
        return [path]

    def _summary(self, seq: _Sequence, end: Mapping[str, Any]) -> dict[str, Any]:
        start = seq.start
        return {
            "archive_format": ARCHIVE_FORMAT,
            "sequence_id": seq.sequence_id,
            "kind": start.get("kind"),
            "folder": seq.relative,
            "started_wall_utc": start.get("started_wall_utc"),
            "params": start.get("params", {}),
            "outcome": end.get("outcome", "unknown"),
            "reason": end.get("reason", ""),
            # who aborted, from where and why (None when the sequence was not aborted)
            "aborted_by": end.get("abort"),
            # the telescope moves of the sequence: net by kind, and the star's return
            "moves": end.get("moves"),
            "final_state": end.get("final_state"),
            "stats": end.get("stats", {}),
            "start": dict(start),
            "end": dict(end),
            "frames": sum(seq.frames_by_kind.values()),
            "frames_by_kind": dict(seq.frames_by_kind),
            "first_frame_utc": seq.first_frame_utc.isoformat() if seq.first_frame_utc else None,
            "last_frame_utc": seq.last_frame_utc.isoformat() if seq.last_frame_utc else None,
            "calibration": seq.calibration,
            "calibration_file": seq.calibration_files[-1] if seq.calibration_files else None,
            "calibration_files": list(seq.calibration_files),
            "telemetry": TELEMETRY_NAME if seq.telemetry_rows else None,
            "telemetry_rows": seq.telemetry_rows,
            "files": list(seq.files),
            "conventions": {"pixels": "full-frame, 0-based (numpy) in JSON and telemetry; "
                                      "1-based only in FITS headers",
                            "time": "the frames' own UT (DATE-OBS), not the wall clock"},
        }

    def _sequence_for(self, data: Mapping[str, Any]) -> _Sequence:
        """The open sequence this event belongs to; an unknown id opens a new one."""
        sid = data.get("sequence_id")
        seq = self._seq
        if seq is None or seq.ended or (sid is not None and _s(sid) != seq.sequence_id):
            if seq is not None and not seq.ended:
                self._finish(seq, {"outcome": "interrupted",
                                   "reason": f"events of sequence {sid!r} arrived before "
                                             f"this one ended"})
            seq = _Sequence(sequence_id=_s(sid if sid is not None else
                                           (seq.sequence_id if seq else "")))
            self._seq = seq
            self.current_dir = None
            self.telemetry_path = None
            self.summary_path = None
        return seq

    def _folder(self, seq: _Sequence, when: dt.datetime | None) -> Path:
        """The sequence's folder, created on first use: YYYYMMDD/NNNN, NNNN never reused."""
        if seq.folder is not None:
            return seq.folder
        # Only a frame without any time of its own falls back: the last frame this archive
        # saw (the same night, in the same time base), else the engine's start time.
        day = (when or self._last_frame_utc or _parse_utc(seq.start.get("started_wall_utc"))
               or dt.datetime.now(dt.UTC))
        date_dir = self.root / day.strftime("%Y%m%d")
        try:
            date_dir.mkdir(exist_ok=True)      # no parents: a vanished root is an error
            taken = [int(p.name) for p in date_dir.iterdir() if _SEQ_DIR_RE.match(p.name)]
        except OSError as exc:
            raise ArchiveError(date_dir, exc, "create") from exc
        number = max(taken, default=0) + 1
        for _ in range(_MAX_NAME_TRIES):
            folder = date_dir / f"{number:04d}"
            try:
                folder.mkdir()
            except FileExistsError:
                number += 1             # another writer took it: never share a folder
                continue
            except OSError as exc:
                raise ArchiveError(folder, exc, "create") from exc
            break
        else:
            raise ArchiveError(date_dir, OSError(errno.EEXIST, "no free sequence number"))
        _fsync_dir(date_dir)
        seq.folder = folder
        seq.relative = f"{date_dir.name}/{folder.name}"
        self.current_dir = folder
        _log.info("archive_folder", sequence_id=seq.sequence_id, folder=str(folder))
        return folder

    def _calibration(self, data: Mapping[str, Any]) -> list[Path]:
        seq = self._sequence_for(data)
        seq.calibration = _json_safe(dict(data))
        if seq.folder is None:
            # No frame yet (a reused calibration): the folder's date is its first frame's, so
            # the file is written when that frame creates the folder.
            seq.calibration_pending = True
            _log.info("archive_calibration_pending", sequence_id=seq.sequence_id)
            return []
        return [self._write_calibration(seq, seq.folder)]

    def _write_calibration(self, seq: _Sequence, folder: Path) -> Path:
        """calibration.json, or calibration-2.json, … : an older one is never overwritten."""
        doc = dict(seq.calibration or {})
        doc.setdefault("conventions", "pixel positions full-frame, 0-based (numpy)")
        path = _write_new(folder, _numbered(CALIBRATION_NAME), _writer(_json_bytes(doc)))
        seq.calibration_pending = False
        seq.calibration_files.append(path.name)
        seq.files.append(path.name)
        _log.info("archive_calibration", sequence_id=seq.sequence_id, file=path.name)
        return path

    def _frame(self, data: Mapping[str, Any], frame: Frame | None) -> list[Path]:
        """FITS first, then its telemetry row (which names the file)."""
        seq = self._sequence_for(data)
        when = _frame_utc(frame)
        folder = self._folder(seq, when)
        number = _i(data.get("frame_number"), default=seq.last_frame_number + 1)
        kind = _s(data.get("kind")) or "frame"
        log = _log.bind(sequence_id=seq.sequence_id, frame_number=number)
        written: list[Path] = []
        if seq.calibration_pending:
            written.append(self._write_calibration(seq, folder))
        file_name = ""
        if frame is not None:
            hdul = self._hdulist(frame, data, seq, number, kind)
            # encode in memory, then one plain write: a full disk is then an OSError like any
            # other (astropy's own write path turns ENOSPC/EFBIG into an AttributeError)
            encoded = io.BytesIO()
            hdul.writeto(encoded)
            del hdul                            # the encoded copy of the pixels goes now
            path = _write_new(folder, _numbered(f"{number:04d}_{_safe_kind(kind)}.fits"),
                              _writer(encoded.getbuffer()))
            del encoded
            file_name = path.name
            seq.files.append(file_name)
            written.append(path)
        seq.last_frame_number = max(seq.last_frame_number, number)
        seq.frames_by_kind[kind] += 1
        if when is not None:
            seq.first_frame_utc = seq.first_frame_utc or when
            seq.last_frame_utc = when
            self._last_frame_utc = when
        if frame is not None and seq.first_start_s is None:
            seq.first_start_s = _f(frame.start_s)
        row = self._row(data, frame, seq, number, kind, file_name, when)
        written.extend(self._append_row(seq, folder, row))
        log.debug("archive_frame", kind=kind, file=file_name)
        return written

    # ----------------------------------------------------------------------------- FITS

    def _hdulist(self, frame: Frame, data: Mapping[str, Any], seq: _Sequence, number: int,
                 kind: str) -> fits.HDUList:
        # A big-endian copy: FITS byte order, and never a write into the frame's own buffer.
        pixels = np.array(frame.pixels, dtype=">f4", copy=True)
        primary = fits.PrimaryHDU(pixels, header=self._header(frame, data, seq, number, kind))
        hdus: list[Any] = [primary]
        mask = getattr(frame, "mask", None)
        if (kind in CALIBRATION_KINDS and isinstance(mask, np.ndarray)
                and mask.shape == pixels.shape):
            bad = fits.ImageHDU(np.asarray(mask, dtype=bool).astype(np.uint8), name="BADPIX")
            bad.header["COMMENT"] = "1 = bad pixel (the camera's mask), same pixels as primary"
            hdus.append(bad)
        return fits.HDUList(hdus)

    def _header(self, frame: Frame, data: Mapping[str, Any], seq: _Sequence, number: int,
                kind: str) -> fits.Header:
        h = fits.Header()
        camera = frame.header if isinstance(frame.header, Mapping) else {}
        for key, raw in camera.items():
            # The camera's keywords, SIM* truth included, as they are; odd ones are skipped.
            if not isinstance(key, str):
                continue
            name = key.strip().upper()
            if not _KEY_RE.match(name) or name in _STRUCTURAL or _NAXIS_RE.match(name):
                continue
            value, comment = raw, ""
            if isinstance(raw, tuple) and len(raw) == 2 and isinstance(raw[1], str):
                value, comment = raw
            if name in ("COMMENT", "HISTORY"):
                if isinstance(value, str) and name == "COMMENT":
                    h.add_comment(_ascii(value)[:_FITS_STR_MAX])
                elif isinstance(value, str):
                    h.add_history(_ascii(value)[:_FITS_STR_MAX])
                continue
            _put(h, name, value, comment)
        when = _frame_utc(frame)
        if when is not None and not isinstance(camera.get("DATE-OBS"), str):
            _put(h, "DATE-OBS", _date_obs(when), "UT start of the frame")
        itime_s, coadds = _f(frame.itime_s), _i(frame.coadds)
        _put(h, "ITIME", itime_s, "integration per coadd [s]")
        _put(h, "COADDS", coadds if coadds >= 0 else None, "coadds summed")
        _put(h, "EXPTIME", itime_s * coadds if coadds >= 0 else None,
             "total integration ITIME x COADDS [s]")
        if "OBJECT" not in h:
            _put(h, "OBJECT", "", "target")
        if "INSTRUME" not in h:
            _put(h, "INSTRUME", self.instrument, "instrument")
        # 1-based FITS pixel coordinates are made here, and only here.
        x0_px, y0_px = _origin(frame)
        _put(h, "SUBX0", to_fits_px(x0_px), "sub-array origin x, full frame, 1-based")
        _put(h, "SUBY0", to_fits_px(y0_px), "sub-array origin y, full frame, 1-based")
        self._qacits_cards(h, frame, data, seq, number, kind)
        return h

    def _qacits_cards(self, h: fits.Header, frame: Frame, data: Mapping[str, Any],
                      seq: _Sequence, number: int, kind: str) -> None:
        """The QC* keywords: identity, estimate, correction, vortex, F_psf, controller."""
        cal = seq.calibration or {}
        _put(h, "QCARCHV", ARCHIVE_FORMAT, "qacitsd archive format")
        _put(h, "QCSEQID", seq.sequence_id, "sequence id")
        _put(h, "QCSEQKND", seq.start.get("kind"), "sequence kind")
        _put(h, "QCFRAME", number, "frame number in the sequence, 1-based")
        _put(h, "QCKIND", kind, "frame kind")
        _put(h, "QCPHASE", data.get("phase"), "phase")
        _put(h, "QCSTATE", data.get("state"), "daemon state")
        _put(h, "QCINDEX", _i(data.get("index"), default=0) or None, "index in its phase")

        est = _mapping(data.get("estimate"))
        lod_mas = self._lod_mas(est)
        if est:
            _put(h, "QCVALID", _b(est.get("valid")), "estimate valid")
            reason = _s(est.get("reason"))
            if reason:
                _put(h, "QCREASON", _ascii(reason)[:_REASON_MAX], "why invalid (cut)")
            _put(h, "QCSOURCE", est.get("source"), "estimator used")
        tt = _pair(est.get("tt_lod"))
        _put_pair(h, ("QCTTX", "QCTTY"), tt, "tip-tilt used [lambda/D_L]")
        tt_mas = _pair(est.get("tt_mas"))
        if math.isnan(tt_mas[0]) and lod_mas is not None:
            tt_mas = (tt[0] * lod_mas, tt[1] * lod_mas)
        _put_pair(h, ("QCTTXMAS", "QCTTYMAS"), tt_mas, "tip-tilt used [mas]")
        for keys, name, label in ((("QCOTX", "QCOTY", "QCOTXMAS", "QCOTYMAS"), "tt_outer_lod",
                                   "outer"),
                                  (("QCITX", "QCITY", "QCITXMAS", "QCITYMAS"), "tt_inner_lod",
                                   "inner")):
            value = _pair(est.get(name))
            _put_pair(h, (keys[0], keys[1]), value, f"tip-tilt {label} [lambda/D_L]")
            if lod_mas is not None:
                _put_pair(h, (keys[2], keys[3]), (value[0] * lod_mas, value[1] * lod_mas),
                          f"tip-tilt {label} [mas]")
        _put_pair(h, ("QCCTX", "QCCTY"), _pair(est.get("tt_combined_lod")),
                  "tip-tilt combined [lambda/D_L]")
        _put_pair(h, ("QCDIOX", "QCDIOY"), _pair(est.get("di_outer")), "dI outer /F_psf")
        _put_pair(h, ("QCDIIX", "QCDIIY"), _pair(est.get("di_inner")), "dI inner /F_psf")
        _put(h, "QCBADFR", _f(est.get("bad_fraction")), "bad-pixel fraction in regions")
        _put(h, "QCFLXIN", _f(est.get("flux_inner")), "inner flux /F_psf")
        _put(h, "QCFLXOUT", _f(est.get("flux_outer")), "outer flux /F_psf")

        cor = _mapping(data.get("correction"))
        if cor:
            _put(h, "QCAPPLY", _b(cor.get("applied")), "correction sent to the telescope")
            _put_pair(h, ("QCUX", "QCUY"), _pair(cor.get("u_lod")), "correction [lambda/D_L]")
            _put_pair(h, ("QCOFFX", "QCOFFY"), _pair(cor.get("offset_px")),
                      "telescope offset [detector px]")
            _put_pair(h, ("QCERRX", "QCERRY"), _pair(cor.get("error_lod")),
                      "controller error [lambda/D_L]")
            _put_pair(h, ("QCINTX", "QCINTY"), _pair(cor.get("integral_lod")),
                      "controller integral [lambda/D_L]")
            _put(h, "QCDEADB", _b(cor.get("in_deadband")), "error in the deadband")
            _put(h, "QCCLAMP", _b(cor.get("clamped")), "correction clamped")
            refused = _s(cor.get("refused"))
            if refused:
                _put(h, "QCREFUSE", _ascii(refused)[:_REASON_MAX], "offset refused (cut)")

        vortex, fpsf = _vortex_and_fpsf(data, cal)
        if not math.isnan(vortex[0]):
            x0_px, y0_px = _origin(frame)
            _put(h, "QCVCX", to_fits_px(vortex[0]), "vortex x, full frame, 1-based")
            _put(h, "QCVCY", to_fits_px(vortex[1]), "vortex y, full frame, 1-based")
            _put(h, "QCVIX", to_fits_px(vortex[0] - x0_px), "vortex x, this image, 1-based")
            _put(h, "QCVIY", to_fits_px(vortex[1] - y0_px), "vortex y, this image, 1-based")
        _put_pair(h, ("QCVCSX", "QCVCSY"), _pair(cal.get("vortex_center_sigma_px")),
                  "vortex centre sigma [px]")
        psf = _pair(cal.get("psf_position_px"))
        _put(h, "QCPSFX", to_fits_px(psf[0]), "off-axis PSF x, full frame, 1-based")
        _put(h, "QCPSFY", to_fits_px(psf[1]), "off-axis PSF y, full frame, 1-based")
        _put(h, "QCFPSF", fpsf, "F_psf [DN/s per coadd]")
        matrix = cal.get("command_matrix_px_per_lod")
        if isinstance(matrix, list | tuple) and len(matrix) == 2:
            for r, row in enumerate(matrix):
                for c, element in enumerate(_pair(row)):
                    _put(h, f"QCCM{r + 1}{c + 1}", element, "command matrix [px per lambda/D_L]")

        ctrl = _mapping(data.get("controller"))
        _put(h, "QCCTRL", ctrl.get("name"), "controller")
        for name, value in ctrl.items():
            if name == "name":
                continue
            if name == "set_point_lod":
                _put_pair(h, ("QCSPX", "QCSPY"), _pair(value), "set point [lambda/D_L]")
                continue
            key, comment = _CONTROLLER_KEYS.get(
                name, (("QC" + re.sub(r"[^A-Z0-9]", "", str(name).upper()))[:8], str(name)))
            if key not in h:
                _put(h, key, value, comment)

    def _lod_mas(self, est: Mapping[str, Any]) -> float | None:
        """mas per λ/D_L: from the plate, else from the estimate's own tt_mas / tt_lod."""
        if self.plate is not None:
            return self.plate.lod_mas
        tt, tt_mas = _pair(est.get("tt_lod")), _pair(est.get("tt_mas"))
        for lod, mas in zip(tt, tt_mas, strict=True):
            if math.isfinite(lod) and math.isfinite(mas) and abs(lod) > 1e-9:
                return mas / lod
        return None

    # ------------------------------------------------------------------------ telemetry

    def _row(self, data: Mapping[str, Any], frame: Frame | None, seq: _Sequence, number: int,
             kind: str, file_name: str, when: dt.datetime | None) -> dict[str, Any]:
        """One telemetry row: every column, missing ones NaN, "" or -1."""
        est = _mapping(data.get("estimate"))
        cor = _mapping(data.get("correction"))
        header = frame.header if frame is not None and isinstance(frame.header, Mapping) else {}
        t_s = math.nan
        if when is not None and seq.first_frame_utc is not None:
            t_s = (when - seq.first_frame_utc).total_seconds()
        elif frame is not None and seq.first_start_s is not None:
            t_s = _f(frame.start_s) - seq.first_start_s
        date_obs = header.get("DATE-OBS")
        if not isinstance(date_obs, str):
            date_obs = _date_obs(when) if when is not None else ""
        vortex, fpsf = _vortex_and_fpsf(data, seq.calibration or {})
        tt, tt_mas = _pair(est.get("tt_lod")), _pair(est.get("tt_mas"))
        outer, inner = _pair(est.get("tt_outer_lod")), _pair(est.get("tt_inner_lod"))
        combined = _pair(est.get("tt_combined_lod"))
        di_out, di_in = _pair(est.get("di_outer")), _pair(est.get("di_inner"))
        u, off = _pair(cor.get("u_lod")), _pair(cor.get("offset_px"))
        err, integral = _pair(cor.get("error_lod")), _pair(cor.get("integral_lod"))
        origin = _pair(frame.origin_px) if frame is not None else (math.nan, math.nan)
        itime_s = _f(frame.itime_s) if frame is not None else math.nan
        coadds = _i(frame.coadds) if frame is not None else -1
        return {
            "frame_number": number, "kind": kind, "phase": _s(data.get("phase")),
            "index": _i(data.get("index")), "state": _s(data.get("state")),
            "date_obs": date_obs, "t_s": t_s,
            "itime_s": itime_s, "coadds": coadds,
            "exptime_s": itime_s * coadds if coadds >= 0 else math.nan,
            "valid": _b(est.get("valid")), "reason": _s(est.get("reason")),
            "source": _s(est.get("source")),
            "tt_x_lod": tt[0], "tt_y_lod": tt[1], "tt_x_mas": tt_mas[0], "tt_y_mas": tt_mas[1],
            "tt_outer_x_lod": outer[0], "tt_outer_y_lod": outer[1],
            "tt_inner_x_lod": inner[0], "tt_inner_y_lod": inner[1],
            "tt_combined_x_lod": combined[0], "tt_combined_y_lod": combined[1],
            "di_outer_x": di_out[0], "di_outer_y": di_out[1],
            "di_inner_x": di_in[0], "di_inner_y": di_in[1],
            "bad_fraction": _f(est.get("bad_fraction")),
            "flux_inner": _f(est.get("flux_inner")), "flux_outer": _f(est.get("flux_outer")),
            "vortex_x_px": vortex[0], "vortex_y_px": vortex[1],
            "origin_x_px": origin[0], "origin_y_px": origin[1],
            "psf_flux_dn_per_s": fpsf,
            "applied": _b(cor.get("applied")), "u_x_lod": u[0], "u_y_lod": u[1],
            "offset_x_px": off[0], "offset_y_px": off[1],
            "error_x_lod": err[0], "error_y_lod": err[1],
            "integral_x_lod": integral[0], "integral_y_lod": integral[1],
            "in_deadband": _b(cor.get("in_deadband")), "clamped": _b(cor.get("clamped")),
            "refused": _s(cor.get("refused")),
            "sim_tt_x_lod": _f(header.get("SIMTTX")), "sim_tt_y_lod": _f(header.get("SIMTTY")),
            "file": file_name,
        }

    def _append_row(self, seq: _Sequence, folder: Path, row: Mapping[str, Any]) -> list[Path]:
        """Append one row with one os.write (a kill cannot tear it); created on first use."""
        written: list[Path] = []
        path = folder / TELEMETRY_NAME
        if seq.telemetry_fd is None:
            if not path.exists():
                header = _telemetry_header(seq.sequence_id, seq.relative)
                path = _write_new(folder, [TELEMETRY_NAME], _writer(header))
                written.append(path)
                seq.files.append(path.name)
            try:
                seq.telemetry_fd = _open(path, os.O_WRONLY | os.O_APPEND)
            except OSError as exc:
                raise ArchiveError(path, exc, "open") from exc
            self.telemetry_path = path
        fd = seq.telemetry_fd
        line = (" ".join(_ecsv_field(row[name], _COLUMN_DTYPES[name]) for name in _COLUMN_NAMES)
                + "\n").encode("utf-8")
        size = -1
        try:
            size = os.fstat(fd).st_size
            count = os.write(fd, line)
            if count != len(line):
                # a short write (disk full): cut the fragment so the table stays whole
                raise OSError(errno.ENOSPC, "short write to the telemetry table")
            if self.fsync_telemetry:
                os.fsync(fd)
        except OSError as exc:
            if size >= 0:
                try:
                    os.ftruncate(fd, size)
                except OSError as cut:   # the torn row stays until recover() cuts it
                    _log.error("archive_row_not_cut", path=str(path), error=str(cut),
                               then="recover() cuts the torn row at the next start")
            raise ArchiveError(path, exc) from exc
        seq.telemetry_rows += 1
        return written

    def _close_telemetry(self, seq: _Sequence) -> None:
        if seq.telemetry_fd is not None:
            try:
                os.close(seq.telemetry_fd)
            except OSError as exc:   # every row was written (and flushed) already
                _log.error("archive_telemetry_close_failed", sequence_id=seq.sequence_id,
                           error=str(exc))
            seq.telemetry_fd = None

    def _close_sync(self) -> None:
        with self._io:
            if self._seq is not None:
                self._close_telemetry(self._seq)


def _ecsv_field(value: Any, dtype: str) -> str:
    """One ECSV data field: strings always quoted ("" doubled), floats as repr (nan, inf)."""
    if dtype == "str":
        return '"' + _s(value).replace('"', '""') + '"'
    if dtype == "bool":
        return "True" if value else "False"
    if dtype == "int64":
        return str(int(value))
    return repr(float(value))


def _telemetry_header(sequence_id: str, folder: str) -> bytes:
    """The ECSV header and column-name line, made by astropy itself from an empty table."""
    table = Table(meta={"sequence_id": sequence_id, "folder": folder,
                        "archive_format": ARCHIVE_FORMAT,
                        "pixels": "positions full-frame, 0-based (numpy)",
                        "time": "the frames' own UT (DATE-OBS), not the wall clock",
                        "missing": "NaN for floats, empty (read as masked) for strings, "
                                   "-1 for integers"})
    for name, dtype, unit, description in TELEMETRY_COLUMNS:
        table[name] = Column([], dtype=dtype if dtype != "str" else "U1", unit=unit or None,
                             description=description)
    out = io.StringIO()
    table.write(out, format="ascii.ecsv")
    return out.getvalue().encode("utf-8")


def _recover_folder(folder: Path) -> list[Path]:
    """Remove temp files in one sequence folder and cut a torn telemetry row."""
    removed: list[Path] = []
    try:
        entries = list(folder.iterdir())
    except OSError as exc:
        _log.warning("archive_recover_failed", path=str(folder), error=str(exc))
        return removed
    for entry in entries:
        if _TMP_RE.match(entry.name) and entry.is_file():
            try:
                entry.unlink()
                removed.append(entry)
                _log.info("archive_recover_temp_removed", path=str(entry))
            except OSError as exc:
                _log.warning("archive_recover_failed", path=str(entry), error=str(exc))
    telemetry = folder / TELEMETRY_NAME
    try:
        with open(telemetry, "r+b") as fh:
            size = fh.seek(0, os.SEEK_END)
            if size == 0:
                return removed
            fh.seek(size - 1)
            if fh.read(1) == b"\n":
                return removed
            tail_start = max(0, size - _TAIL_BYTES)
            fh.seek(tail_start)
            cut = fh.read().rfind(b"\n")
            if cut < 0:
                # no line end in the tail: not a table this archive wrote; leave it be
                _log.warning("archive_recover_unreadable", path=str(telemetry))
                return removed
            keep = tail_start + cut + 1
            fh.truncate(keep)
            _log.warning("archive_recover_torn_row", path=str(telemetry),
                         bytes_cut=size - keep)
    except FileNotFoundError:
        pass
    except OSError as exc:
        _log.warning("archive_recover_failed", path=str(telemetry), error=str(exc))
    return removed


def verify_archive(root: str | Path) -> dict[str, Any]:
    """Read back everything under `root`: every FITS file, table and JSON must be complete.

    Returns counts and a list of problems (empty when the archive is whole); temp files left
    by an interrupted write count as problems until `Archive.recover` has removed them.
    """
    from astropy.table import Table

    problems: list[str] = []
    counts = {"folders": 0, "fits": 0, "rows": 0, "json": 0, "temp_files": 0}
    base = Path(root)
    folders = sorted(f for d in (base.iterdir() if base.is_dir() else [])
                     if _DATE_DIR_RE.match(d.name) and d.is_dir()
                     for f in d.iterdir() if _SEQ_DIR_RE.match(f.name) and f.is_dir())
    for folder in folders:
        counts["folders"] += 1
        for entry in sorted(folder.iterdir()):
            if _TMP_RE.match(entry.name):
                counts["temp_files"] += 1
                problems.append(f"{entry}: a temp file (an interrupted write)")
            elif entry.suffix == ".fits":
                try:
                    with fits.open(entry, memmap=False) as hdul:
                        hdul.verify("exception")
                        for hdu in hdul:   # reading the data finds a truncated file
                            if hdu.data is not None:
                                np.asarray(hdu.data).sum()
                        if hdul[0].data is None:
                            raise ValueError("no image data")
                    counts["fits"] += 1
                except Exception as exc:
                    problems.append(f"{entry}: unreadable FITS ({type(exc).__name__}: {exc})")
            elif entry.suffix == ".json":
                try:
                    json.loads(entry.read_text(encoding="utf-8"))
                    counts["json"] += 1
                except (OSError, ValueError) as exc:
                    problems.append(f"{entry}: unreadable JSON ({exc})")
            elif entry.name == TELEMETRY_NAME:
                try:
                    raw = entry.read_bytes()
                    if raw and not raw.endswith(b"\n"):
                        problems.append(f"{entry}: a torn last row")
                    counts["rows"] += len(Table.read(entry, format="ascii.ecsv"))
                except Exception as exc:
                    problems.append(f"{entry}: unreadable table ({type(exc).__name__}: {exc})")
    return {**counts, "problems": problems}
