"""The key with which a manifest vouches for its list of files (:mod:`geotiles.ownership`): a
list and its sha256 can be written by hand; its keyed digest cannot without this user's key.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import tempfile
from pathlib import Path

# Where the key that vouches for the lists lives (:func:`_vouch`), unless this is set.
CONFIG_ENV = "GEOTILES_G2CL_CONFIG"


def vouch(count: int, sha256: str) -> str | None:
    """The keyed digest with which a manifest vouches for its list: HMAC-SHA256 under this
    user's key (:func:`_key_bytes`). A list's own sha256 can be recomputed by anyone who writes
    one by hand; this cannot without the key, so a forged list vouches for nothing. None where
    no key can be had (then no list is vouched for, and ``--overwrite`` replaces nothing)."""
    key = _key_bytes()
    if key is None:
        return None
    return hmac.new(key, f"{count}:{sha256}".encode(), hashlib.sha256).hexdigest()


def key_file() -> Path:
    """Where this user's key lives: ``$GEOTILES_G2CL_CONFIG/key``, else
    ``$XDG_CONFIG_HOME/geotiles-g2cl/key`` (``~/.config`` by default)."""
    base = os.environ.get(CONFIG_ENV)
    if not base:
        config = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
        base = os.path.join(config, "geotiles-g2cl")
    return Path(base) / "key"


_KEYS: dict[Path, bytes | None] = {}


def _key_bytes() -> bytes | None:
    """This user's key, made on first use (32 random bytes, mode 0600, published whole by a
    link so that two first uses agree); None where it can be neither read nor made."""
    path = key_file()
    if path in _KEYS:
        return _KEYS[path]
    key = None
    try:
        key = bytes.fromhex(path.read_text().strip())
    except (OSError, ValueError):
        try:
            path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            fd, temporary = tempfile.mkstemp(prefix=".key.", dir=path.parent)  # mode 0600
            try:
                os.write(fd, os.urandom(32).hex().encode() + b"\n")
                os.close(fd)
                try:
                    os.link(temporary, path)
                except FileExistsError:  # another process made it first: use that one
                    pass
            finally:
                os.unlink(temporary)
            key = bytes.fromhex(path.read_text().strip())
        except (OSError, ValueError):
            key = None
    if key is not None and len(key) < 16:
        key = None
    _KEYS[path] = key
    return key
