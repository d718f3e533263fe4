"""Permissions of files written atomically: tempfile's mkstemp/mkdtemp create 0600/0700 entries; what lapnav
delivers (reports, plots, map directories) gets the modes open()/mkdir() would give (0644/0755 under the usual
umask 022)."""

from __future__ import annotations

import os
import threading

_lock = threading.Lock()


def _umask() -> int:
    with _lock:  # os.umask can only be read by setting it
        m = os.umask(0o022)
        os.umask(m)
    return m


def as_created(path, directory: bool = False) -> None:
    """chmod ``path`` to 0666 (files) or 0777 (directories) less the process umask."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())
