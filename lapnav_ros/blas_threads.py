"""One thread for the BLAS libraries that NumPy, SciPy and OpenCV bring (each its own OpenBLAS).

OpenBLAS starts a pool of worker threads, one per core, for a large enough matrix product, and its idle workers
wait on a condition variable after every call. lapnav's products are (N, 3) point sets times 3x3 rotations,
memory-bound and small per call, called from several Python threads of one node at once (fusion_node: the depth
frames, the image-only tracking, the map saver's localization database): there the pool gained nothing and its
wake-ups and hand-offs cost CPU. In the live graph on two cores (320x256 at 20 frames/s in) fusion_node's BLAS
worker took 22-39 % of a core, and the node 129-138 % of a core against 105-121 % with one BLAS thread, its
latency p50 55-76 against 29-54 ms (docs/figures.md, Live graph, "One BLAS thread, one OpenCV thread in
fusion_node"; on short 640x512 flights with small maps no difference beyond the spread). In one process on one
Python thread (Fusion.process in a loop) the count changes nothing (24-26 ms CPU per frame either way).

:func:`limit` sets ``OPENBLAS_NUM_THREADS=1`` in the environment unless it is set already (a user's own setting
is kept; ``OPENBLAS_NUM_THREADS=2`` gives the pool back). OpenBLAS reads it when it loads, so it must run
before NumPy is first imported: ``lapnav_ros/__init__.py`` calls it, which is before anything else for every
node, console script and ``python -m lapnav_ros...``. A process that imported NumPy earlier keeps its pool.
"""

from __future__ import annotations

import os

VARIABLE = "OPENBLAS_NUM_THREADS"


def limit(threads: int = 1) -> None:
    """``OPENBLAS_NUM_THREADS`` = ``threads`` unless the environment sets it (takes effect where OpenBLAS has not
    been loaded yet)."""
    os.environ.setdefault(VARIABLE, str(int(threads)))
