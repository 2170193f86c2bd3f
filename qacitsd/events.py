"""What the engine tells its subscribers (archive, telemetry): one Event type and its topics."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from instruments.frame import Frame

# Telemetry publishes each topic as `qacits.<topic>.`; the archive keeps what it needs.
TELEMETRY_PREFIX = "qacits."

# An operator's abort reason, as the daemon accepts it (it travels on in the state events).
MAX_REASON_CHARS = 500

STATE = "state"              # {state, previous, trigger, reason, sequence_id}
SEQUENCE = "sequence"        # {event: start|end, sequence_id, kind, params | outcome, ...}
CALIBRATION = "calibration"  # {sequence_id, vortex_center_px, psf_flux_dn_per_s, ...}
FRAME = "frame"              # one per frame taken, with its estimate and correction; + Frame
ESTIMATE = "estimate"        # {sequence_id, frame_number, kind, estimate}
CORRECTION = "correction"    # {sequence_id, frame_number, correction}
OFFSET = "offset"            # a telescope move that is not a loop correction (nods, manual,
                             # the star's return)
HEALTH = "health"            # an instrument's health changed: {instrument, state, previous, ...}
TRANSPARENCY = "transparency"  # per science frame: the region flux against its first frames'
FAULT = "fault"              # {sequence_id, reason, code, state}
HEARTBEAT = "heartbeat"      # published by the server itself, 1 Hz

TOPICS = (STATE, SEQUENCE, CALIBRATION, FRAME, ESTIMATE, CORRECTION, OFFSET, FAULT, HEALTH,
          TRANSPARENCY, HEARTBEAT)


@dataclass(frozen=True)
class Event:
    """One thing that happened: a topic, JSON-ready data, and the Frame for `frame` events."""

    topic: str
    data: Mapping[str, Any] = field(default_factory=dict)
    frame: Frame | None = None


class Subscriber(Protocol):
    """Anything the engine hands its events to, in order; an exception is the engine's fault."""

    async def handle(self, event: Event) -> None:
        """Take one event (may await I/O done off the event loop)."""
