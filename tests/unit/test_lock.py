"""qacitsd.core.lock: who a caller is, and a lock that only a successful command holds."""

from __future__ import annotations

import pytest

from qacitsd.core.lock import ControlLock, IdentityError, LockedError, caller, identity


def test_a_curve_key_names_the_caller_whatever_the_token_says() -> None:
    who = caller("root@vm/cleanup", user_id="alice")
    assert (who.name, who.principal, who.authenticated) == ("alice", "key:alice", True)
    assert caller("alice@lab/1", None).principal != caller("alice@lab/1", "alice").principal


@pytest.mark.parametrize("token", ["root@vm\x1b[2J/1", "root@vm\n/1", "a b@h/1", "x/y/z", "",
                                   "@" * 129, "root@vm/", None])
def test_a_token_that_breaks_the_pattern_is_refused(token: str | None) -> None:
    with pytest.raises(IdentityError):
        caller(token)


def test_a_valid_token_is_named_by_its_claim() -> None:
    assert caller("root@vm/cleanup").name == "root@vm"
    assert caller("t").name == "t"
    assert identity("x\x1b/1") == "<invalid>" and identity(None) == "anonymous"
    with pytest.raises(IdentityError):
        caller(None, user_id="bad name")


def test_a_failed_command_gives_the_lock_back() -> None:
    lock = ControlLock(lease_s=600.0)
    alice, bob = caller("alice@h/1"), caller("bob@h/2")
    grant = lock.acquire(alice, 0.0)
    assert lock.holder(1.0) == alice
    assert lock.rollback(grant)          # alice's command failed: the lock is free again
    assert lock.holder(1.0) is None
    lock.acquire(bob, 2.0)               # bob at once, not after the 600 s lease
    renew = lock.acquire(bob, 3.0)
    assert lock.rollback(renew) and lock.holder(4.0) == bob   # a renewal rolls back to held
    other = lock.acquire(bob, 5.0)
    lock.sequence_ended(6.0)             # the lock changed since: the rollback does nothing
    assert not lock.rollback(other) and lock.holder(7.0) is None


def test_an_operator_takes_the_lock_and_the_running_sequence() -> None:
    lock = ControlLock(lease_s=10.0)
    alice, carol = caller("alice@h/1"), caller(None, user_id="carol")
    lock.sequence_started(alice, 0.0)
    with pytest.raises(LockedError, match="alice@h"):
        lock.check(carol, 1.0)
    assert lock.hand_over(carol, 1.0) == alice
    assert lock.holder(100.0) == carol and lock.sequence_running   # held for the sequence
    lock.sequence_ended(101.0)
    assert lock.holder(101.0) is None
    assert lock.as_dict(0.0)["holder"] is None
