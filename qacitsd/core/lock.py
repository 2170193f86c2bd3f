"""The single-controller lock and who the callers are (pure, time given).

A caller is named by its CURVE key where the command socket serves CURVE (the key's name in the
allow-list, which the handshake proved), and otherwise by the `user@host` its client token
claims.  Either name must match IDENTITY (letters, digits and . _ @ -): a token that smuggles a
newline, an escape sequence or a slash into its name is refused, never shown.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

DEFAULT_LEASE_S = 600.0

# What a name may hold, with or without CURVE; the wire caps a token at 256 characters.
IDENTITY = re.compile(r"[A-Za-z0-9._@-]{1,128}")
# A client token: `<identity>/<random>` (qacits makes `user@host/<uuid4>`), or a bare identity.
TOKEN = re.compile(r"(?P<name>[A-Za-z0-9._@-]{1,128})(?:/[A-Za-z0-9._-]{1,127})?")
ANONYMOUS = "anonymous"


class LockedError(Exception):
    """Another observer holds control; `holder` is their name."""

    def __init__(self, holder: str) -> None:
        super().__init__(f"locked by {holder}")
        self.holder = holder


class IdentityError(ValueError):
    """A caller whose name cannot be trusted to print: malformed token or key name."""


@dataclass(frozen=True)
class Caller:
    """Who sent a request: `principal` is what the lock compares, `name` what people read."""

    principal: str
    name: str
    authenticated: bool = False   # named by a CURVE key the handshake proved

    def __str__(self) -> str:
        return self.name


def caller(token: str | None, user_id: str | None = None) -> Caller:
    """The caller of a request: its CURVE key's name (`user_id`) when the socket serves CURVE,
    else its token's identity; IdentityError when the name breaks IDENTITY or no token came."""
    if user_id is not None:
        if IDENTITY.fullmatch(user_id) is None:
            raise IdentityError("the CURVE key's name is not an identity (letters, digits "
                                "and . _ @ -)")
        return Caller(principal=f"key:{user_id}", name=user_id, authenticated=True)
    if not token:
        raise IdentityError("a control command must carry a client token")
    match = TOKEN.fullmatch(token)
    if match is None:
        raise IdentityError("the client token must be NAME or NAME/RANDOM, NAME of letters, "
                            "digits and . _ @ - (at most 128), RANDOM of letters, digits "
                            "and . _ -")
    return Caller(principal=f"token:{token}", name=match["name"])


def identity(token: str | None) -> str:
    """The name a client token claims (ANONYMOUS for none, `<invalid>` for a malformed one)."""
    if not token:
        return ANONYMOUS
    try:
        return caller(token).name
    except IdentityError:
        return "<invalid>"


@dataclass(frozen=True)
class Grant:
    """What an acquire changed, so that a command that then fails can give it back."""

    previous: tuple[Caller | None, float, bool]
    generation: int


@dataclass
class ControlLock:
    """Who holds control, until when, and whether a sequence of theirs is running.

    A caller holds the lock for the length of a sequence it started, and otherwise for a
    lease that each of its successful control commands renews (a command that fails gives
    back what its acquire took: `rollback`).  The lock is released when that sequence ends,
    when the lease runs out, by its holder, or handed over by an operator.  Times are seconds
    of any monotonic clock.
    """

    lease_s: float = DEFAULT_LEASE_S
    holder_caller: Caller | None = None
    lease_until_s: float = -math.inf
    sequence_running: bool = False
    generation: int = 0

    def holder(self, now_s: float) -> Caller | None:
        """The caller in control now (None when the lock is free)."""
        if self.holder_caller is None:
            return None
        if not self.sequence_running and now_s >= self.lease_until_s:
            self.holder_caller = None
        return self.holder_caller

    def check(self, who: Caller, now_s: float) -> None:
        """LockedError when another caller holds the lock (nothing changes)."""
        current = self.holder(now_s)
        if current is not None and current.principal != who.principal:
            raise LockedError(current.name)

    def acquire(self, who: Caller, now_s: float) -> Grant:
        """Take or renew control for `who`; LockedError when another caller holds it."""
        self.check(who, now_s)
        grant = Grant((self.holder_caller, self.lease_until_s, self.sequence_running),
                      self.generation + 1)
        self.holder_caller = who
        self.lease_until_s = now_s + self.lease_s
        self.generation = grant.generation
        return grant

    def rollback(self, grant: Grant) -> bool:
        """Undo `grant` (its command failed), unless the lock changed since; True if undone."""
        if self.generation != grant.generation:
            return False
        self.holder_caller, self.lease_until_s, self.sequence_running = grant.previous
        self.generation += 1
        return True

    def sequence_started(self, who: Caller, now_s: float) -> None:
        """`who` started a sequence: it keeps control until the sequence ends."""
        self.acquire(who, now_s)
        self.sequence_running = True

    def sequence_ended(self, now_s: float) -> None:
        """The sequence ended: its owner's hold ends with it."""
        self.sequence_running = False
        self.holder_caller = None
        self.lease_until_s = now_s
        self.generation += 1

    def release(self) -> Caller | None:
        """Free the lock (its holder's `unlock`); returns who held it."""
        previous = self.holder_caller
        self.holder_caller = None
        self.sequence_running = False
        self.lease_until_s = -math.inf
        self.generation += 1
        return previous

    def hand_over(self, who: Caller, now_s: float) -> Caller | None:
        """An operator takes control from whoever holds it (`unlock --force`): a running
        sequence stays running, now under `who`; returns the previous holder."""
        previous = self.holder(now_s)
        self.holder_caller = who
        self.lease_until_s = now_s + self.lease_s
        self.generation += 1
        return previous

    def as_dict(self, now_s: float) -> dict[str, object]:
        """JSON-ready view for `status`."""
        holder = self.holder(now_s)
        return {"holder": holder.name if holder else None,
                "authenticated": holder.authenticated if holder else None,
                "sequence": self.sequence_running,
                "lease_remaining_s": (max(0.0, self.lease_until_s - now_s)
                                      if holder and not self.sequence_running else None)}
