"""Signing key files: the 32 raw key bytes, not readable by group or others (as ssh keys);
``mavswarm keygen`` writes them with mode 0600.  The file side of ``onboard.signing``, kept
apart so that the cores that sign frames do no I/O."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from onboard.signing import KEY_LEN, SigningKeyError

__all__ = ["load_key", "write_key"]


def write_key(path: str | Path, key: bytes, overwrite: bool = False) -> Path:
    """Write ``key`` to ``path`` with mode 0600 (created exclusively unless ``overwrite``)."""
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"a signing key is {KEY_LEN} bytes, not {len(key)}")
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"{p}: exists (refusing to overwrite a key)") from None
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), 0o600)
        f.write(key)
    return p


def load_key(path: str | Path) -> bytes:
    """Read a key file, refusing one of the wrong size or readable by group/others."""
    p = Path(path)
    try:
        st = p.stat()
        data = p.read_bytes()
    except OSError as e:
        raise SigningKeyError(f"{p}: {e.strerror or e}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(f"{p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read the key; "
                        f"chmod 600 {p}")
    if len(data) != KEY_LEN:
        raise SigningKeyError(f"{p}: {len(data)} bytes, a signing key is {KEY_LEN}")
    return data
