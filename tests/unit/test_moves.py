"""qacitsd.moves: the ledger's excursions and net by kind, the gate, a move of unknown outcome."""

from __future__ import annotations

import asyncio

import pytest

from instruments.errors import InstrumentTimeout, RemoteError
from instruments.mock import MockTelescope
from qacitsd.moves import GuardedTelescope, MoveLedger, MoveRefused, moving

pytestmark = pytest.mark.timeout(30)


def _guarded(gate=None) -> tuple[GuardedTelescope, MockTelescope, MoveLedger]:
    inner = MockTelescope()
    tel = GuardedTelescope(inner, gate=gate)
    tel.ledger = MoveLedger("seq", start_px=(0.0, 0.0), boot_id=None)
    return tel, inner, tel.ledger


async def test_the_nods_open_an_excursion_and_the_first_offset_closes_it() -> None:
    tel, _, ledger = _guarded()
    with moving("sky_nod"):
        await tel.offset(600.0, 600.0)
    assert ledger.excursion is not None and ledger.excursion.anchor_px == (0.0, 0.0)
    with moving("to_psf"):
        await tel.offset(-565.0, -635.0)
    assert ledger.excursion.opened_by == "sky_nod" and ledger.excursion.moves == 2
    await tel.offset(0.1, -0.2)                   # unlabelled: a loop correction
    with moving("first_offset"):
        await tel.offset(-34.0, 34.0)
    assert ledger.excursion is None
    summary = ledger.as_dict()
    assert summary["by_kind"]["sky_nod"] == {"n": 1, "net_px": [600.0, 600.0]}
    assert summary["by_kind"]["correction"]["n"] == 1
    assert summary["net_px"] == pytest.approx([1.1, -1.2])
    assert summary["position_px"] == pytest.approx([1.1, -1.2])


async def test_a_refused_move_moves_nothing_and_a_timeout_leaves_the_position_unknown() -> None:
    tel, inner, ledger = _guarded()
    inner.inject_error("offset", RemoteError("tel", "x", "offset", "rejected", "no"))
    with pytest.raises(RemoteError), moving("sky_nod"):
        await tel.offset(600.0, 600.0)
    assert ledger.excursion is None and ledger.net_px() == (0.0, 0.0)
    assert ledger.recent[-1].outcome == "failed"
    inner.inject_error("offset", InstrumentTimeout("tel", "x", "offset", 1.0))
    with pytest.raises(InstrumentTimeout), moving("sky_nod"):
        await tel.offset(600.0, 600.0)
    assert ledger.recent[-1].outcome == "unknown" and ledger.position_px is None
    assert ledger.excursion is not None           # it may have moved: to be brought back
    assert await tel.position() == (0.0, 0.0)     # asking says where it is
    assert ledger.position_px == (0.0, 0.0)


async def test_a_move_cut_short_is_recorded_with_its_outcome_unknown() -> None:
    tel, inner, ledger = _guarded()
    inner.set_delay("offset", 10.0)

    async def nod() -> None:
        with moving("sky_nod"):
            await tel.offset(600.0, 600.0)

    task = asyncio.create_task(nod())
    await asyncio.sleep(0.01)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert ledger.recent[-1].outcome == "unknown" and ledger.excursion is not None


async def test_the_gate_refuses_everything_but_the_return() -> None:
    closed = {"yes": False}
    tel, inner, ledger = _guarded(
        lambda kind: "winding down" if closed["yes"] and kind != "return" else None)
    with moving("sky_nod"):
        await tel.offset(600.0, 600.0)
    closed["yes"] = True
    with pytest.raises(MoveRefused, match="winding down"):
        await tel.offset(1.0, 0.0)
    assert len(inner.offsets) == 1                # nothing was sent
    await tel.move(-600.0, -600.0, kind="return", why="undo")
    assert inner.position_px == (0.0, 0.0) and ledger.excursion is None


def test_the_return_target_is_the_converged_position_else_the_start() -> None:
    ledger = MoveLedger("seq", start_px=(1.0, 2.0), boot_id="b")
    assert ledger.return_target() == ((1.0, 2.0),
                                      "the position before the sequence's first move")
    ledger.mark_converged((5.0, 6.0))
    assert ledger.return_target()[0] == (5.0, 6.0)
    ledger.note_restart()
    assert ledger.restarted and ledger.converged_px is None and ledger.excursion is None


def test_an_unknown_kind_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown move kind"), moving("teleport"):
        pass
