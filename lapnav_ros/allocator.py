"""Frame-sized buffers kept by the allocator instead of mapped and unmapped for every message.

glibc's malloc serves a request above its mmap threshold (128 KiB, adjusted at run time) with a fresh ``mmap``
and gives it back with ``munmap`` when freed, and it returns free memory at the top of the heap to the system
beyond its trim threshold. A 640x512 image is 1-1.3 MiB and a 1280x1024 rgb8 frame 3.9 MiB, so every message
a node takes from DDS, and every array made from it, then starts on fresh pages: the kernel faults in and zeroes
each 4 KiB page again, for every frame, in every node.

:func:`keep_frame_buffers` raises the mmap threshold to 32 MiB (glibc's maximum on 64-bit) and the trim
threshold to 256 MiB, so that freed frame buffers are reused by the next frame: the subscriber's CPU per message
falls (one publisher, one subscriber over lapnav's shared-memory Fast DDS profile, ``bench/bench_transport.py``;
measured figures: docs/figures.md, Live graph). The cost is memory: a process keeps up to
256 MiB of freed heap for reuse instead of returning it.

With frame buffers kept, every thread's arena (glibc makes up to 8 per core) kept its own: fusion_node's free
heap grew by ~16 MB/min over a 10-minute soak, to 313 MB, and ``malloc_trim`` could not give it back (fragments
between live blocks). So the arenas are capped at ``ARENA_MAX`` (2) for the process: that soak's free heap then
grew 0.7 MB/min, its RSS 3.5 instead of 11-20 MB/min, at the same pose rate and gaps (``bench/bench_faults.py
soak``, docs/figures.md, Reliability).

Every lapnav process that touches ROS calls it before ``rclpy.init`` (nodes via ``run_node``, the live harness,
replay and record). ``LAPNAV_KEEP_BUFFERS=0`` in the environment leaves glibc's defaults. Elsewhere than glibc
(musl, macOS) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD = -1  # glibc malloc.h
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8
ARENA_MAX = 2
MMAP_THRESHOLD = 32 << 20  # glibc refuses more than HEAP_MAX_SIZE / 2 = 32 MiB on 64-bit
TRIM_THRESHOLD = 256 << 20

_done: bool | None = None


def keep_frame_buffers() -> bool:
    """Apply the thresholds once per process; True when they are in effect."""
    global _done
    if _done is not None:
        return _done
    _done = False
    if os.environ.get("LAPNAV_KEEP_BUFFERS", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    libc = _glibc()
    if libc is None or not hasattr(libc, "mallopt"):  # not glibc
        return False
    mallopt = libc.mallopt
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    _done = (
        bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD))
        and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
        and bool(mallopt(M_ARENA_MAX, ARENA_MAX))
    )
    return _done


class _Mallinfo2(ctypes.Structure):  # glibc >= 2.33, malloc.h: every field a size_t
    _fields_ = [
        (n, ctypes.c_size_t)
        for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks")
        + ("keepcost",)
    ]


_libc: ctypes.CDLL | None | bool = False  # False: not loaded yet; None: no C library to load


def _glibc():
    """The C library (loaded once, its malloc functions typed where it has them), or None."""
    global _libc
    if _libc is False:
        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        except OSError:
            _libc = None
            return None
        if hasattr(_libc, "mallinfo2"):  # glibc >= 2.33
            _libc.mallinfo2.restype = _Mallinfo2
        if hasattr(_libc, "malloc_trim"):
            _libc.malloc_trim.argtypes = (ctypes.c_size_t,)
            _libc.malloc_trim.restype = ctypes.c_int
    return _libc


def rss_mb() -> float:
    """This process's resident memory (MB, /proc/self/statm); NaN where there is no /proc."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


def heap_figures() -> dict[str, float]:
    """Where the memory is (MB): ``rss_mb``, and with glibc ``heap_in_use_mb`` (malloc'd and not freed, in every
    arena, plus mmap'd blocks) and ``heap_free_mb`` (freed but kept by the allocator). A leak grows the first;
    fragmentation or retention the second. /diagnostics carries them for every node."""
    out = {"rss_mb": rss_mb()}
    libc = _glibc()
    if libc is not None and hasattr(libc, "mallinfo2"):
        m = libc.mallinfo2()
        out["heap_in_use_mb"] = (m.uordblks + m.hblkhd) / 2**20
        out["heap_free_mb"] = m.fordblks / 2**20
    return out


def release_free_memory() -> bool:
    """Give the allocator's free pages back to the system (glibc ``malloc_trim(0)``: every arena, and whole free
    pages inside the heap too, not only its top). True when something was released."""
    libc = _glibc()
    return bool(libc is not None and hasattr(libc, "malloc_trim") and libc.malloc_trim(0))
