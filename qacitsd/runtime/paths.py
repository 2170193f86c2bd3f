"""The one config locator (an override, $QACITS_CONFIG_DIR, the checkout, or the install), and
the per-user runtime directory of the client token and the daemon's ipc:// sockets."""

from __future__ import annotations

import contextlib
import os
import stat
import sys
from collections.abc import Mapping
from pathlib import Path

ENV_CONFIG_DIR = "QACITS_CONFIG_DIR"
# pyproject.toml installs config/ here as data files, so a wheel install finds it too.
INSTALLED_CONFIG = Path("share") / "qacitsd" / "config"
DEFAULT_MODEL = Path("models") / "keck-nirc2-lp.toml"


class ConfigNotFoundError(FileNotFoundError):
    """No config directory could be found; the message lists every place looked at."""


def source_root() -> Path:
    """The directory above the packages: the checkout's root under an editable install."""
    return Path(__file__).resolve().parents[2]


def _candidates(environ: Mapping[str, str]) -> list[tuple[str, Path]]:
    places = []
    if environ.get(ENV_CONFIG_DIR):
        places.append((f"${ENV_CONFIG_DIR}", Path(environ[ENV_CONFIG_DIR])))
    places.append(("the checkout", source_root() / "config"))
    places.append(("the installation", Path(sys.prefix) / INSTALLED_CONFIG))
    return places


def config_dir(override: str | Path | None = None, *,
               environ: Mapping[str, str] | None = None) -> Path:
    """The config directory: `override` (a --config option), else the first that exists of
    $QACITS_CONFIG_DIR, the checkout's config/ and <prefix>/share/qacitsd/config."""
    if override is not None:
        path = Path(override)
        if not path.is_dir():
            raise ConfigNotFoundError(f"config directory {path} does not exist")
        return path
    env = os.environ if environ is None else environ
    tried = []
    for what, path in _candidates(env):
        if path.is_dir():
            return path
        tried.append(f"{what} ({path})")
        if what.startswith("$"):
            # an explicit environment setting that points nowhere is an error, not a fallback
            raise ConfigNotFoundError(f"{ENV_CONFIG_DIR}={path} is not a directory")
    raise ConfigNotFoundError(
        "no config directory found; looked in " + ", ".join(tried)
        + f"; set {ENV_CONFIG_DIR} or pass --config")


def resolve(path: str | Path, base: Path) -> Path:
    """`path` as given when absolute, else relative to `base` (a config file's directory)."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else base / p


def default_model_path() -> Path:
    """The default Keck/NIRC2 L′ model file (config/models/keck-nirc2-lp.toml)."""
    return config_dir() / DEFAULT_MODEL


# --------------------------------------------------------------------------------------------
# The per-user runtime directory: the client token and the daemon's ipc:// sockets live there

RUNTIME_DIR_PLACEHOLDER = "{runtime_dir}"


class RuntimeDirError(OSError):
    """The runtime directory cannot be used safely (someone else's, a symlink, not a dir)."""


def runtime_dir(environ: Mapping[str, str] | None = None) -> Path:
    """$XDG_RUNTIME_DIR/qacits when that is an absolute existing directory, else
    /tmp/qacits-<uid> (the same for `qacits`, the daemon and the observer commands)."""
    env = os.environ if environ is None else environ
    runtime = env.get("XDG_RUNTIME_DIR", "")
    # the XDG spec: a relative value is to be ignored
    if runtime and os.path.isabs(runtime) and os.path.isdir(runtime):
        return Path(runtime) / "qacits"
    return Path("/tmp") / f"qacits-{os.getuid()}"


def private_dir(directory: Path) -> Path:
    """Create `directory` 0700, or check that the one there is this user's and make it
    private; RuntimeDirError when it is not a directory (a symlink) or someone else's."""
    with contextlib.suppress(FileExistsError):
        os.mkdir(directory, 0o700)
    try:
        st = os.lstat(directory)
    except OSError as exc:
        raise RuntimeDirError(f"{directory}: {exc.strerror}") from exc
    # in /tmp anyone may have made it first: refuse a symlink or someone else's directory
    if not stat.S_ISDIR(st.st_mode):
        raise RuntimeDirError(f"{directory} is not a directory (a symlink?)")
    if st.st_uid != os.getuid():
        raise RuntimeDirError(f"{directory} belongs to uid {st.st_uid}, not to this user "
                              f"(uid {os.getuid()})")
    if stat.S_IMODE(st.st_mode) != 0o700:
        os.chmod(directory, 0o700)
    return directory


def expand_runtime(text: str, environ: Mapping[str, str] | None = None) -> str:
    """`text` with {runtime_dir} replaced by this user's runtime directory."""
    if RUNTIME_DIR_PLACEHOLDER not in text:
        return text
    return text.replace(RUNTIME_DIR_PLACEHOLDER, str(runtime_dir(environ)))
