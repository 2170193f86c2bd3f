"""The sequence's own telescope moves: a ledger (kind, boot id, position before and after), a gate.

Every move the daemon sends goes through `GuardedTelescope.offset`, labelled with its kind
(`moving(kind, why)` around the call; unlabelled moves are loop corrections).  The ledger
keeps, per sequence, the net offset by kind and the *excursion*: the moves that took the star
away from the vortex (the sky nod, the PSF nods, the command-matrix points, a PSF refresh)
since the last move that brought it back.  When a sequence ends with an excursion open (a
fault, an abort, a stop, SIGTERM), the engine sends one move back to the excursion's anchor:
the position the star had before the first of those nods.  The gate refuses every move but
that return once the sequence winds down.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import math
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from instruments.errors import InstrumentError, InstrumentRestarted, InstrumentTimeout
from instruments.telescope import OffsetResult, Telescope

Vec2 = tuple[float, float]

# What each kind of move does to the excursion: opens it (or goes on with it), closes it
# (the star is back on the vortex, or where the excursion began), or neither.
AWAY = frozenset({"sky_nod", "to_psf", "psf_nod", "psf_back", "matrix_point", "psf_refresh"})
HOME = frozenset({"first_offset", "matrix_back", "psf_refresh_back", "return"})
NEUTRAL = frozenset({"correction", "manual"})
KINDS = AWAY | HOME | NEUTRAL

RETURN = "return"
RECENT_MOVES = 50            # moves kept in full (a long science run makes one per frame)
RETURN_TINY_PX = 1e-3        # a return smaller than this is not sent

_label: contextvars.ContextVar[tuple[str, str]] = contextvars.ContextVar(
    "qacitsd_move_kind", default=("correction", "loop correction"))


@contextlib.contextmanager
def moving(kind: str, why: str = "") -> Iterator[None]:
    """Label the telescope moves made inside the block (this task only) as `kind`."""
    if kind not in KINDS:
        raise ValueError(f"unknown move kind {kind!r} (one of {', '.join(sorted(KINDS))})")
    token = _label.set((kind, why or kind))
    try:
        yield
    finally:
        _label.reset(token)


class MoveRefused(Exception):  # noqa: N818 - what the gate says, not an error of the telescope
    """The gate refused a move (the sequence is winding down); nothing was sent."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(f"{kind} not sent: {reason}")
        self.kind = kind
        self.reason = reason


@dataclass(frozen=True)
class MoveRecord:
    """One move as it was sent: what, why, where from and to, on which telescope boot."""

    kind: str
    why: str
    offset_px: Vec2
    before_px: Vec2 | None
    after_px: Vec2 | None          # the telescope's reported position once settled
    boot_id: str | None
    outcome: str                   # done | failed | unknown (sent, no answer)
    at_utc: str
    error: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"kind": self.kind, "why": self.why, "offset_px": list(self.offset_px),
                "before_px": _list(self.before_px), "after_px": _list(self.after_px),
                "boot_id": self.boot_id, "outcome": self.outcome, "at_utc": self.at_utc,
                "error": self.error}


@dataclass
class Excursion:
    """The star away from the vortex since `opened_by`; `anchor_px` is where it was before."""

    anchor_px: Vec2
    opened_by: str
    boot_id: str | None
    moves: int = 0

    def as_dict(self, position_px: Vec2 | None) -> dict[str, Any]:
        """JSON-ready, with how far the star is from the anchor now."""
        away = None if position_px is None else [position_px[0] - self.anchor_px[0],
                                                 position_px[1] - self.anchor_px[1]]
        return {"anchor_px": list(self.anchor_px), "opened_by": self.opened_by,
                "boot_id": self.boot_id, "moves": self.moves, "away_px": away}


@dataclass
class MoveLedger:
    """One sequence's telescope moves: the net by kind, the open excursion, the converged spot."""

    sequence_id: str
    start_px: Vec2
    boot_id: str | None
    position_px: Vec2 | None = None
    net_by_kind: dict[str, list[float]] = field(default_factory=dict)
    count_by_kind: dict[str, int] = field(default_factory=dict)
    recent: deque[MoveRecord] = field(default_factory=lambda: deque(maxlen=RECENT_MOVES))
    excursion: Excursion | None = None
    converged_px: Vec2 | None = None
    unknown_moves: int = 0          # sent without an answer: the position is to be asked
    restarted: bool = False         # the telescope restarted: these moves were lost with it
    returned: dict[str, Any] | None = None   # what the end of the sequence did about the star

    def __post_init__(self) -> None:
        if self.position_px is None:
            self.position_px = self.start_px

    def record(self, rec: MoveRecord) -> None:
        """Account for one move (done, failed, or of unknown outcome)."""
        self.recent.append(rec)
        if rec.outcome == "failed":
            return   # the telescope said no: nothing moved
        if rec.outcome == "unknown":
            self.unknown_moves += 1
            self.position_px = None
        net = self.net_by_kind.setdefault(rec.kind, [0.0, 0.0])
        net[0] += rec.offset_px[0]
        net[1] += rec.offset_px[1]
        self.count_by_kind[rec.kind] = self.count_by_kind.get(rec.kind, 0) + 1
        if rec.after_px is not None:
            self.position_px = rec.after_px
        if rec.kind in AWAY:
            if self.excursion is None:
                anchor = rec.before_px if rec.before_px is not None else self.start_px
                self.excursion = Excursion(anchor, rec.kind, rec.boot_id)
            self.excursion.moves += 1
        elif rec.kind in HOME and rec.outcome == "done":
            self.excursion = None
        elif self.excursion is not None:
            self.excursion.moves += 1

    def net_px(self) -> Vec2:
        """The net commanded offset since the sequence began (every kind)."""
        return (sum(v[0] for v in self.net_by_kind.values()),
                sum(v[1] for v in self.net_by_kind.values()))

    def mark_converged(self, position_px: Vec2) -> None:
        """The loop measured the star on the vortex with the telescope at `position_px`."""
        self.converged_px = position_px

    def note_restart(self) -> None:
        """The telescope restarted: the moves recorded so far cannot be undone on it."""
        self.restarted = True
        self.excursion = None
        self.converged_px = None

    def return_target(self) -> tuple[Vec2, str]:
        """Where `qacits return` takes the star: the last converged position, else where the
        star was when the sequence began; and which of the two it is."""
        if self.converged_px is not None:
            return self.converged_px, "the last converged position"
        return self.start_px, "the position before the sequence's first move"

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (status, the sequence's end, summary.json)."""
        net = self.net_px()
        return {
            "sequence_id": self.sequence_id, "boot_id": self.boot_id,
            "start_px": list(self.start_px), "position_px": _list(self.position_px),
            "net_px": [net[0], net[1]],
            "by_kind": {k: {"n": self.count_by_kind.get(k, 0), "net_px": list(v)}
                        for k, v in sorted(self.net_by_kind.items())},
            "away": (self.excursion.as_dict(self.position_px)
                     if self.excursion is not None else None),
            "converged_px": _list(self.converged_px),
            "unknown_moves": self.unknown_moves, "restarted": self.restarted,
            "returned": self.returned,
            "recent": [r.as_dict() for r in list(self.recent)[-5:]],
        }


Gate = Callable[[str], str | None]   # a move's kind → why it may not be sent (None: it may)
Answered = Callable[[], None]        # told whenever the telescope answered a call


class GuardedTelescope(Telescope):
    """The telescope as the sequence uses it: every move gated and recorded in the ledger.

    A restart that another caller (the health pinger) was the first to see is kept and raised
    to the sequence at its next call, so that the sequence never goes on with a telescope
    that has forgotten its moves.
    """

    def __init__(self, inner: Telescope, *, gate: Gate | None = None,
                 answered: Answered | None = None) -> None:
        self.inner = inner
        self.name = inner.name
        self.gate = gate or (lambda kind: None)
        self.answered = answered or (lambda: None)
        self.ledger: MoveLedger | None = None
        self._pending_restart: InstrumentRestarted | None = None

    @property
    def endpoint(self) -> str:
        """Where the telescope is (for messages)."""
        return str(getattr(self.inner, "endpoint", "in-process"))

    @property
    def boot_id(self) -> str | None:
        """The telescope server's boot id as its driver last saw it (None: unknown)."""
        value = getattr(self.inner, "boot_id", None)
        return value if isinstance(value, str) else None

    def _restart_seen(self, exc: InstrumentRestarted) -> None:
        if self.ledger is not None:
            self.ledger.note_restart()

    def _raise_pending(self) -> None:
        pending, self._pending_restart = self._pending_restart, None
        if pending is not None:
            raise pending

    async def offset(self, dx_px: float, dy_px: float) -> OffsetResult:
        """A move labelled by `moving()` (default: a loop correction), gated and recorded."""
        kind, why = _label.get()
        return await self.move(dx_px, dy_px, kind=kind, why=why)

    async def move(self, dx_px: float, dy_px: float, *, kind: str, why: str = ""
                   ) -> OffsetResult:
        """Send one move of `kind` if the gate lets it; record what happened."""
        refusal = self.gate(kind)
        if refusal is not None:
            raise MoveRefused(kind, refusal)
        self._raise_pending()
        ledger = self.ledger
        before = ledger.position_px if ledger is not None else None
        boot = self.boot_id
        outcome, error, after = "unknown", "", None
        try:
            result = await self.inner.offset(dx_px, dy_px)
        except InstrumentRestarted as exc:
            outcome, error = "failed", str(exc)
            self._restart_seen(exc)
            raise
        except Exception as exc:
            # an error reply means nothing moved; a timeout leaves the outcome unknown
            outcome = "unknown" if isinstance(exc, InstrumentTimeout) else "failed"
            error = str(exc)
            raise
        else:
            outcome, after = "done", result.position_px
            self.answered()
            return result
        finally:   # cancelled mid-move too: the move was sent, its outcome is not known
            if ledger is not None:
                ledger.record(MoveRecord(kind, why or kind, (float(dx_px), float(dy_px)),
                                         before, after, boot, outcome, _now_utc(), error))

    async def position(self) -> tuple[float, float]:
        """The telescope's position (accumulated commanded offset), also kept in the ledger."""
        self._raise_pending()
        try:
            pos = await self.inner.position()
        except InstrumentRestarted as exc:
            self._restart_seen(exc)
            raise
        self.answered()
        if self.ledger is not None:
            self.ledger.position_px = pos
        return pos

    async def status(self) -> dict[str, Any]:
        """The telescope's own status."""
        return await self.inner.status()

    async def ping(self) -> dict[str, Any]:
        """A health ping; a restart it reveals is kept for the sequence's next call."""
        try:
            answer = await self.inner.ping()
        except InstrumentRestarted as exc:
            self._restart_seen(exc)
            self._pending_restart = exc
            raise
        return answer

    async def close(self) -> None:
        """Close the driver."""
        await self.inner.close()


class ReturnRefused(Exception):  # noqa: N818 - a refusal, not an error of the telescope
    """The return would pass the safety limit: not sent."""


async def move_to(tel: GuardedTelescope, target_px: Vec2, *, limit_px: float, why: str,
                  bound_s: float) -> tuple[Vec2, OffsetResult | None]:
    """One `return` move from where the telescope says it is to `target_px` (each call
    bounded by `bound_s`); the offset and the result (None: already there).  ReturnRefused
    beyond `limit_px` on an axis; the telescope's errors and TimeoutError propagate."""
    here = await asyncio.wait_for(tel.position(), bound_s)
    dx, dy = target_px[0] - here[0], target_px[1] - here[1]
    if max(abs(dx), abs(dy)) > limit_px:
        raise ReturnRefused(f"the return ({dx:+.1f}, {dy:+.1f}) px is beyond "
                            f"safety.max_nod_px {limit_px:g}")
    if math.hypot(dx, dy) < RETURN_TINY_PX:
        return (0.0, 0.0), None
    moved = await asyncio.wait_for(tel.move(dx, dy, kind=RETURN, why=why), bound_s)
    return (dx, dy), moved


async def undo_excursion(tel: GuardedTelescope, outcome: str, *, leave: bool,
                         unreachable: str | None, limit_px: float, bound_s: float
                         ) -> dict[str, Any] | None:
    """The star back to the anchor of the excursion the sequence left open (None: none was).

    Not sent after `abort --leave`, when the telescope restarted (the nods were lost with
    it), or when it does not answer (`unreachable` says why).  What was done, or why not, is
    kept in the ledger (`returned`) and returned.
    """
    ledger = tel.ledger
    if ledger is None or ledger.excursion is None:
        return None
    exc = ledger.excursion
    why = f"undo the {exc.opened_by} ({outcome})"
    result: dict[str, Any] = {"anchor_px": list(exc.anchor_px), "opened_by": exc.opened_by,
                              "why": why}
    if leave:
        result.update(outcome="left", reason="abort --leave: the star stays where it is")
    elif ledger.restarted or (None not in (exc.boot_id, tel.boot_id)
                              and tel.boot_id != exc.boot_id):
        result.update(outcome="not_returned",
                      reason="the telescope restarted: the nods were lost with it")
    elif unreachable is not None:
        result.update(outcome="not_returned", reason=(
            f"the telescope does not answer ({unreachable}): `qacits return` once it does"))
    else:
        try:
            offset, moved = await move_to(tel, exc.anchor_px, limit_px=limit_px, why=why,
                                          bound_s=bound_s)
        except ReturnRefused as refused:
            result.update(outcome="not_returned", reason=str(refused))
        except (InstrumentError, TimeoutError) as failed:
            result.update(outcome="failed", reason=f"{type(failed).__name__}: {failed}")
        else:
            result.update(outcome="done", offset_px=list(offset),
                          position_px=_list(moved.position_px if moved else ledger.position_px))
            ledger.excursion = None   # back where it began (a return of 0 px included)
    ledger.returned = result
    return result


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _list(p: Vec2 | None) -> list[float] | None:
    return None if p is None else [p[0], p[1]]
