"""Exceptions raised at the instrument boundary (drivers, wire protocol, mocks)."""

from __future__ import annotations


class InstrumentError(Exception):
    """Any failure talking to a camera or telescope."""


class ProtocolError(InstrumentError):
    """A message that breaks the wire protocol; `code` is the wire error code."""

    def __init__(self, code: str, message: str, *, request_id: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.request_id = request_id


class InstrumentTimeout(InstrumentError):  # noqa: N818 (name fixed by the interface)
    """No final reply in time; names the driver, the endpoint and the command."""

    def __init__(
        self,
        driver: str,
        endpoint: str,
        command: str,
        timeout_s: float,
        *,
        attempts: int = 1,
        acked: bool = False,
        detail: str = "",
    ) -> None:
        self.driver = driver
        self.endpoint = endpoint
        self.command = command
        self.timeout_s = timeout_s
        self.attempts = attempts
        self.acked = acked
        # an ack proves the server is up and working: say which case the caller is in
        why = (
            "acknowledged but no final reply (work slow or stalled)"
            if acked
            else "no acknowledgement (server down or unreachable)"
        )
        msg = (
            f"{driver} ({endpoint}): {command!r} timed out after {timeout_s:g} s "
            f"x {attempts} attempt(s): {why}"
        )
        if detail:
            msg += f"; {detail}"
        super().__init__(msg)


class OffsetOutcomeUnknown(InstrumentTimeout):
    """A relative offset whose outcome could not be learnt: it may or may not have moved."""


class RemoteError(InstrumentError):
    """The server answered with an error reply {code, message}."""

    def __init__(self, driver: str, endpoint: str, command: str, code: str, message: str) -> None:
        self.driver = driver
        self.endpoint = endpoint
        self.command = command
        self.code = code
        self.message = message
        super().__init__(f"{driver} ({endpoint}): {command!r} failed [{code}]: {message}")


class InstrumentAborted(RemoteError):  # noqa: N818
    """The work was aborted (e.g. an exposure cancelled by `abort`)."""


class ConnectError(InstrumentError):
    """One or more instruments failed the start-up check; `failures` maps name → reason."""

    def __init__(self, failures: dict[str, str]) -> None:
        self.failures = dict(failures)
        parts = "; ".join(f"{name}: {why}" for name, why in sorted(self.failures.items()))
        super().__init__(f"{len(self.failures)} instrument(s) failed to connect: {parts}")
