"""`qacits` command: the observer's daemon commands, `watch`, and offline estimation."""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import pathlib
import re
import sys
import textwrap
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TextIO, cast

import numpy as np

from instruments.wire import is_endpoint
from qacitsd.client import (
    DEFAULT_TIMEOUT_S,
    DaemonClient,
    DaemonClientError,
    DaemonError,
    DaemonTimeout,
    DaemonUnreachable,
    TokenError,
    client_identity,
    client_token,
    curve_key_dir,
    curve_key_path,
    topic_prefix,
    user_name,
)
from qacitsd.events import MAX_REASON_CHARS

if TYPE_CHECKING:
    from rich.console import RenderableType

    from instruments.zmq_curve import CurveClient
    from qacitsd.core.plate import Plate
    from qacitsd.settings import Settings

PROG = "qacits"

# Exit codes, the same for every command and for the qacits_* observer commands.
EXIT_OK = 0
EXIT_ERROR = 1          # the daemon answered with an error reply
EXIT_USAGE = 2          # bad command line, bad KEY=VALUE, unreadable config or token
EXIT_UNREACHABLE = 3    # no acknowledgement: the daemon is down or not at that endpoint
EXIT_TIMEOUT = 4        # acknowledged, but no final reply in time: work in progress
EXIT_INTERRUPTED = 130  # Ctrl-C before the reply came (watch: Ctrl-C is its way out, 0)

EXIT_CODES_HELP = """\
exit codes:
  0    ok
  1    error reply from qacitsd (locked, illegal_transition, invalid_argument, busy, ...);
       watch --until-idle: the sequence went to fault
  2    bad usage: unknown option, malformed KEY=VALUE, unreadable --config or client token
  3    daemon unreachable: no acknowledgement within --timeout (qacitsd down or elsewhere)
  4    timeout: acknowledged, but no final reply within --timeout (work in progress;
       `qacits status` follows it)
  130  interrupted (Ctrl-C) before the reply came
"""

class CliError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


# --------------------------------------------------------------------------------------------
# FITS input (the CLI is the shell: file I/O lives here, never in the estimator)
# --------------------------------------------------------------------------------------------


def _read_fits(path: str, what: str) -> np.ndarray:
    """The first HDU holding data, as a numpy array."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise CliError(f"{what} {path}: no such file")
    try:
        from astropy.io import fits

        with fits.open(p, memmap=False) as hdul:
            for hdu in hdul:
                if hdu.data is not None:
                    data = np.asarray(hdu.data)
                    break
            else:
                raise CliError(f"{what} {path}: no image data in any HDU")
    except CliError:
        raise
    except Exception as exc:  # astropy raises OSError, ValueError, TypeError on bad files
        raise CliError(f"{what} {path}: cannot read FITS: {exc}") from exc
    if not np.issubdtype(data.dtype, np.number) or np.iscomplexobj(data):
        raise CliError(f"{what} {path}: data type {data.dtype} is not a real number type")
    return data


def _planes(data: np.ndarray, path: str, what: str) -> np.ndarray:
    """A 2-D frame or a 3-D cube as a (n, ny, nx) stack; anything else is refused."""
    squeezed = data
    while squeezed.ndim > 3 and squeezed.shape[0] == 1:
        squeezed = squeezed[0]
    if squeezed.ndim == 2:
        return squeezed[np.newaxis]
    if squeezed.ndim == 3:
        return squeezed
    raise CliError(
        f"{what} {path}: expected a 2-D frame or a 3-D cube, got shape {tuple(data.shape)}"
    )


# --------------------------------------------------------------------------------------------
# What the daemon sends is printed with its control characters escaped: a reason, a name or a
# parameter another client (or a compromised instrument) sent must not drive this terminal
# (clear the screen, move the cursor, rewrite a line) or forge a line of output.
# C0 and C1 controls, DEL, and the invisible format characters that reorder or hide text.
_UNPRINTABLE = re.compile(r"[\x00-\x1f\x7f-\x9f\u200b-\u200f\u2028-\u202e\u2060-\u2069\ufeff]")
# the same outside C0, which JSON escapes itself
_UNPRINTABLE_IN_JSON = re.compile(r"[\x7f-\x9f\u200b-\u200f\u2028-\u202e\u2060-\u2069\ufeff]")


def _escape(match: re.Match[str]) -> str:
    code = ord(match.group())
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"


def printable(value: Any) -> Any:
    """`value` (a daemon's reply or event) with every control character of every string and
    key escaped as \\xNN or \\uNNNN; other values unchanged."""
    if isinstance(value, str):
        return _UNPRINTABLE.sub(_escape, value)
    if isinstance(value, dict):
        return {printable(k): printable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [printable(v) for v in value]
    return value


def json_text(value: Any) -> str:
    """One line of JSON (NaN as null) whose strings show no control character raw."""
    text = json.dumps(finite_json(value), allow_nan=False, ensure_ascii=False)
    return _UNPRINTABLE_IN_JSON.sub(lambda m: f"\\u{ord(m.group()):04x}", text)


def finite_json(value: Any) -> Any:
    """NaN/inf become null so that the output stays valid JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    return value


# --------------------------------------------------------------------------------------------
# qacits estimate
# --------------------------------------------------------------------------------------------


def _add_estimate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "estimate",
        help="estimate tip-tilt from a coronagraphic FITS frame or cube",
        description=(
            "Differential intensities and tip-tilt of each frame of IMAGE (one result per "
            "plane of a cube). Coordinates are 0-based pixels of IMAGE's own grid, x = column, "
            "pixel centres at integers. Tip-tilt is in λ/D_L, star − vortex centre."
        ),
    )
    p.add_argument("image", metavar="IMAGE.fits", help="coronagraphic frame or cube")
    p.add_argument("--center", nargs=2, type=float, metavar=("X", "Y"), required=True,
                   help="vortex centre (fractional, 0-based pixels of IMAGE)")
    p.add_argument("--lod", type=float, metavar="PIX", required=True,
                   help="λ/D_L in pixels")
    norm = p.add_mutually_exclusive_group(required=True)
    norm.add_argument("--psf-flux", type=float, metavar="F",
                      help="normaliser F_psf in IMAGE's units and exposure")
    norm.add_argument("--psf", metavar="PSF.fits",
                      help="off-axis PSF frame (same exposure as IMAGE); F_psf from psf_flux")
    p.add_argument("--psf-at", nargs=2, type=float, metavar=("PX", "PY"),
                   help="star position in PSF.fits (0-based pixels of that frame)")
    p.add_argument("--psf-sky", metavar="PSF_SKY.fits",
                   help="sky frame for PSF.fits (same settings, star away): removes hot pixels "
                        "and the vortex glow from F_psf")
    p.add_argument("--sky", metavar="SKY.fits",
                   help="sky frame (or cube matching IMAGE) subtracted from each frame")
    p.add_argument("--mask", metavar="MASK.fits",
                   help="bad-pixel map, non-zero = bad (same shape as a frame)")
    p.add_argument("--model", metavar="MODEL.toml",
                   help="model file (default: the Keck/NIRC2 L′ model in config/models)")
    p.add_argument("--combine", choices=("outer", "combined"), default="outer",
                   help="what `tt` is: the outer estimate (Keck loop, default) or both regions")
    p.add_argument("--json", action="store_true", help="one JSON object per frame on stdout")
    p.set_defaults(func=_run_estimate)


def _run_estimate(args: argparse.Namespace) -> int:
    from qacitsd.core.estimator import differential_intensities, estimate_tiptilt, psf_flux
    from qacitsd.runtime.model_file import ModelFileError, load_model
    from qacitsd.runtime.paths import default_model_path

    if args.psf is not None and args.psf_at is None:
        raise CliError("--psf needs --psf-at PX PY (the star position in the PSF frame)")
    if args.psf is None and (args.psf_at is not None or args.psf_sky is not None):
        raise CliError("--psf-at and --psf-sky are only used with --psf")
    model_path = args.model or str(default_model_path())
    try:
        model = load_model(model_path)
    except ModelFileError as exc:
        raise CliError(str(exc)) from exc

    stack = _planes(_read_fits(args.image, "image"), args.image, "image")
    frame_shape = stack.shape[1:]

    sky_stack = None
    if args.sky is not None:
        sky_stack = _planes(_read_fits(args.sky, "sky"), args.sky, "sky")
        if sky_stack.shape[1:] != frame_shape or sky_stack.shape[0] not in (1, stack.shape[0]):
            raise CliError(
                f"sky {args.sky}: shape {tuple(sky_stack.shape)} does not match image frames "
                f"{tuple(frame_shape)} (one sky frame, or one per image plane)"
            )
    mask = None
    if args.mask is not None:
        mask_stack = _planes(_read_fits(args.mask, "mask"), args.mask, "mask")
        if mask_stack.shape != (1, *frame_shape):
            raise CliError(f"mask {args.mask}: shape {tuple(mask_stack.shape[1:])} differs "
                           f"from the image frames {tuple(frame_shape)}")
        mask = mask_stack[0] != 0

    try:
        if args.psf is not None:
            psf_stack = _planes(_read_fits(args.psf, "psf"), args.psf, "psf")
            psf_frame = psf_stack.astype(np.float64).mean(axis=0)
            if args.psf_sky is not None:
                psf_sky = _planes(_read_fits(args.psf_sky, "psf sky"), args.psf_sky, "psf sky")
                if psf_sky.shape[1:] != psf_frame.shape:
                    raise CliError(f"psf sky {args.psf_sky}: frame shape "
                                   f"{tuple(psf_sky.shape[1:])} differs from the PSF frame "
                                   f"{tuple(psf_frame.shape)}")
                psf_frame = psf_frame - psf_sky.astype(np.float64).mean(axis=0)
            fpsf = psf_flux(psf_frame, tuple(args.psf_at), args.lod,
                            radius_lod=model.psf_radius_lod,
                            sky_annulus_lod=model.psf_sky_annulus_lod)
            if not (math.isfinite(fpsf) and fpsf > 0):
                raise CliError(f"psf {args.psf}: psf_flux at {tuple(args.psf_at)} is "
                               f"{fpsf:g}, not positive")
        else:
            fpsf = float(args.psf_flux)
        results: list[dict[str, Any]] = []
        for k in range(stack.shape[0]):
            sky = None
            if sky_stack is not None:
                sky = sky_stack[0 if sky_stack.shape[0] == 1 else k]
            di = differential_intensities(
                stack[k], tuple(args.center), args.lod, fpsf, sky=sky, mask=mask,
                inner_radius_lod=model.inner_radius_lod,
                outer_radius_lod=model.outer_radius_lod,
                max_bad_fraction=model.max_bad_fraction,
            )
            est = estimate_tiptilt(di, model, combine=args.combine)
            results.append({
                "plane": k,
                "di_inner": list(di.inner),
                "di_outer": list(di.outer),
                "tt_inner": list(est.tt_inner),
                "tt_outer": list(est.tt_outer),
                "tt": list(est.tt),
                "tt_combined": list(est.tt_combined),
                "valid": est.valid,
                "bad_fraction": est.bad_fraction,
                "bad_fraction_inner": di.bad_fraction_inner,
                "bad_fraction_outer": di.bad_fraction_outer,
                "n_bad": di.n_bad,
                "inner_in_range": est.inner_in_range,
                "outer_in_range": est.outer_in_range,
                "source": est.source,
                "reason": est.reason,
                "psf_flux": fpsf,
                "center": [float(v) for v in args.center],
                "lod_px": float(args.lod),
                "model": str(model_path),
            })
    except ValueError as exc:
        raise CliError(str(exc)) from exc

    out = sys.stdout
    if args.json:
        for r in results:
            out.write(json.dumps(finite_json(r), allow_nan=False) + "\n")
    else:
        out.write(f"# model {model_path}  F_psf {fpsf:.6g}  centre ({args.center[0]:g}, "
                  f"{args.center[1]:g})  λ/D {args.lod:g} px  tt in λ/D_L\n")
        head = (f"{'plane':>5} {'dI_in_x':>9} {'dI_in_y':>9} {'dI_out_x':>9} {'dI_out_y':>9} "
                f"{'tt_in_x':>8} {'tt_in_y':>8} {'tt_out_x':>8} {'tt_out_y':>8} "
                f"{'tt_x':>8} {'tt_y':>8} {'valid':>5} {'bad':>6}")
        out.write(head + "\n")
        for r in results:
            vals = [*r["di_inner"], *r["di_outer"]]
            tts = [*r["tt_inner"], *r["tt_outer"], *r["tt"]]
            out.write(f"{r['plane']:>5} " + " ".join(f"{v:>9.5f}" for v in vals) + " "
                      + " ".join(f"{v:>8.4f}" for v in tts)
                      + f" {'yes' if r['valid'] else 'no':>5} {r['bad_fraction']:>6.3f}"
                      + (f"  {r['reason']}" if r["reason"] else "") + "\n")
    return 0



class UsageError(CliError):
    """Bad usage: a malformed command line (exit status 2)."""


# --------------------------------------------------------------------------------------------
# KEY=VALUE arguments (pure: no I/O)
# --------------------------------------------------------------------------------------------

MAX_ASSIGNMENTS = 64        # the daemon takes at most this many overrides per request
MAX_KEY_CHARS = 128
MAX_VALUE_CHARS = 4096
MAX_VALUE_DEPTH = 4         # lists in lists …: parameters are scalars and pairs
MAX_VALUE_ITEMS = 256
MAX_ABS_INT = 2**63         # beyond int64 no parameter makes sense, and JSON peers differ
_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*")


class _RefusedValueError(Exception):
    """A JSON value refused while parsing (not a ValueError: those mean "not JSON")."""


def _reject_constant(name: str) -> Any:
    raise _RefusedValueError(f"{name} is not a finite number")


def _unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _RefusedValueError(f"key {key!r} appears twice in the object")
        out[key] = value
    return out


def _check_text(text: str) -> None:
    """Refuse a string that is not Unicode text (raises _RefusedValueError)."""
    # A lone surrogate (an undecodable byte in argv, or a "\udcff" escape) cannot go on the
    # wire, which is UTF-8: refuse it here, before any token is made or socket connected.
    if not text.isascii():
        try:
            text.encode("utf-8")
        except UnicodeEncodeError:
            raise _RefusedValueError(f"{text!r} is not valid UTF-8 text") from None


def _check_value(value: Any, depth: int, budget: list[int]) -> None:
    """Refuse non-finite, huge, deeply nested, oversized or non-UTF-8 values
    (raises _RefusedValueError)."""
    budget[0] -= 1
    if budget[0] < 0:
        raise _RefusedValueError(f"more than {MAX_VALUE_ITEMS} items")
    if isinstance(value, str):
        _check_text(value)
        return
    if isinstance(value, bool) or value is None:
        return
    if isinstance(value, int):
        if abs(value) >= MAX_ABS_INT:
            raise _RefusedValueError(f"integer {value} is out of range (|n| < 2**63)")
        return
    if isinstance(value, float):
        if not math.isfinite(value):
            raise _RefusedValueError(f"{value} is not a finite number")
        return
    if depth >= MAX_VALUE_DEPTH:
        raise _RefusedValueError(f"nested deeper than {MAX_VALUE_DEPTH} levels")
    if isinstance(value, dict):
        for key in value:
            _check_text(key)
    children = value.values() if isinstance(value, dict) else value
    for child in children:
        _check_value(child, depth + 1, budget)


def parse_value(raw: str) -> Any:
    """One VALUE: a JSON literal where it parses (30, 0.25, true, [35, -35], "x"), else the
    plain string (outer); raises ValueError for empty, non-finite, huge or deep values."""
    if raw == "":
        raise ValueError("empty value (write KEY='\"\"' for an empty string)")
    if len(raw) > MAX_VALUE_CHARS:
        raise ValueError(f"value is {len(raw)} characters long (at most {MAX_VALUE_CHARS})")
    try:
        value = json.loads(raw, parse_constant=_reject_constant,
                           object_pairs_hook=_unique_pairs)
    except _RefusedValueError as exc:
        raise ValueError(str(exc)) from None
    except RecursionError:
        raise ValueError(f"nested deeper than {MAX_VALUE_DEPTH} levels") from None
    except json.JSONDecodeError:
        if _non_finite(raw):   # nan, inf, -Infinity …: numbers to Python, never to the daemon
            raise ValueError(f"{raw.strip()!r} is not a finite number") from None
        if raw.lstrip()[:1] in ("[", "{", '"'):
            # it was meant as JSON: a typo must not travel on as a string
            raise ValueError(
                f"{raw!r} is not valid JSON (a list, object or quoted string)") from None
        try:
            _check_text(raw)
        except _RefusedValueError as exc:
            raise ValueError(str(exc)) from None
        return raw
    except ValueError as exc:   # e.g. an integer with thousands of digits
        raise ValueError(f"number too large ({exc})") from None
    if isinstance(value, float) and not math.isfinite(value):   # 1e999 parses as inf
        raise ValueError(f"{raw.strip()!r} is not a finite number")
    try:
        _check_value(value, 0, [MAX_VALUE_ITEMS + 1])
    except _RefusedValueError as exc:
        raise ValueError(str(exc)) from None
    return value


def _non_finite(raw: str) -> bool:
    try:
        return not math.isfinite(float(raw))
    except ValueError:
        return False


def parse_assignments(args: Sequence[str]) -> dict[str, Any]:
    """KEY=VALUE arguments → {dotted key: value}; UsageError names the offending argument.

    Values are JSON literals where they parse and plain strings otherwise (see parse_value);
    nothing is coerced: the daemon checks every type strictly (a boolean is not a number).
    """
    if len(args) > MAX_ASSIGNMENTS:
        raise UsageError(f"{len(args)} KEY=VALUE arguments (at most {MAX_ASSIGNMENTS})")
    out: dict[str, Any] = {}
    seen: dict[str, int] = {}
    for i, arg in enumerate(args, 1):
        shown = arg if len(arg) <= 60 else arg[:57] + "..."
        where = f"argument {i} ({shown!r})"
        key, sep, raw = arg.partition("=")
        if not sep:
            raise UsageError(f"{where}: missing '=' (write KEY=VALUE, e.g. science.frames=30)")
        if not key:
            raise UsageError(f"{where}: empty key (write KEY=VALUE, e.g. science.frames=30)")
        if len(key) > MAX_KEY_CHARS or _KEY.fullmatch(key) is None:
            raise UsageError(f"{where}: {key[:MAX_KEY_CHARS]!r} is not a parameter key "
                             "(dotted names such as science.frames; `qacits show` lists them)")
        if key in seen:
            raise UsageError(f"{where}: key {key!r} given twice (also argument {seen[key]})")
        try:
            out[key] = parse_value(raw)
        except ValueError as exc:
            raise UsageError(f"{where}: {exc}") from None
        seen[key] = i
    return out


def _finite_float(text: str) -> float:
    """argparse type: a finite float (offsets in px)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _seconds(text: str) -> float:
    """argparse type: a positive finite number of seconds."""
    value = _finite_float(text)
    if value <= 0 or value > 86_400:
        raise argparse.ArgumentTypeError(f"{text!r} is not a duration in (0, 86400] s")
    return value


def _endpoint(text: str) -> str:
    """argparse type: a ZeroMQ endpoint."""
    if not is_endpoint(text) or len(text) > 1024:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an endpoint (tcp://HOST:PORT or ipc://PATH)")
    return text


# --------------------------------------------------------------------------------------------
# Rendering daemon results (every key optional: the daemon may say more or less)
# --------------------------------------------------------------------------------------------


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _pair(value: Any) -> tuple[float, float] | None:
    if isinstance(value, list | tuple) and len(value) == 2:
        x, y = _num(value[0]), _num(value[1])
        if x is not None and y is not None:
            return x, y
    return None


def _fmt_pair(p: tuple[float, float], spec: str) -> str:
    return f"({p[0]:{spec}}, {p[1]:{spec}})"


def _compact(value: Any) -> str:
    return json.dumps(finite_json(value), separators=(",", ":"), ensure_ascii=False)


def _text(value: Any, limit: int = 200) -> str:
    s = value if isinstance(value, str) else _compact(value)
    return s if len(s) <= limit else s[:limit - 3] + "..."


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _estimate_text(est: Mapping[str, Any], plate: Plate | None) -> str:
    """tt in mas and λ/D_L, validity and source of one estimate."""
    lod = _pair(est.get("tt_lod"))
    mas = _pair(est.get("tt_mas"))
    if mas is None and lod is not None and plate is not None:
        mas = (lod[0] * plate.lod_mas, lod[1] * plate.lod_mas)
    parts = []
    tt = []
    if mas is not None:
        tt.append(f"{_fmt_pair(mas, '+.2f')} mas")
    if lod is not None:
        tt.append(f"{_fmt_pair(lod, '+.4f')} λ/D_L")
    if tt:
        parts.append(" = ".join(tt))
    if est.get("valid") is True:
        parts.append("valid")
    elif est.get("valid") is False:
        parts.append("INVALID")
    if est.get("source"):
        parts.append(f"({_text(est['source'], 40)})")
    if est.get("reason"):
        parts.append(f"- {_text(est['reason'], 120)}")
    return " ".join(parts) or "-"


def _correction_text(corr: Mapping[str, Any]) -> str:
    """Whether a correction was applied, its size in λ/D_L and the offset in px."""
    parts = []
    if corr.get("applied") is True:
        parts.append("applied")
    elif corr.get("applied") is False:
        parts.append("not applied")
    u = _pair(corr.get("u_lod"))
    if u is not None:
        parts.append(f"u {_fmt_pair(u, '+.4f')} λ/D_L")
    off = _pair(corr.get("offset_px"))
    if off is not None:
        parts.append(f"offset {_fmt_pair(off, '+.3f')} px")
    if corr.get("reason"):
        parts.append(f"- {_text(corr['reason'], 120)}")
    return " ".join(parts) or "-"


def _frame_text(k: Any, of: Any) -> str | None:
    """'k of N' ('k (until stopped)' for N = 0)."""
    if _num(k) is None:
        return None
    n = _num(of)
    total = "(until stopped)" if n == 0 else f"of {int(n)}" if n is not None else ""
    return f"{int(k)} {total}".rstrip()


def _duration(seconds: Any) -> str | None:
    s = _num(seconds)
    if s is None:
        return None
    h, rem = divmod(int(s), 3600)
    m, sec = divmod(rem, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {sec:02d} s" if m else f"{s:.1f} s"


_STATUS_KEYS = ("state", "sequence_id", "kind", "phase", "frame", "last_estimate",
                "last_correction", "calibration", "fault", "data_dir", "instruments",
                "uptime_s", "controller", "lock", "moves", "transparency")


def status_lines(status: Mapping[str, Any], plate: Plate | None = None) -> list[str]:
    """The `qacits status` snapshot for people, one aspect per line."""
    rows: list[tuple[str, str]] = [("state", _text(status.get("state", "?"), 40))]
    seq = [f"{_text(status[k], 60)}" for k in ("sequence_id", "kind", "phase")
           if status.get(k) not in (None, "")]
    if seq:
        rows.append(("sequence", "  ".join(seq)))
    frame = _dict(status.get("frame"))
    text = _frame_text(frame.get("in_phase"), frame.get("of"))
    if text:
        number = _num(frame.get("number"))
        rows.append(("frame", text + (f"  (#{int(number)} of the sequence)"
                                      if number is not None else "")))
    if isinstance(status.get("last_estimate"), dict):
        rows.append(("estimate", _estimate_text(status["last_estimate"], plate)))
    if isinstance(status.get("last_correction"), dict):
        rows.append(("correction", _correction_text(status["last_correction"])))
    cal = status.get("calibration")
    if isinstance(cal, dict):
        parts = []
        centre, sigma = _pair(cal.get("vortex_center_px")), _pair(cal.get("vortex_center_sigma_px"))
        if centre is not None:
            parts.append(f"vortex centre {_fmt_pair(centre, '.3f')} px"
                         + (f" ± {_fmt_pair(sigma, '.3f')}" if sigma is not None else ""))
        flux = _num(cal.get("psf_flux_dn_per_s"))
        if flux is not None:
            parts.append(f"F_psf {flux:.4g} DN/s")
        rest = {k: v for k, v in cal.items()
                if k not in ("vortex_center_px", "vortex_center_sigma_px", "psf_flux_dn_per_s")}
        if rest:
            parts.append(_text(rest, 160))
        rows.append(("calibration", "  ".join(parts) or "-"))
    elif "calibration" in status:
        rows.append(("calibration", "none"))
    fault = status.get("fault")
    if isinstance(fault, dict):
        code = f"[{_text(fault['code'], 40)}] " if fault.get("code") else ""
        rows.append(("fault", code + _text(fault.get("reason", "?"), 160)))
    elif "fault" in status:
        rows.append(("fault", "none"))
    if status.get("data_dir"):
        rows.append(("data", _text(status["data_dir"], 200)))
    if isinstance(status.get("instruments"), dict):
        rows.append(("instruments", _instruments_text(status["instruments"])))
    if isinstance(status.get("moves"), dict):
        rows.append(("moves", _moves_text(status["moves"])))
    tr = _dict(status.get("transparency"))
    if _num(tr.get("ratio")) is not None:
        rows.append(("transparency", f"region flux {tr['ratio']:.2f} × its first frames' "
                                     "(against F_psf; far from 1: F_psf is out of date)"))
    if isinstance(status.get("lock"), dict):
        rows.append(("control", _lock_text(status["lock"])))
    uptime = _duration(status.get("uptime_s"))
    if uptime:
        rows.append(("uptime", uptime))
    if status.get("controller") is not None:
        rows.append(("controller", _text(status["controller"], 200)))
    for key, value in status.items():
        if key not in _STATUS_KEYS:
            rows.append((key, _text(value, 200)))
    width = max(12, *(len(name) for name, _ in rows))
    return [f"{name:<{width}} {value}" for name, value in rows]


def _instrument_text(value: Any) -> str:
    """An instrument's health: `ok` and how old its last answer is, or how long it has been
    down and why; the exposure in flight, overdue or not."""
    if value is True or value is False:
        return "ok" if value else "FAILED"
    if not isinstance(value, dict):
        return _text(value, 80)
    state = value.get("state")
    if state is None:   # a bare {ok, error}
        if value.get("ok") is True:
            return "ok"
        return "FAILED" + (f" ({_text(value['error'], 100)})" if value.get("error") else "")
    age = _num(value.get("last_answer_age_s", value.get("age_s")))
    if state == "ok":
        text = "ok" + (f" (answered {age:.1f} s ago)" if age is not None else "")
    elif state == "down":
        down = _num(value.get("down_for_s"))
        text = "DOWN" + (f" for {down:.0f} s" if down is not None else "")
        if value.get("error"):
            text += f" ({_text(value['error'], 100)})"
        elif age is not None:
            text += f" (last answer {age:.0f} s ago)"
    else:
        text = _text(state, 20)
    if _num(value.get("restarts")):
        text += f", restarted ×{int(value['restarts'])}"
    exposure = _dict(value.get("exposure"))
    overdue = _num(exposure.get("overdue_s", value.get("exposure_overdue_s")))
    if overdue is not None:
        text += f", exposure OVERDUE by {overdue:.0f} s"
    elif _num(exposure.get("elapsed_s")) is not None:
        expected = _num(exposure.get("expected_s"))
        text += f", exposing {exposure['elapsed_s']:.1f} s" + (
            f" of {expected:.0f} s" if expected is not None else "")
    return text


def _instruments_text(value: Any) -> str:
    """Every instrument's health on one line."""
    return "  ".join(f"{k}: {_instrument_text(v)}" for k, v in _dict(value).items()) or "-"


def _moves_text(moves: Mapping[str, Any]) -> str:
    """What the sequence did with the telescope: the net offset by kind, and whether the star
    is away from the vortex (and what brought it back, or did not)."""
    parts = []
    net = _pair(moves.get("net_px"))
    if net is not None:
        parts.append(f"net {_fmt_pair(net, '+.2f')} px since the start")
    kinds = []
    for kind, k in _dict(moves.get("by_kind")).items():
        p, n = _pair(_dict(k).get("net_px")), _num(_dict(k).get("n"))
        if p is not None:
            kinds.append(f"{kind}{f' ×{int(n)}' if n and n > 1 else ''} {_fmt_pair(p, '+.1f')}")
    if kinds:
        parts.append("(" + ", ".join(kinds[:8]) + ")")
    away = _dict(moves.get("away"))
    if away:
        off = _pair(away.get("away_px"))
        parts.append(f"STAR AWAY since the {_text(away.get('opened_by', '?'), 30)}"
                     + (f" by {_fmt_pair(off, '+.1f')} px" if off is not None else "")
                     + ": `qacits return` brings it back")
    returned = _dict(moves.get("returned"))
    if returned:
        outcome = _text(returned.get("outcome", "?"), 20)
        parts.append(f"return: {outcome}" + (f" ({_text(returned['reason'], 120)})"
                                              if returned.get("reason") else ""))
    if moves.get("restarted"):
        parts.append("the telescope restarted: these moves were lost with it")
    return "  ".join(parts) or "-"


def _lock_text(lock: Mapping[str, Any]) -> str:
    """Who holds control (the single-controller lock), for how long."""
    holder = lock.get("holder")
    if not holder:
        return "free"
    text = f"held by {_text(holder, 80)}"
    if lock.get("sequence"):
        text += " (for its sequence)"
    lease = _num(lock.get("lease_remaining_s"))
    if lease is not None:
        text += f" (lease {lease:.0f} s)"
    return text


def status_terse(status: Mapping[str, Any], plate: Plate | None = None) -> str:
    """The snapshot as one short line: state, kind, frame k/N, tt in mas, fault."""
    parts = [_text(status.get("state", "?"), 40)]
    if status.get("kind"):
        parts.append(_text(status["kind"], 40))
    frame = _dict(status.get("frame"))
    if _num(frame.get("in_phase")) is not None:
        of = _num(frame.get("of"))
        parts.append(f"{int(frame['in_phase'])}/{int(of) if of else '-'}")
    est = _dict(status.get("last_estimate"))
    mas = _pair(est.get("tt_mas"))
    lod = _pair(est.get("tt_lod"))
    if mas is None and lod is not None and plate is not None:
        mas = (lod[0] * plate.lod_mas, lod[1] * plate.lod_mas)
    if mas is not None:
        parts.append(f"tt={mas[0]:+.2f},{mas[1]:+.2f}mas")
    elif lod is not None:
        parts.append(f"tt={lod[0]:+.4f},{lod[1]:+.4f}lod")
    fault = status.get("fault")
    if isinstance(fault, dict):
        parts.append(f"fault={_text(fault.get('code') or fault.get('reason', '?'), 60)}")
    down = [k for k, v in _dict(status.get("instruments")).items()
            if isinstance(v, dict) and v.get("state") == "down"]
    if down:
        parts.append(f"DOWN={','.join(_text(k, 20) for k in down)}")
    if _dict(status.get("moves")).get("away"):
        parts.append("star=AWAY")
    return " ".join(parts)


def event_line(topic: str, data: Mapping[str, Any], plate: Plate | None = None) -> str | None:
    """One telemetry event as a short line (None for heartbeats: one a second is noise)."""
    if topic == "heartbeat":
        return None
    if topic == "state":
        why = data.get("trigger") or ""
        if data.get("reason"):
            why = f"{why}: {_text(data['reason'], 120)}" if why else _text(data["reason"], 120)
        return (f"state {_text(data.get('previous', '?'), 20)} -> {_text(data.get('state'), 20)}"
                + (f" ({why})" if why else ""))
    if topic in ("frame", "estimate", "correction"):
        # `index` counts the phase's frames from 1, like the snapshot's frame.in_phase
        where = "frame " + (_frame_text(data.get("index"), data.get("of")) or "?")
        kind = f" {_text(data['kind'], 20)}" if data.get("kind") else ""
        parts = [f"{topic:<10} {where}{kind}"]
        if isinstance(data.get("estimate"), dict):
            parts.append(f"tt {_estimate_text(data['estimate'], plate)}")
        if isinstance(data.get("correction"), dict):
            parts.append(f"correction {_correction_text(data['correction'])}")
        return "  ".join(parts)
    if topic == "fault":
        code = f"[{_text(data['code'], 40)}] " if data.get("code") else ""
        return f"FAULT {code}{_text(data.get('reason', '?'), 200)}"
    if topic == "health":
        return (f"health     {_text(data.get('instrument', '?'), 20)} "
                f"{_text(data.get('previous', '?'), 10)} -> {_instrument_text(dict(data))}")
    if topic == "sequence":
        extra = {k: v for k, v in data.items() if k not in ("event", "sequence_id", "kind")}
        return (f"sequence {_text(data.get('sequence_id', '?'), 40)} "
                f"{_text(data.get('event', '?'), 20)}"
                + (f" {_text(data['kind'], 20)}" if data.get("kind") else "")
                + (f" {_text(extra, 160)}" if extra else ""))
    return f"{topic:<10} {_text(dict(data), 200)}"


def _sequence_started(r: Mapping[str, Any]) -> list[str]:
    seq = _text(r.get("sequence_id", "?"), 60)
    return [f"sequence {seq} accepted; state {_text(r.get('state', '?'), 20)} "
            "(follow it with `qacits watch` or `qacits status`)"]


def _state_only(r: Mapping[str, Any]) -> list[str]:
    return [f"state {_text(r.get('state', '?'), 40)}"]


def _params_lines(r: Mapping[str, Any]) -> list[str]:
    params = _dict(r.get("params"))
    if not params:
        return ["(no parameters)"]
    return [f"{k} = {_compact(v)}" for k, v in sorted(params.items())]


def _params_terse(r: Mapping[str, Any]) -> list[str]:
    params = _dict(r.get("params"))
    if len(params) == 1:
        return [_compact(next(iter(params.values())))]
    return [f"{k}={_compact(v)}" for k, v in sorted(params.items())]


def _modified_lines(r: Mapping[str, Any]) -> list[str]:
    params = _dict(r.get("params"))
    if not params:
        return ["nothing changed"]
    return [f"set {k} = {_compact(v)}" for k, v in sorted(params.items())]


def _offset_lines(r: Mapping[str, Any]) -> list[str]:
    off = _pair(r.get("offset_px"))
    rest = {k: v for k, v in r.items() if k != "offset_px"}
    head = f"offset {_fmt_pair(off, '+.3f')} px" if off is not None else "offset sent"
    return [head + (f"  {_text(rest, 160)}" if rest else "")]


def _offset_terse(r: Mapping[str, Any]) -> list[str]:
    off = _pair(r.get("offset_px"))
    return [f"{off[0]:+.3f},{off[1]:+.3f}" if off is not None else "ok"]


def _ping_lines(r: Mapping[str, Any]) -> list[str]:
    return [f"{_text(r.get('server', 'qacitsd'), 40)} {_text(r.get('version', '?'), 40)} "
            f"pid {_text(r.get('pid', '?'), 20)}: state {_text(r.get('state', '?'), 40)}"]


# --------------------------------------------------------------------------------------------
# qacits watch: what the telemetry says, live
# --------------------------------------------------------------------------------------------

_STATE_STYLE = {"idle": "dim", "calibrating": "cyan", "optimizing": "yellow",
                "science": "green", "pausing": "magenta", "paused": "magenta",
                "stopping": "magenta", "aborting": "red", "fault": "bold red"}
# what --until-idle needs whatever the observer asked to see
_UNTIL_IDLE_TOPICS = ("state", "sequence", "fault", "heartbeat")


class WatchView:
    """What `watch` knows: the status snapshot, updated by each telemetry event."""

    def __init__(self, *, plate: Plate | None = None, heartbeat_s: float = 1.0,
                 endpoint: str = "") -> None:
        self.plate = plate
        self.heartbeat_s = heartbeat_s
        self.endpoint = endpoint
        self.state: str | None = None
        self.sequence_id: Any = None
        self.kind: Any = None
        self.phase: Any = None
        self.k: int | None = None
        self.of: int | None = None
        self.estimate: dict[str, Any] | None = None
        self.correction: dict[str, Any] | None = None
        self.fault: dict[str, Any] | None = None
        self.last_offset: dict[str, Any] | None = None
        self.instruments: dict[str, Any] = {}
        self.sequence_ended = False
        self.heartbeat_at: float | None = None   # monotonic time of the last heartbeat
        self.events = 0

    def apply_status(self, status: Mapping[str, Any]) -> None:
        """Start from the daemon's snapshot (a late subscriber's view of the past)."""
        if isinstance(status.get("state"), str):
            self.state = status["state"]
        for name in ("sequence_id", "kind", "phase"):
            if status.get(name) is not None:
                setattr(self, name, status[name])
        frame = _dict(status.get("frame"))
        k, of = _num(frame.get("in_phase")), _num(frame.get("of"))
        self.k = int(k) if k is not None else self.k
        self.of = int(of) if of is not None else self.of
        if isinstance(status.get("last_estimate"), dict):
            self.estimate = status["last_estimate"]
        if isinstance(status.get("last_correction"), dict):
            self.correction = status["last_correction"]
        self.fault = status["fault"] if isinstance(status.get("fault"), dict) else self.fault
        self.instruments = dict(_dict(status.get("instruments"))) or self.instruments

    def apply(self, topic: str, data: Mapping[str, Any]) -> None:
        """Take one telemetry event."""
        self.events += 1
        if isinstance(data.get("state"), str) and topic in ("state", "heartbeat", "fault"):
            self.state = data["state"]
        if topic == "state" and data.get("state") == "fault" and self.fault is None:
            self.fault = {"reason": data.get("reason") or data.get("trigger") or "?"}
        if topic == "heartbeat":
            self.heartbeat_at = time.monotonic()
            self.instruments = dict(_dict(data.get("instruments"))) or self.instruments
        elif topic == "health" and isinstance(data.get("instrument"), str):
            self.instruments[data["instrument"]] = dict(data)
        elif topic in ("frame", "estimate", "correction"):
            for name in ("sequence_id", "kind", "phase"):
                if data.get(name) is not None:
                    setattr(self, name, data[name])
            index, of = _num(data.get("index")), _num(data.get("of"))
            if index is not None:
                self.k = int(index)   # counts the phase's frames from 1, like in_phase
            if of is not None:
                self.of = int(of)
            if isinstance(data.get("estimate"), dict):
                self.estimate = data["estimate"]
            if isinstance(data.get("correction"), dict):
                self.correction = data["correction"]
        elif topic == "fault":
            self.fault = dict(data)
        elif topic == "sequence":
            if data.get("event") == "start":
                self.sequence_ended = False
                self.fault = None
                self.sequence_id = data.get("sequence_id", self.sequence_id)
                self.kind = data.get("kind", self.kind)
                self.k = None
            elif data.get("event") == "end":
                self.sequence_ended = True
        elif topic == "offset":
            self.last_offset = dict(data)

    def finished(self) -> int | None:
        """For --until-idle: EXIT_OK once idle or the sequence ended, EXIT_ERROR in fault."""
        if self.state == "fault":
            return EXIT_ERROR
        if self.state == "idle" or self.sequence_ended:
            return EXIT_OK
        return None

    def heartbeat_age_s(self) -> float | None:
        """Seconds since the last heartbeat arrived (this host's clock)."""
        return None if self.heartbeat_at is None else time.monotonic() - self.heartbeat_at

    def render(self) -> RenderableType:
        """The live panel (rich)."""
        from rich.panel import Panel
        from rich.progress_bar import ProgressBar
        from rich.table import Table
        from rich.text import Text

        grid = Table.grid(padding=(0, 2))
        grid.add_column(style="bold", no_wrap=True)
        grid.add_column()
        state = self.state or "?"
        grid.add_row("state", Text(state, style=_STATE_STYLE.get(state, "")))
        seq = "  ".join(_text(v, 60) for v in (self.sequence_id, self.kind, self.phase)
                        if v not in (None, ""))
        # every cell from the daemon is a Text: a plain str would be read as rich markup
        grid.add_row("sequence", Text(seq or "-"))
        if self.k is not None:
            label = _frame_text(self.k, self.of) or ""
            if self.of:
                bar = Table.grid(padding=(0, 2))
                bar.add_row(ProgressBar(total=self.of, completed=min(self.k, self.of),
                                        width=30), Text(label))
                grid.add_row("frame", bar)
            else:
                grid.add_row("frame", Text(label))
        grid.add_row("estimate", Text(_estimate_text(self.estimate, self.plate)
                                      if self.estimate is not None else "-"))
        if self.estimate is not None:
            for name, key in (("  outer", "tt_outer_lod"), ("  inner", "tt_inner_lod")):
                p = _pair(self.estimate.get(key))
                if p is not None:
                    grid.add_row(name, f"{_fmt_pair(p, '+.4f')} λ/D_L")
        grid.add_row("correction", Text(_correction_text(self.correction)
                                        if self.correction is not None else "-"))
        if self.last_offset is not None:
            grid.add_row("offset", Text(_text(self.last_offset, 160)))
        if self.instruments:
            down = any(isinstance(v, dict) and v.get("state") == "down"
                       for v in self.instruments.values())
            grid.add_row("instruments", Text(_instruments_text(self.instruments),
                                             style="bold red" if down else ""))
        if self.fault is not None:
            code = f"[{_text(self.fault['code'], 40)}] " if self.fault.get("code") else ""
            grid.add_row("fault", Text(code + _text(self.fault.get("reason", "?"), 200),
                                       style="bold red" if state == "fault" else "red"))
        age = self.heartbeat_age_s()
        if age is None:
            beat = Text("no heartbeat yet", style="yellow")
        else:
            stale = age > 3 * self.heartbeat_s
            beat = Text(f"{age:.1f} s ago" + ("  (daemon silent?)" if stale else ""),
                        style="bold red" if stale else "")
        grid.add_row("heartbeat", beat)
        return Panel(grid, title=f"qacits watch  {self.endpoint}", subtitle="Ctrl-C to leave",
                     title_align="left")


class _WatchOutput:
    """Where `watch` writes: JSON lines, short lines, or the live rich panel."""

    def __init__(self, args: argparse.Namespace, view: WatchView,
                 wanted: set[str] | None) -> None:
        self.args = args
        self.view = view
        self.wanted = wanted
        self.live: Any = None
        self.mode = ("json" if args.json else "lines" if args.terse or not sys.stdout.isatty()
                     else "live")

    def __enter__(self) -> _WatchOutput:
        if self.mode == "live":
            from rich.console import Console
            from rich.live import Live

            self.live = Live(console=Console(file=sys.stdout), get_renderable=self.view.render,
                             refresh_per_second=4)
            self.live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.live is not None:
            self.live.__exit__(None, None, None)

    def _write(self, line: str) -> None:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()   # a pipe is block-buffered: whoever reads us wants each event now

    def status(self, snapshot: Mapping[str, Any]) -> None:
        if self.mode == "json":
            self._write(json_text({"topic": "status", "data": dict(snapshot)}))
        elif self.mode == "lines":
            self._write("status     " + status_terse(snapshot, self.view.plate))

    def event(self, topic: str, data: Mapping[str, Any]) -> None:
        if self.wanted is not None and topic not in self.wanted:
            return
        if self.mode == "json":
            self._write(json_text({"topic": topic, "data": dict(data)}))
        elif self.mode == "lines":
            if self.wanted is None and topic in ("estimate", "correction"):
                return   # the frame event that follows carries both: one line per frame
            line = event_line(topic, data, self.view.plate)
            if line is not None:
                self._write(line)
        elif self.live is not None:
            self.live.refresh()


async def _watch(args: argparse.Namespace, target: _Target, token: str) -> int:
    wanted = set(args.topic) if args.topic else None
    topics = None
    if wanted is not None:
        topics = sorted(wanted | set(_UNTIL_IDLE_TOPICS)) if args.until_idle else sorted(wanted)
    client = DaemonClient(target.endpoint, token=token, timeout_s=args.timeout,
                          telemetry_endpoint=target.telemetry, curve=target.curve)
    # subscribe before asking for the snapshot: nothing that happens in between is missed
    sub = client.subscribe(topics)
    view = WatchView(plate=target.plate, heartbeat_s=target.heartbeat_s,
                     endpoint=target.telemetry)
    # a daemon publishes a heartbeat every heartbeat_s: this much silence means it is gone
    silence_s = max(args.timeout, 5 * target.heartbeat_s)
    # people's views get escaped strings; --json escapes in its own way (json_text)
    shown = (lambda data: data) if args.json else printable
    try:
        snapshot = shown(await client.request("status"))
        view.apply_status(snapshot)
        with _WatchOutput(args, view, wanted) as out:
            out.status(snapshot)
            while True:
                code = view.finished() if args.until_idle else None
                if code is not None:
                    if code == EXIT_ERROR:
                        fault = view.fault or {}
                        sys.stderr.write(f"{args.label}: sequence in fault: "
                                         f"{_text(fault.get('reason', '?'), 200)}\n")
                    return code
                item = await sub.next(silence_s if args.until_idle else None)
                if item is None:
                    raise DaemonUnreachable(
                        f"no telemetry from {target.telemetry} for {silence_s:g} s "
                        "(daemon down, or --telemetry points elsewhere)",
                        endpoint=target.telemetry, command="watch")
                topic, data = item
                data = shown(data)
                view.apply(topic, data)
                out.event(topic, data)
    finally:
        sub.close()
        client.close()


# --------------------------------------------------------------------------------------------
# Daemon commands: the shared runner
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Target:
    """Where the daemon is, and what this host's config says about it."""

    endpoint: str
    telemetry: str
    heartbeat_s: float = 1.0
    plate: Plate | None = None
    curve: CurveClient | None = None   # the daemon serves CurveZMQ


def _load_settings(path: str | None) -> Settings:
    """The daemon's config: --config, else the default file, else the built-in defaults."""
    from qacitsd.runtime.paths import ConfigNotFoundError, config_dir
    from qacitsd.settings import Settings, SettingsError, load_settings

    try:
        if path is not None:
            return load_settings(path)
        try:
            default = config_dir() / "qacitsd.toml"
        except ConfigNotFoundError:
            return Settings.model_validate({})
        # a missing default file is fine (the built-in defaults are the file's); a broken
        # one is not: the daemon would refuse it too
        return load_settings(default) if default.is_file() else Settings.model_validate({})
    except SettingsError as exc:
        raise UsageError(f"config: {exc}") from None


def _target(args: argparse.Namespace, *, telemetry: bool = False) -> _Target:
    """The endpoints: the options, else the config (read only when it is needed or named)."""
    server_key = getattr(args, "server_key", None)
    if (args.config is None and args.endpoint is not None
            and not (telemetry and args.telemetry is None)):
        return _Target(args.endpoint, args.telemetry or "",
                       curve=_curve(args, server_key) if server_key else None)
    daemon_settings = _load_settings(args.config)
    daemon, auth = daemon_settings.daemon, daemon_settings.auth
    server_key = server_key or (auth.public_key_file if auth.curve else None)
    if auth.curve and not server_key:
        raise UsageError("the daemon serves CURVE ([auth] curve = true) but its public key is "
                         "not known: set [auth] public_key_file or give --server-key")
    return _Target(args.endpoint or daemon.command_endpoint,
                   args.telemetry or daemon.telemetry_endpoint,
                   heartbeat_s=daemon.heartbeat_s, plate=daemon_settings.plate.plate(),
                   curve=_curve(args, server_key) if server_key else None)


def _curve(args: argparse.Namespace, server_key: str) -> CurveClient:
    """This client's key pair and the daemon's public key, or a UsageError saying what is
    missing and how to make it."""
    from instruments.zmq_curve import CurveClient, CurveError, load_keypair, load_public_key

    key = getattr(args, "curve_key", None) or str(curve_key_path())
    try:
        server_public = load_public_key(server_key)
    except CurveError as exc:
        raise UsageError(f"daemon key: {exc}") from None
    if not pathlib.Path(key).expanduser().is_file():
        raise UsageError(f"the daemon serves CURVE and this client has no key {key}: make one "
                         f"with `{PROG} keys` and have its .key file put in the daemon's "
                         "allowed_clients_dir")
    try:
        return CurveClient(load_keypair(key), server_public)
    except CurveError as exc:
        raise UsageError(f"client key: {exc}") from None


def _token() -> str:
    try:
        return client_token()
    except (TokenError, OSError) as exc:
        raise UsageError(f"client token: {exc}") from None


class _StderrProxy:
    """Writes to whatever sys.stderr is at the time (tests swap it; logs must follow)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()


def _configure_logs(verbose: bool) -> None:
    """Wire logs (re-sends, rebuilds) only with --verbose: the command reports what matters."""
    from qacitsd.runtime.logs import configure_logging

    configure_logging("debug" if verbose else "error", stream=cast(TextIO, _StderrProxy()))


async def _request(target: _Target, token: str, command: str, wire_args: dict[str, Any],
                   timeout_s: float) -> dict[str, Any]:
    client = DaemonClient(target.endpoint, token=token, timeout_s=timeout_s, curve=target.curve)
    try:
        return await client.request(command, wire_args)
    finally:
        client.close()


def _emit_json(obj: Any) -> None:
    sys.stdout.write(json_text(obj) + "\n")
    sys.stdout.flush()


def _emit_lines(lines: Sequence[str]) -> None:
    for line in lines:
        sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _run_daemon_command(args: argparse.Namespace) -> int:
    spec = DAEMON_COMMANDS[args.command]
    # the command line is checked first: a bad one sends nothing and needs no daemon
    wire_args = spec.wire_args(args)
    if args.json and args.terse:
        raise UsageError("--json and --terse exclude each other")
    target = _target(args)
    token = _token()
    _configure_logs(args.verbose)
    try:
        result = asyncio.run(_request(target, token, spec.wire, wire_args, args.timeout))
    except ValueError as exc:   # an endpoint libzmq cannot use
        raise UsageError(str(exc)) from None
    if args.json:
        _emit_json(result)
    elif args.terse:
        _emit_lines(spec.terse(printable(result), target))
    else:
        _emit_lines(spec.human(printable(result), target))
    return EXIT_OK


def _run_watch(args: argparse.Namespace) -> int:
    if args.json and args.terse:
        raise UsageError("--json and --terse exclude each other")
    try:
        for topic in args.topic or []:
            topic_prefix(topic)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    target = _target(args, telemetry=True)
    token = _token()
    _configure_logs(args.verbose)
    try:
        return asyncio.run(_watch(args, target, token))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


# --------------------------------------------------------------------------------------------
# Daemon commands: what each one sends and shows
# --------------------------------------------------------------------------------------------

Lines = Callable[[Mapping[str, Any], _Target], list[str]]


@dataclass(frozen=True)
class DaemonCommand:
    """One `qacits` daemon command: its arguments, its request, and how its result reads."""

    name: str
    wire: str
    summary: str
    description: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    wire_args: Callable[[argparse.Namespace], dict[str, Any]]
    human: Lines
    terse: Lines


def _no_arguments(p: argparse.ArgumentParser) -> None:
    del p


def _assignments_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("assignments", nargs="*", metavar="KEY=VALUE",
                   help="sequence parameters for this run, e.g. science.frames=60 "
                        "science.gain_p=0.25 estimator=combined (`qacits show` lists them)")


def _params(args: argparse.Namespace) -> dict[str, Any]:
    return {"params": parse_assignments(args.assignments)}


def _abort_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("reason", nargs="*", help="why (logged and published); default: who aborted")
    p.add_argument("--leave", action="store_true",
                   help="leave the star where it is (by default the nods that took it away "
                        "from the vortex are undone)")


def _abort_wire(args: argparse.Namespace) -> dict[str, Any]:
    try:
        reason = " ".join(args.reason).strip() or f"abort by {client_identity()}"
    except TokenError as exc:   # a $QACITS_OBSERVER that is not a name
        raise UsageError(f"client token: {exc}") from None
    # the daemon's own limit: a longer reason would only come back as invalid_argument
    if len(reason) > MAX_REASON_CHARS:
        raise UsageError(f"reason is {len(reason)} characters long (at most "
                         f"{MAX_REASON_CHARS})")
    try:
        _check_text(reason)
    except _RefusedValueError as exc:
        raise UsageError(f"reason: {exc}") from None
    return {"reason": reason, "leave": True} if args.leave else {"reason": reason}


def _abort_lines(r: Mapping[str, Any]) -> list[str]:
    lines = _state_only(r)
    away = _dict(r.get("away"))
    if r.get("star") == "left where it is":
        lines.append("the star is left where it is (--leave)")
    elif away:
        lines.append(f"the star returns to {_text(away.get('anchor_px'), 40)} px, where it was "
                     f"before the {_text(away.get('opened_by', '?'), 30)}")
    return lines


def _return_lines(r: Mapping[str, Any]) -> list[str]:
    off, pos = _pair(r.get("offset_px")), _pair(r.get("position_px"))
    head = f"returned to {_text(r.get('target', '?'), 80)}"
    if off is not None:
        head += f": offset {_fmt_pair(off, '+.2f')} px"
    if pos is not None:
        head += f", telescope at {_fmt_pair(pos, '+.2f')} px"
    return [head]


def _show_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("key", nargs="?", metavar="KEY",
                   help="one dotted parameter key (default: every parameter)")


def _show_wire(args: argparse.Namespace) -> dict[str, Any]:
    if args.key is not None and (len(args.key) > MAX_KEY_CHARS
                                 or _KEY.fullmatch(args.key) is None):
        raise UsageError(f"{args.key[:MAX_KEY_CHARS]!r} is not a parameter key "
                         "(dotted names such as science.frames)")
    return {"key": args.key}


def _modify_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("assignments", nargs="+", metavar="KEY=VALUE",
                   help="new defaults, e.g. science.gain_p=0.25 optimization.n_converged=3")


def _offset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("dx_px", type=_finite_float, metavar="DX", help="detector px along x")
    p.add_argument("dy_px", type=_finite_float, metavar="DY", help="detector px along y")


def _offset_wire(args: argparse.Namespace) -> dict[str, Any]:
    return {"dx_px": args.dx_px, "dy_px": args.dy_px}


def _unlock_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="operators only ([auth] operators): take the lock from whoever holds "
                        "it; a running sequence goes on under you (logged with both names)")


def _unlock_wire(args: argparse.Namespace) -> dict[str, Any]:
    return {"force": bool(args.force)}


def _unlock_lines(r: Mapping[str, Any]) -> list[str]:
    released, holder = r.get("released"), r.get("holder")
    if holder:
        was = f" (was held by {_text(released, 80)})" if released else ""
        return [f"control handed to {_text(holder, 80)}{was}"]
    return [f"released (was held by {_text(released, 80)})" if released else "was not held"]


def _nothing(args: argparse.Namespace) -> dict[str, Any]:
    del args
    return {}


def _plain(render: Callable[[Mapping[str, Any]], list[str]]) -> Lines:
    return lambda result, target: render(result)


def _state_terse(result: Mapping[str, Any], target: _Target) -> list[str]:
    return [_text(result.get("state", "?"), 40)]


def _started_terse(result: Mapping[str, Any], target: _Target) -> list[str]:
    return [f"{_text(result.get('sequence_id', '?'), 60)} {_text(result.get('state', '?'), 40)}"]


_COMMANDS = [
    DaemonCommand("start", "start", "start a sequence: calibration, optimisation, science",
                  "Start an observing sequence (calibration, optimisation, science) with the "
                  "daemon's parameters, overridden for this run by KEY=VALUE.",
                  _assignments_arg, _params, _plain(_sequence_started), _started_terse),
    DaemonCommand("stop", "stop", "finish the current frame, then end the sequence",
                  "Stop the sequence at the next frame boundary and clean up.",
                  _no_arguments, _nothing, _plain(_state_only), _state_terse),
    DaemonCommand("pause", "pause", "pause at the next frame boundary",
                  "Pause the sequence at the next frame boundary (no corrections meanwhile).",
                  _no_arguments, _nothing, _plain(_state_only), _state_terse),
    DaemonCommand("resume", "resume", "resume a paused sequence (from fault: re-optimise)",
                  "Resume a paused sequence; from fault, optimisation runs again first.",
                  _no_arguments, _nothing, _plain(_state_only), _state_terse),
    DaemonCommand("abort", "abort", "abort at once (the exposure in flight is cancelled)",
                  "Abort the sequence at once; always accepted, answered at once, and logged "
                  "with REASON, who and where from (in summary.json too). No telescope move is "
                  "sent from then on but one: the nods that took the star away from the "
                  "vortex are undone, unless --leave.",
                  _abort_args, _abort_wire, _plain(_abort_lines), _state_terse),
    DaemonCommand("status", "status", "the daemon's state, frame, estimate, fault",
                  "Show the daemon's snapshot: state, sequence, frame k of N, the last "
                  "estimate (mas and λ/D_L) and correction, calibration, fault.",
                  _no_arguments, _nothing,
                  lambda r, t: status_lines(r, t.plate),
                  lambda r, t: [status_terse(r, t.plate)]),
    DaemonCommand("show", "get", "show sequence parameters (all, or KEY)",
                  "Show the daemon's sequence parameters as KEY = VALUE (JSON values).",
                  _show_args, _show_wire, _plain(_params_lines), _plain(_params_terse)),
    DaemonCommand("modify", "set", "change sequence parameters (KEY=VALUE ...)",
                  "Change the daemon's sequence parameters; the daemon validates each one "
                  "(type, range) and names the key it refuses.",
                  _modify_args, _params, _plain(_modified_lines), _plain(_params_terse)),
    DaemonCommand("calibrate", "calibrate", "run the calibration step alone",
                  "Run the sequence's calibration alone (skies, off-axis PSF, glow fit, "
                  "offset onto the vortex), with KEY=VALUE overrides.",
                  _assignments_arg, _params, _plain(_sequence_started), _started_terse),
    DaemonCommand("calibrate-matrix", "calibrate_matrix", "measure the command matrix",
                  "Measure the 2x2 command matrix (offsets of ±step along x and y), with "
                  "KEY=VALUE overrides such as matrix.step_lod=0.3.",
                  _assignments_arg, _params, _plain(_sequence_started), _started_terse),
    DaemonCommand("offset", "offset", "move the telescope by DX DY detector px",
                  "Offset the telescope by DX DY detector pixels (relative; moves the star "
                  "image by about that much on the detector).",
                  _offset_args, _offset_wire, _plain(_offset_lines), _plain(_offset_terse)),
    DaemonCommand("return", "return", "take the star back to the last converged position",
                  "Take the star back to the last sequence's converged position (or, if it "
                  "never converged, to where it was before that sequence's first move): "
                  "beyond the manual offset's limit, within safety.max_nod_px. Refused after "
                  "a telescope restart, and while a sequence runs or is paused.",
                  _no_arguments, _nothing, _plain(_return_lines), _plain(_offset_terse)),
    DaemonCommand("unlock", "unlock", "release the control lock (--force: another's)",
                  "Release the single-controller lock held by this observer; with --force, "
                  "an operator ([auth] operators) takes it from whoever holds it (logged "
                  "with both names).",
                  _unlock_args, _unlock_wire, _plain(_unlock_lines), _plain(_unlock_lines)),
    DaemonCommand("ping", "ping", "is the daemon there?",
                  "Ask the daemon who it is: version, pid, state.",
                  _no_arguments, _nothing, _plain(_ping_lines), _state_terse),
]
DAEMON_COMMANDS: dict[str, DaemonCommand] = {c.name: c for c in _COMMANDS}


def _add_watch_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--until-idle", action="store_true",
                   help="exit when the sequence ends (0), or goes to fault (1); at once if "
                        "the daemon is idle already")
    p.add_argument("--topic", action="append", metavar="TOPIC",
                   help="only these telemetry topics (state, frame, estimate, correction, "
                        "fault, sequence, calibration, offset, heartbeat); repeatable")


WATCH_SUMMARY = "live view of the telemetry (Ctrl-C to leave)"
WATCH_DESCRIPTION = (
    "Live view of the daemon: state, frame k of N with a progress bar, the last estimate in "
    "mas and λ/D_L, the last correction, faults, and the heartbeat's age. With --json, one "
    'JSON object per line: first {"topic": "status", "data": snapshot}, then {"topic", '
    '"data"} per telemetry event. Without a terminal (or with --terse), one line per event.')


# --------------------------------------------------------------------------------------------
# Parser and entry point
# --------------------------------------------------------------------------------------------

# Sub-commands that are not daemon requests add themselves here.
KEYS_DESCRIPTION = (
    "Make this user's CurveZMQ key pair for a daemon that serves CURVE ([auth] curve = true): "
    "NAME.key (public) and NAME.key_secret (mode 0600).  Copy NAME.key into the daemon's "
    "allowed_clients_dir; the daemon admits it at the next connection, without a restart.  "
    "An existing pair is never overwritten.")


def _add_keys(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="make this user's CURVE key pair",
                       description=_wrap(KEYS_DESCRIPTION))
    p.add_argument("--dir", metavar="DIR", default=None,
                   help="where to write them (default ~/.config/qacits/curve)")
    p.add_argument("--name", metavar="NAME", default=None,
                   help="the key's name (default: the user name)")
    p.add_argument("--json", action="store_true", help="the two paths as a JSON object")
    p.set_defaults(func=_run_keys, label=f"{PROG} keys")


def _run_keys(args: argparse.Namespace) -> int:
    from instruments.zmq_curve import CurveError, create_keypair

    directory = pathlib.Path(args.dir).expanduser() if args.dir else curve_key_dir()
    try:
        public, secret = create_keypair(directory, args.name or user_name())
    except (CurveError, OSError) as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        _emit_json({"public_key_file": str(public), "secret_key_file": str(secret)})
    else:
        _emit_lines([f"public key  {public}   (copy into the daemon's allowed_clients_dir)",
                     f"secret key  {secret}   (mode 0600; stays here)"])
    return EXIT_OK


SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_estimate,
    _add_keys,
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        # One line, like every other failure of the command, plus the usage hint.
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _wrap(text: str) -> str:
    """A description for the raw help formatter (which keeps the epilog's layout)."""
    return textwrap.fill(text, 88)


def _global_options(parser: argparse.ArgumentParser, *, suppress: bool) -> None:
    """--json, --terse, --config, --endpoint, --telemetry, --timeout, --verbose.

    Sub-commands get them too, with suppressed defaults, so that `qacits status --json` and
    `qacits --json status` both work and neither overrides the other.
    """
    def default(value: Any) -> Any:
        return argparse.SUPPRESS if suppress else value

    g = parser.add_argument_group("global options")
    out = g.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", default=default(False),
                     help="one JSON object per result on stdout (errors: {\"error\": {code, "
                          "message}, \"exit_code\"})")
    out.add_argument("--terse", action="store_true", default=default(False),
                     help="one short line per result")
    g.add_argument("--config", metavar="PATH", default=default(None),
                   help="the daemon's config file (default: config/qacitsd.toml) for the "
                        "endpoints")
    g.add_argument("--endpoint", metavar="URL", type=_endpoint, default=default(None),
                   help="command endpoint (default: [daemon] command_endpoint, an ipc "
                        "socket in $XDG_RUNTIME_DIR/qacits or /tmp/qacits-<uid>)")
    g.add_argument("--telemetry", metavar="URL", type=_endpoint, default=default(None),
                   help="telemetry endpoint (default: [daemon] telemetry_endpoint, "
                        "next to the command socket)")
    g.add_argument("--timeout", metavar="S", type=_seconds, default=default(DEFAULT_TIMEOUT_S),
                   help=f"seconds to wait for the acknowledgement, and again for the reply "
                        f"after it (default {DEFAULT_TIMEOUT_S:g}); ping, status, show, "
                        f"pause, resume, stop and abort are tried twice")
    g.add_argument("--server-key", metavar="FILE", default=default(None),
                   help="the daemon's CURVE public key (default: [auth] public_key_file when "
                        "[auth] curve is on)")
    g.add_argument("--curve-key", metavar="FILE", default=default(None),
                   help="this client's CURVE secret key (default: $QACITS_CURVE_KEY, else "
                        "the one `qacits keys` made)")
    g.add_argument("--verbose", action="store_true", default=default(False),
                   help="wire logs (re-sends, socket rebuilds) on stderr")


def _add_daemon_command(sub: argparse._SubParsersAction, spec: DaemonCommand) -> None:
    p = sub.add_parser(spec.name, help=spec.summary, description=_wrap(spec.description),
                       epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    spec.add_arguments(p)
    _global_options(p, suppress=True)
    p.set_defaults(func=_run_daemon_command, label=f"{PROG} {spec.name}")


def _add_watch(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("watch", help=WATCH_SUMMARY, description=_wrap(WATCH_DESCRIPTION),
                       epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_watch_arguments(p)
    _global_options(p, suppress=True)
    p.set_defaults(func=_run_watch, label=f"{PROG} watch")


def build_parser() -> argparse.ArgumentParser:
    """The `qacits` argument parser with every sub-command."""
    parser = _Parser(prog=PROG, description="QACITS pointing control: observer commands.",
                     epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    _global_options(parser, suppress=False)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for spec in _COMMANDS:
        _add_daemon_command(sub, spec)
    _add_watch(sub)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def command_parser(name: str, prog: str) -> argparse.ArgumentParser:
    """A parser for one daemon command on its own (the `qacits_*` observer commands)."""
    add_args: Callable[[argparse.ArgumentParser], None]
    func: Callable[[argparse.Namespace], int]
    if name == "watch":
        description, add_args, func = WATCH_DESCRIPTION, _add_watch_arguments, _run_watch
    else:
        spec = DAEMON_COMMANDS[name]
        description, add_args, func = spec.description, spec.add_arguments, _run_daemon_command
    parser = _Parser(prog=prog,
                     description=_wrap(f"{description} (The same as `{PROG} {name}`.)"),
                     epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_args(parser)
    _global_options(parser, suppress=False)
    parser.set_defaults(func=func, command=name, label=prog)
    return parser


def _fail(args: argparse.Namespace, code: str, message: str, status: int) -> int:
    """Report a failure: one line on stderr; with --json also an object on stdout."""
    sys.stderr.write(f"{getattr(args, 'label', PROG)}: {printable(message)}\n")
    if getattr(args, "json", False) and getattr(args, "func", None) is not _run_estimate:
        _emit_json({"error": {"code": code, "message": message}, "exit_code": status})
    return status


def _run(parser: argparse.ArgumentParser, argv: Sequence[str], *, intermixed: bool) -> int:
    args = parser.parse_intermixed_args(argv) if intermixed else parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    if not hasattr(args, "label"):
        args.label = f"{PROG} {args.command}"
    try:
        return int(args.func(args))
    except CliError as exc:
        if args.func is _run_estimate:   # its own message format, as before
            sys.stderr.write(f"{PROG} {args.command}: error: {exc}\n")
            return EXIT_USAGE
        return _fail(args, "usage", f"error: {exc}", EXIT_USAGE)
    except DaemonError as exc:
        return _fail(args, exc.code, f"{exc.code}: {exc.message}", EXIT_ERROR)
    except DaemonUnreachable as exc:
        return _fail(args, "unreachable", f"daemon unreachable: {exc.message}", EXIT_UNREACHABLE)
    except DaemonTimeout as exc:
        return _fail(args, "timeout", f"timeout: {exc.message} (`{PROG} status` follows it)",
                     EXIT_TIMEOUT)
    except DaemonClientError as exc:   # no other kind today; keep the exit codes total
        return _fail(args, "error", str(exc), EXIT_ERROR)
    except KeyboardInterrupt:
        # Ctrl-C is how one leaves `watch`; anywhere else the reply's fate is unknown
        return EXIT_OK if args.command == "watch" else EXIT_INTERRUPTED
    except BrokenPipeError:  # `qacits estimate … | head` must not print a traceback
        _silence_stdout()
        return EXIT_OK


def _silence_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so the exit-time flush stays quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):   # no real file descriptor (e.g. captured in tests)
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Run one `qacits` sub-command and return its exit status."""
    return _run(build_parser(), list(sys.argv[1:] if argv is None else argv), intermixed=False)


def run_command(name: str, argv: Sequence[str] | None = None, *, prog: str) -> int:
    """Run one daemon command as its own program (`qacits_start` …); returns the exit status."""
    return _run(command_parser(name, prog), list(sys.argv[1:] if argv is None else argv),
                intermixed=True)


if __name__ == "__main__":
    raise SystemExit(main())
