"""CurveZMQ for every socket of the project: key files, the ZAP allow-list, socket options.

A client's identity is the name of its public key file in the allow-list (`alice.key` →
`alice`): the ZAP handler hands it to libzmq as the connection's User-Id, and every request
received on that connection carries it (`ServerRequest.user_id`).  Names follow KEY_NAME (the
strict identity pattern); a key file with another name is not admitted.
"""

from __future__ import annotations

import os
import re
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq
import zmq.auth
import zmq.auth.asyncio
from zmq.utils import z85

from qacitsd.runtime.logs import get_logger

ZAP_DOMAIN = "qacits"
SECRET_SUFFIX = ".key_secret"
PUBLIC_SUFFIX = ".key"
# a key's name is an identity: letters, digits and . _ @ - only, never a control character
KEY_NAME = re.compile(r"[A-Za-z0-9._@-]{1,64}")
# the allow-list is read again when its directory changes, and at least this often (a key
# file rewritten in place does not change the directory's mtime)
ALLOWLIST_MAX_AGE_S = 2.0
# an unknown key re-reads a list older than this (a key just copied in may share the coarse
# mtime tick of the last read); a flood of unknown keys costs at most a few reads a second
UNKNOWN_KEY_REREAD_S = 0.25

_log = get_logger("instruments.zmq_curve")


class CurveError(RuntimeError):
    """A key file that cannot be used, or an authenticator that cannot start."""


@dataclass(frozen=True)
class KeyPair:
    """A CURVE key pair (z85 bytes); `secret` is None for a public key alone."""

    public: bytes
    secret: bytes | None = None


def load_keypair(path: str | Path) -> KeyPair:
    """A key pair from a `.key_secret` file (zmq.auth's format); CurveError says why not,
    also when the file can be read by its group or by others (a secret key shared is no
    longer anyone's identity)."""
    p = Path(os.path.expandvars(str(path))).expanduser()
    try:
        public, secret = zmq.auth.load_certificate(p)
    except (OSError, ValueError) as exc:
        raise CurveError(f"cannot read the CURVE key pair {p}: {exc}") from exc
    if secret is None:
        raise CurveError(f"{p} holds no secret key (a `{SECRET_SUFFIX}` file is needed)")
    check_secret_mode(p)
    return KeyPair(public, secret)


def load_public_key(path: str | Path) -> bytes:
    """A public key from a `.key` (or `.key_secret`) file."""
    p = Path(os.path.expandvars(str(path))).expanduser()
    try:
        public, _ = zmq.auth.load_certificate(p)
    except (OSError, ValueError) as exc:
        raise CurveError(f"cannot read the CURVE public key {p}: {exc}") from exc
    return bytes(public)


def check_secret_mode(path: Path) -> None:
    """CurveError when the secret key file `path` is readable or writable beyond its owner."""
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        return   # load_certificate says so, with the path
    except OSError as exc:
        raise CurveError(f"cannot read the CURVE key pair {path}: {exc}") from exc
    if mode & 0o077:
        raise CurveError(f"the secret key {path} has mode {mode:04o}: group and others must "
                         f"have no access (chmod 600 {path})")


def check_allowed_dir(directory: str | Path) -> Path:
    """The allow-list directory, checked: it exists and nobody but its owner (and root) can
    add a key to it (CurveError otherwise)."""
    d = Path(os.path.expandvars(str(directory))).expanduser()
    try:
        st = os.stat(d)
    except FileNotFoundError:
        raise CurveError(f"the allowed-clients directory {d} does not exist") from None
    except OSError as exc:
        raise CurveError(f"the allowed-clients directory {d} cannot be used: "
                         f"{exc.strerror}") from exc
    if not stat.S_ISDIR(st.st_mode):
        raise CurveError(f"the allowed-clients directory {d} is not a directory")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        raise CurveError(f"the allowed-clients directory {d} has mode {mode:04o}: others "
                         f"could add a key to it (chmod go-w {d})")
    return d


def create_keypair(directory: str | Path, name: str) -> tuple[Path, Path]:
    """Write NAME.key (public) and NAME.key_secret (mode 0600) into `directory`; never
    overwrite an existing pair.  NAME is the client's identity (KEY_NAME)."""
    d = Path(directory).expanduser()
    if not KEY_NAME.fullmatch(name or "") or name.startswith("."):
        raise CurveError(f"a key name is an identity of letters, digits and . _ @ - "
                         f"(at most 64, not starting with '.'), got {name!r}")
    public, secret = d / f"{name}{PUBLIC_SUFFIX}", d / f"{name}{SECRET_SUFFIX}"
    if public.exists() or secret.exists():
        raise CurveError(f"a key pair named {name!r} exists in {d}: not overwritten")
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    old = os.umask(0o077)   # the secret file is never readable by others, even briefly
    try:
        pub_path, sec_path = zmq.auth.create_certificates(d, name)
    finally:
        os.umask(old)
    os.chmod(pub_path, 0o644)
    os.chmod(sec_path, 0o600)
    return Path(pub_path), Path(sec_path)


class AllowList:
    """The ZAP credentials provider: a client is allowed if its public key is in `directory`
    (`NAME.key` files, NAME its identity); keys can be added and removed live: the directory
    is read again when it changes (and every ALLOWLIST_MAX_AGE_S), not at every connection, so
    a flood of handshakes costs a dictionary look-up each.  Decisions are logged (never a
    secret); denials are rate-limited."""

    def __init__(self, directory: str | Path, *, server: str,
                 max_age_s: float = ALLOWLIST_MAX_AGE_S) -> None:
        self.directory = Path(os.path.expandvars(str(directory))).expanduser()
        self.server = server
        self.max_age_s = max_age_s
        self.denied = 0
        self._keys: dict[bytes, str] = {}
        self._stamp: tuple[int, int] | None = None
        self._read_at = -float("inf")

    def _read(self) -> dict[bytes, str]:
        keys: dict[bytes, str] = {}
        for path in sorted(self.directory.glob(f"*{PUBLIC_SUFFIX}")):
            if not KEY_NAME.fullmatch(path.stem):
                _log.warning("curve_key_name_refused", path=repr(str(path))[:200],
                             rule="letters, digits and . _ @ - only", rate_limit=True)
                continue
            try:
                public, _ = zmq.auth.load_certificate(path)
            except (OSError, ValueError) as exc:
                _log.warning("curve_key_unreadable", path=str(path), error=str(exc),
                             rate_limit=True)
                continue
            keys[bytes(public)] = path.stem
        return keys

    def allowed_keys(self, max_age_s: float | None = None) -> dict[bytes, str]:
        """z85 public key → its name (the file's stem), as the directory holds them now
        (read again when the directory changed or the last read is older than `max_age_s`)."""
        now = time.monotonic()
        max_age_s = self.max_age_s if max_age_s is None else max_age_s
        try:
            st = os.stat(self.directory)
            stamp: tuple[int, int] | None = (st.st_mtime_ns, st.st_ino)
        except OSError:
            stamp = None   # gone: nobody is allowed
        if stamp != self._stamp or now - self._read_at >= max_age_s:
            previous = set(self._keys.values())
            self._keys = self._read() if stamp is not None else {}
            self._stamp, self._read_at = stamp, now
            revoked = previous - set(self._keys.values())
            if revoked:
                _log.warning("curve_revoked", server=self.server, clients=sorted(revoked))
        return self._keys

    def name_of(self, key: bytes) -> str | None:
        """The name of an allowed z85 public key, or None."""
        name = self.allowed_keys().get(bytes(key))
        if name is None:
            name = self.allowed_keys(UNKNOWN_KEY_REREAD_S).get(bytes(key))
        return name

    def is_allowed(self, name: str | None) -> bool:
        """Whether a key named `name` is still in the allow-list (a revoked one is not)."""
        return name is not None and name in self.allowed_keys().values()

    def callback(self, domain: str, key: bytes) -> bool:
        """ZAP's question: may this client key connect?"""
        name = self.name_of(key)
        if name is None:
            self.denied += 1
            _log.warning("curve_denied", server=self.server, domain=domain,
                         client_key=bytes(key).decode("ascii", "replace"),
                         denied_total=self.denied, rate_limit=True)
            return False
        _log.info("curve_allowed", server=self.server, domain=domain, client=name,
                  rate_limit=True)
        return True


class Authenticator(zmq.auth.asyncio.AsyncioAuthenticator):
    """The ZAP handler: the allow-list decides, and the key's name becomes the User-Id."""

    allow: AllowList

    def curve_user_id(self, client_public_key: bytes) -> str:
        """The User-Id of an admitted key: its name in the allow-list."""
        name = self.allow.name_of(z85.encode(client_public_key))
        return name if name is not None else z85.encode(client_public_key).decode("ascii")


async def start_authenticator(context: zmq.Context[Any], allowed_dir: str | Path, *,
                              server: str) -> Authenticator:
    """Start the ZAP authenticator before any CURVE socket binds; CurveError if it cannot
    (also when the allow-list directory is missing or writable by others).  Its `allow` is
    the allow-list, for the servers' per-request re-check (`AllowList.is_allowed`)."""
    allow = AllowList(check_allowed_dir(allowed_dir), server=server)
    try:
        auth = Authenticator(context)
        auth.allow = allow
        auth.start()
        # the provider is looked up by the socket's exact ZAP domain ("*" is no wildcard here)
        auth.configure_curve_callback(domain=ZAP_DOMAIN, credentials_provider=allow)
    except (zmq.ZMQError, OSError) as exc:
        raise CurveError(f"the ZAP authenticator did not start: {exc}") from exc
    _log.info("curve_authenticator_started", server=server, allowed_dir=str(allow.directory),
              allowed_keys=len(allow.allowed_keys()))
    return auth


def curve_server(sock: zmq.Socket[Any], keys: KeyPair) -> None:
    """Make `sock` a CURVE server (before it binds): clients must know its public key."""
    sock.setsockopt_string(zmq.ZAP_DOMAIN, ZAP_DOMAIN)
    sock.setsockopt(zmq.CURVE_SECRETKEY, keys.secret or b"")
    sock.setsockopt(zmq.CURVE_PUBLICKEY, keys.public)
    sock.setsockopt(zmq.CURVE_SERVER, 1)


def curve_client(sock: zmq.Socket[Any], keys: KeyPair, server_public: bytes) -> None:
    """Make `sock` a CURVE client of the server with `server_public` (before it connects)."""
    sock.setsockopt(zmq.CURVE_SERVERKEY, server_public)
    sock.setsockopt(zmq.CURVE_PUBLICKEY, keys.public)
    sock.setsockopt(zmq.CURVE_SECRETKEY, keys.secret or b"")


@dataclass(frozen=True)
class CurveClient:
    """What a CURVE client needs: its own key pair and the server's public key."""

    keys: KeyPair
    server_public: bytes

    def apply(self, sock: zmq.Socket[Any]) -> None:
        """Set the client options on a socket (before connect)."""
        curve_client(sock, self.keys, self.server_public)
