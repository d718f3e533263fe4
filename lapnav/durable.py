"""One durable-write discipline for every artefact lapnav writes (maps, databases, bags, result directories,
reports, weights).

* **Write beside**: the new version is built in ``.NAME.tmp-<pid>-<ns>`` next to ``NAME`` (same file system).
* **fsync**: every file and directory of it is flushed to disk before it is published.
* **Atomic swap**: a file is published with one ``os.replace``. A directory is first marked complete by renaming
  its staging folder to ``.NAME.new-<pid>-<ns>``; then ``NAME`` -> ``.NAME.old-<pid>-<ns>`` and
  ``.new/NAME`` -> ``NAME``; the previous version is deleted only after the new one is in place.
* **Recovery**: :func:`recover` (run by every writer before it writes and by readers that find ``NAME``
  missing) puts a complete version back after a crash at any point, including between the two renames (the
  newest complete ``.new`` else the newest ``.old``), and removes the leftovers of dead writers (``.tmp-*``,
  ``.new-*``, ``.old-*`` whose pid is gone). Leftovers of a live process are never touched.
* **Concurrency**: a directory swap holds an exclusive ``flock`` on the directory that holds ``NAME``;
  :func:`reading` holds a shared one, so a reader never sees the gap between the two renames nor a mix of two
  versions (no lock file: a read-only location needs nothing written).

``refuse_existing`` is the command-line side: an existing output is refused (exit 2, one line) unless
``--overwrite``.
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError

_LEFTOVER = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|new|old)-(?P<pid>\d+)-(?P<ns>\d+)[^/]*$")
# staging directories of lapnav before this module (``.NAME.tmp-<8 random chars>``, no pid): removed once stale
_LEGACY_TMP = re.compile(r"^\.(?P<name>.+)\.tmp-[a-z0-9_]{8}$")
LEGACY_STALE_S = 3600.0

# test hook: called with a step name at each step of a directory swap (fault-injection tests crash here)
fault_hook: Callable[[str], None] | None = None


def _step(name: str) -> None:
    if fault_hook is not None:
        fault_hook(name)


def _stamp() -> str:
    return f"{os.getpid()}-{time.time_ns()}"


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def fsync_dir(path: str | os.PathLike) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(path: str | os.PathLike) -> None:
    """Flush every file and directory under ``path`` (a file: just it)."""
    p = Path(path)
    if p.is_file():
        fsync_file(p)
        return
    for root, _dirs, files in os.walk(p):
        for f in files:
            fp = os.path.join(root, f)
            if not os.path.islink(fp):
                fsync_file(fp)
        fsync_dir(root)


def _rm(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        try:
            p.unlink()
        except FileNotFoundError:
            pass


def leftovers(path: str | os.PathLike) -> list[Path]:
    """The temporary entries of ``path`` (``.NAME.tmp-*``, ``.new-*``, ``.old-*``) beside it, of any process."""
    path = Path(path)
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return []
    out = []
    for e in entries:
        m = _LEFTOVER.match(e.name) or _LEGACY_TMP.match(e.name)
        if m and m["name"] == path.name:
            out.append(e)
    return sorted(out)


def _parse(e: Path):
    m = _LEFTOVER.match(e.name)
    if m is None:  # legacy staging directory: "dead" once older than LEGACY_STALE_S
        try:
            stale = time.time() - e.stat().st_mtime > LEGACY_STALE_S
        except OSError:
            stale = True
        return "tmp", (2**31 - 1) if stale else os.getpid(), 0
    return m["kind"], int(m["pid"]), int(m["ns"])


@contextmanager
def _lock(path: Path, exclusive: bool, blocking: bool = True) -> Iterator[bool]:
    """flock on the directory that holds ``path`` (no lock file: works on a read-only location too); yields
    False where it cannot be taken."""
    try:
        fd = os.open(path.parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        yield False
        return
    try:
        try:
            fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | (0 if blocking else fcntl.LOCK_NB))
        except OSError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


def _recover_locked(path: Path) -> Path | None:
    """Recovery with the exclusive lock held (or on a location no one can write). Returns the directory to read
    when ``path`` is missing and could not be restored in place (read-only location), else None."""
    entries = leftovers(path)
    dead = [e for e in entries if not _pid_alive(_parse(e)[1])]
    fallback = None
    if not path.exists():
        # a crash between the two renames: the newest complete new version, else the newest previous one
        news = sorted(
            (e for e in dead if _parse(e)[0] == "new" and (e / path.name).exists()),
            key=lambda e: _parse(e)[2],
            reverse=True,
        )
        olds = sorted((e for e in dead if _parse(e)[0] == "old"), key=lambda e: _parse(e)[2], reverse=True)
        src = (news[0] / path.name) if news else (olds[0] if olds else None)
        if src is not None:
            try:
                os.rename(src, path)
                fsync_dir(path.parent)
            except OSError:
                fallback = src  # read-only: read it where it is
    if path.exists():
        for e in dead:
            if e.exists():
                try:
                    _rm(e)
                except OSError:
                    pass
    return fallback


def recover(path: str | os.PathLike) -> Path | None:
    """Restore ``path`` after a crash at any point of a write, and clean up the leftovers of dead writers.
    Returns None, or the complete leftover version to read from where ``path`` is missing and the location is
    read-only (nothing could be renamed)."""
    path = Path(path)
    if not leftovers(path):
        return None
    with _lock(path, exclusive=True):
        return _recover_locked(path)


@contextmanager
def reading(path: str | os.PathLike) -> Iterator[Path]:
    """Read a directory written by :func:`replacing_dir` consistently: recovers it if a crash left it missing,
    and holds a shared lock (no swap can happen while the block reads). Yields the directory to read."""
    path = Path(path)
    if not path.exists():
        fallback = recover(path)
        if fallback is not None:
            yield fallback
            return
    with _lock(path, exclusive=False):
        yield path


@contextmanager
def replacing_dir(
    path: str | os.PathLike, create: bool = True, done: Callable[[Path], bool] | None = None
) -> Iterator[Path]:
    """Yield a staging path ``.NAME.tmp-<pid>-<ns>/NAME`` beside ``path`` (an empty directory, or a path that does
    not exist yet when ``create`` is False, for writers that create it themselves). When the block ends without
    error the staging copy is fsynced and swapped in (see the module doc); on error it is deleted and ``path`` is
    left as it was. ``done(path)``: when this says an existing ``path`` is already what the block built (a
    concurrent builder got there first), the staging copy is dropped instead."""
    path = Path(os.path.abspath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    recover(path)
    container = path.parent / f".{path.name}.tmp-{_stamp()}"
    container.mkdir()
    stage = container / path.name
    if create:
        stage.mkdir()
    try:
        yield stage
        _step("built")
        if not stage.exists():
            raise OSError(errno.ENOENT, f"{stage}: the writer produced nothing")
        fsync_tree(stage)
        ready = path.parent / f".{path.name}.new-{_stamp()}"
        os.rename(container, ready)  # marks it complete
        container = ready
        fsync_dir(path.parent)
        _step("ready")
        with _lock(path, exclusive=True):
            if done is not None and path.exists() and done(path):
                return
            old = None
            if path.exists() or path.is_symlink():
                old = path.parent / f".{path.name}.old-{_stamp()}"
                os.rename(path, old)
                _step("between-renames")
            try:
                os.rename(ready / path.name, path)
            except OSError:
                if old is not None and not path.exists():
                    os.rename(old, path)  # put the previous version back
                raise
            fsync_dir(path.parent)
            _step("swapped")
            if old is not None:
                _rm(old)
    finally:
        _rm(container)


@contextmanager
def replacing_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary file path ``.NAME.tmp-<pid>-<ns>`` beside ``path``; when the block ends without error it
    is fsynced and moved over ``path`` in one rename (on error it is deleted and ``path`` is untouched)."""
    path = Path(os.path.abspath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    for e in leftovers(path):
        if not _pid_alive(_parse(e)[1]):
            _rm(e)
    tmp = path.parent / f".{path.name}.tmp-{_stamp()}"
    try:
        yield tmp
        _step("built")
        fsync_file(tmp)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        if tmp.exists():
            _rm(tmp)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with replacing_file(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode())


def refuse_existing(path: str | os.PathLike, overwrite: bool, what: str = "output") -> None:
    """InputError (exit 2, one line) when ``path`` exists and ``overwrite`` is not set."""
    p = Path(path)
    if (p.exists() or p.is_symlink()) and not overwrite:
        raise InputError(f"{p}: {what} exists (use --overwrite to replace it)")
