"""lapnav_ros/allocator.py: frame-sized buffers are reused by the allocator instead of being faulted in again
for every frame (measured by the process's minor page faults), and LAPNAV_KEEP_BUFFERS=0 leaves glibc alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# three 1280x1024 rgb8 frames alive at once (a message, its array, a result), written and freed 40 times, as a
# node does per message; glibc's default returns the freed top of the heap to the system every time (its trim
# threshold follows the largest freed chunk: 2 x 3.9 MiB < 3 frames)
SNIPPET = """
import json, resource, numpy as np
from lapnav_ros.allocator import keep_frame_buffers
on = keep_frame_buffers()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def frames(n):
    for i in range(n):
        bufs = [np.empty((1024, 1280, 3), np.uint8) for _ in range(3)]
        for b in bufs:
            b[:] = i
        del bufs, b
frames(2)  # first use: faults in either case
f0 = faults()
frames(40)
print(json.dumps({"on": on, "faults": faults() - f0}))
"""


def _run(keep: str) -> dict:
    env = dict(os.environ, LAPNAV_KEEP_BUFFERS=keep, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", SNIPPET], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_frame_buffers_are_reused_not_faulted_in_per_frame():
    kept, default = _run("1"), _run("0")
    assert kept["on"] is True and default["on"] is False
    pages = 1024 * 1280 * 3 // 4096  # 960 pages per image
    assert default["faults"] > 40 * pages, default  # glibc's default: fresh pages for every frame
    assert kept["faults"] < 3 * pages, kept  # reused: at most one frame's worth of new pages in 40 frames


HEAP = """
import json, numpy as np
from lapnav_ros.allocator import heap_figures, release_free_memory
a = heap_figures()
big = [np.ones(1 << 17) for _ in range(100)]  # 100 MiB in 1 MiB blocks (from the heap: above the mmap threshold
b = heap_figures()                             # they would be mapped and counted in use all the same)
del big[::2]
c = heap_figures()
released = release_free_memory()
print(json.dumps({"a": a, "b": b, "c": c, "d": heap_figures(), "released": released}))
"""


def test_heap_figures_tell_in_use_from_kept():
    """/diagnostics' memory figures: 100 MiB allocated shows as in use and resident; half of it freed, in use falls
    by 50 MiB; what the allocator kept is given back by release_free_memory."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", HEAP], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    a, b, c, d = r["a"], r["b"], r["c"], r["d"]
    if "heap_in_use_mb" not in a:
        pytest.skip("not glibc >= 2.33: only rss_mb")
    assert 95 < b["heap_in_use_mb"] - a["heap_in_use_mb"] < 110, r
    assert 95 < b["rss_mb"] - a["rss_mb"] < 115, r
    assert 45 < b["heap_in_use_mb"] - c["heap_in_use_mb"] < 55, r
    assert d["rss_mb"] < c["rss_mb"] - 40 or c["rss_mb"] < b["rss_mb"] - 40, r  # returned by free or by the trim
    assert d["heap_free_mb"] < 5, r
