"""Onboard rollover warning service for heavy vehicles.

The package holds what runs on the truck's CAN gateway: the vehicle model,
CAN I/O, estimation, warnings, the drive log and log analysis.

Importing it keys numba's cache on the package's sources (:func:`numba_cache_dir`):
numba checks only the timestamp of a kernel's own file, so a kernel that calls
kernels of other modules (the analysis chain calls the observer's and the TTR's) or
reads their constants would keep stale machine code after those change, in a
checkout as after an upgrade that keeps ``/var/cache/rollover``.
"""

import hashlib
import os
import sys
import tempfile
from pathlib import Path

__version__ = "0.1.0"

_PACKAGE = Path(__file__).resolve().parent


def source_digest() -> str:
    """The first 16 hex digits of the SHA-256 of every ``.py`` file of the package (paths
    and contents, sorted; a few ms): numba freezes the globals a kernel reads from
    other modules (``params.N_WHEELS``, the J1939 masks) into its machine code, so any
    module may matter."""
    digest = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        digest.update(str(path.relative_to(_PACKAGE)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def numba_cache_dir() -> Path:
    """Where numba caches this version's kernels: a folder per :func:`source_digest` under
    ``$NUMBA_CACHE_DIR`` (the unit sets it to ``/var/cache/rollover``), else under
    ``$XDG_CACHE_HOME/rollover/numba`` (default ``~/.cache``); ``$NUMBA_CACHE_DIR``
    itself when it already names this version's folder (a child process, or the HIL
    guest given the host's). Old folders are left to the administrator (a few MB each).
    """
    digest = source_digest()
    base = os.environ.get("NUMBA_CACHE_DIR")
    if base and Path(base).name == digest:
        return Path(base)
    if not base:
        xdg = os.environ.get("XDG_CACHE_HOME")
        if not xdg:
            try:
                xdg = str(Path.home() / ".cache")
            except RuntimeError:  # no home directory (a bare service account)
                xdg = tempfile.gettempdir()
        base = str(Path(xdg) / "rollover" / "numba")
    return Path(base) / digest


def _key_numba_cache() -> None:
    """Point numba at :func:`numba_cache_dir` (child processes inherit it)."""
    target = str(numba_cache_dir())
    os.environ["NUMBA_CACHE_DIR"] = target
    numba = sys.modules.get("numba")
    if numba is not None:  # imported before us: its configuration is read already
        numba.config.CACHE_DIR = target


_key_numba_cache()
